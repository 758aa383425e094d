"""Gradients of the losses: reference hand-written == central finite differences == fast autograd."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import fast
import reference
from inputs import clouds, masks, vectors

H = 1e-6


def central_fd(f, x: np.ndarray) -> np.ndarray:
    """Central finite differences of a scalar function of an array."""
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[i] += H
        xm[i] -= H
        g[i] = (f(xp) - f(xm)) / (2 * H)
    return g


def flows(seed: int, n: int):
    rng = np.random.default_rng(seed)
    gt = rng.normal(size=(n, 3))
    gt[rng.uniform(size=n) < 0.15] = 0.0                 # zero ground truth: excluded by the cosine loss
    pred = gt + rng.normal(scale=0.5, size=(n, 3))
    mask = rng.uniform(size=n) < 0.8
    mask[0] = True
    pc1 = rng.uniform(size=(n, 3))
    pc2 = rng.uniform(size=(n + 3, 3))
    n2 = rng.normal(size=(n + 3, 3))
    n2 /= np.linalg.norm(n2, axis=1, keepdims=True)
    return dict(pc1=pc1, pred=0.05 * pred, gt=0.05 * gt, pc2=pc2, normals2=n2, mask=mask)


LOSSES = {
    "l2_loss": ("pred", "gt", "mask"),
    "squared_l2_loss": ("pred", "gt", "mask"),
    "cosine_loss": ("pred", "gt", "mask"),
    "point_to_plane_loss": ("pc1", "pred", "pc2", "normals2", "mask"),
    "point_to_plane_loss[gt]": ("pc1", "pred", "pc2", "normals2", "mask", "gt"),
    "combined_loss": ("pc1", "pred", "gt", "pc2", "normals2", "mask"),
}


def call_args(name: str, kw: dict) -> tuple[str, dict]:
    base = name.split("[")[0]
    args = {k: kw[k] for k in LOSSES[name]}
    if name.endswith("[gt]"):
        args["anchor"] = "gt"
    return base, args


@pytest.mark.parametrize("name", list(LOSSES))
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12))
def test_reference_grad_equals_finite_differences(name, seed, n):
    base, args = call_args(name, flows(seed, n))
    loss, grad = getattr(reference, base), getattr(reference, base + "_grad")

    def f(p):
        return loss(**{**args, "pred": p})

    np.testing.assert_allclose(grad(**args), central_fd(f, args["pred"]), rtol=1e-5, atol=1e-7)


@st.composite
def grid_flows(draw):
    """`flows`' arguments built structurally (tests/inputs.py): flows on a grid (zero ground truth,
    exact predictions, repeated rows on purpose), clouds on a grid (a warped point equidistant from two
    frame-2 points: both paths take the lower index)."""
    n = draw(st.integers(1, 30))
    n2 = n + draw(st.integers(0, 5))
    gt = draw(vectors(n))
    normals2 = draw(vectors(n2, limit=4, step=1.0).filter(lambda v: np.all(np.abs(v).sum(axis=1) > 0)))
    return dict(pc1=draw(clouds(n=n)), pred=0.05 * (gt + draw(vectors(n, limit=16))), gt=0.05 * gt,
                pc2=draw(clouds(n=n2)), normals2=normals2 / np.linalg.norm(normals2, axis=1, keepdims=True),
                mask=draw(masks(n)))


@pytest.mark.parametrize("name", list(LOSSES))
@given(kw=grid_flows())
def test_fast_autograd_equals_reference_grad(name, kw):
    """Away from finite differences' need for smooth inputs, on structured ones: autograd of the fast
    path == the reference's hand-written gradient."""
    base, args = call_args(name, kw)
    targs = {k: (torch.from_numpy(v) if isinstance(v, np.ndarray) else v) for k, v in args.items()}
    targs["pred"] = targs["pred"].clone().requires_grad_(True)
    value = getattr(fast, base)(**targs)
    value.backward()
    np.testing.assert_allclose(value.item(), getattr(reference, base)(**args), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(targs["pred"].grad.numpy(), getattr(reference, base + "_grad")(**args),
                               rtol=1e-8, atol=1e-12)


def test_l2_gradient_is_zero_not_nan_at_an_exact_prediction():
    gt = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0]])
    pred = gt.copy()
    pred[1] += 0.5
    np.testing.assert_array_equal(reference.l2_loss_grad(pred, gt)[0], 0.0)
    p = torch.tensor(pred, requires_grad=True)
    fast.l2_loss(p, torch.tensor(gt)).backward()
    assert torch.isfinite(p.grad).all() and (p.grad[0] == 0).all()


def test_cosine_gradient_of_a_zero_prediction_is_finite():
    gt = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    pred = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    g = reference.cosine_loss_grad(pred, gt)
    assert np.all(np.isfinite(g))
    p = torch.tensor(pred, requires_grad=True)
    fast.cosine_loss(p, torch.tensor(gt)).backward()
    np.testing.assert_allclose(p.grad.numpy(), g, rtol=1e-8, atol=1e-12)


def test_masked_points_get_no_gradient():
    kw = flows(3, 20)
    for name in LOSSES:
        base, args = call_args(name, kw)
        g = getattr(reference, base + "_grad")(**args)
        np.testing.assert_array_equal(g[~kw["mask"]], 0.0, err_msg=name)
