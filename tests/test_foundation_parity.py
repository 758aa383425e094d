"""fast == reference for every foundation function, generated from ONE table.

Each row of `TABLE` names a function (looked up by name in both packages, JAX `lax_reference` style),
a Hypothesis strategy that builds its inputs, and a comparator with per-dtype tolerances. The fast
path is called in float64 and float32, batched where the row says so (B clouds at once against B
reference calls). Comparators are tie-aware where float32 rounding can legitimately reorder
neighbours: they compare exactly wherever the reference's answer is unambiguous by more than the
tolerance, and check validity elsewhere.
"""
from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Callable

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import fast
import reference
from inputs import clouds, masks, vectors

TOL = {torch.float64: 1e-9, torch.float32: 2e-4}   # relative/absolute tolerance per dtype


# ---------------------------------------------------------------------------------------------- inputs
# Built structurally (tests/inputs.py): sizes and grid coordinates drawn one by one, so a failure
# shrinks to a small cloud; ties and duplicates on purpose (exact on the grid).
@st.composite
def fps_inputs(draw):
    n = draw(st.integers(2, 40))
    npoint = draw(st.integers(1, n))
    return [dict(points=draw(clouds(n=n)), npoint=npoint) for _ in range(2)]


@st.composite
def ball_inputs(draw):
    n, m = draw(st.integers(1, 40)), draw(st.integers(1, 10))
    radius = draw(st.integers(1, 16)) / 16                   # on the grid: points at exactly the radius
    nsample = draw(st.integers(1, 12))
    return [dict(points=draw(clouds(n=n)), centers=draw(clouds(n=m, span=1.25)), radius=radius, nsample=nsample)
            for _ in range(2)]


@st.composite
def knn_inputs(draw):
    n, m = draw(st.integers(1, 40)), draw(st.integers(1, 10))
    k = draw(st.integers(1, n))
    return [dict(points=draw(clouds(n=n)), queries=draw(clouds(n=m, span=1.25)), k=k) for _ in range(2)]


@st.composite
def interp_inputs(draw):
    n, m, c = draw(st.integers(3, 30)), draw(st.integers(1, 10)), draw(st.integers(1, 4))
    power = draw(st.sampled_from([1.0, 2.0, 3.0]))
    return [dict(known=draw(clouds(n=n, distinct=True)), known_feats=draw(st.lists(
                 st.lists(st.integers(-8, 8), min_size=c, max_size=c), min_size=n, max_size=n).map(
                 lambda rows: np.array(rows, dtype=np.float64) / 4)),
                 unknown=draw(clouds(n=m, span=1.25)), power=power) for _ in range(2)]


@st.composite
def normals_inputs(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n = draw(st.integers(8, 80))
    k = draw(st.integers(3, min(n, 20)))
    out = []
    for _ in range(2):
        uv = rng.uniform(-1, 1, size=(n, 2))            # a gently curved sheet with noise
        pts = np.c_[uv, 0.3 * uv[:, 0] ** 2 - 0.2 * uv[:, 1] + 2.0 + rng.normal(0, 0.02, n)]
        out.append(dict(points=pts, k=k, viewpoint=np.array([0.0, 0.0, 0.0])))
    return out


@st.composite
def _flows(draw, n):
    """pred, gt, mask: gt on the grid (zero rows and repeats on purpose), pred = gt + an error on it."""
    gt = draw(vectors(n))
    return gt + draw(vectors(n, limit=16)), gt, draw(masks(n))


@st.composite
def flow_pair_inputs(draw):
    pred, gt, mask = draw(_flows(draw(st.integers(1, 30))))
    return [dict(pred=pred, gt=gt, mask=mask if draw(st.booleans()) else None)]


@st.composite
def pp_inputs(draw):
    n, n2 = draw(st.integers(1, 30)), draw(st.integers(1, 30))
    pred, gt, mask = draw(_flows(n))
    normals2 = draw(vectors(n2, limit=4, step=1.0).filter(lambda v: np.all(np.abs(v).sum(axis=1) > 0)))
    normals2 /= np.linalg.norm(normals2, axis=1, keepdims=True)
    anchor = draw(st.sampled_from(["pred", "gt"]))
    return [dict(pc1=draw(clouds(n=n)), pred=0.1 * pred, pc2=draw(clouds(n=n2)), normals2=normals2, mask=mask,
                 anchor=anchor, gt=0.1 * gt)]


@st.composite
def combined_inputs(draw):
    (kw,) = draw(pp_inputs())
    kw.pop("anchor")
    kw["lambda_pp"], kw["lambda_cos"] = draw(st.floats(0, 2)), draw(st.floats(0, 2))
    return [kw]


@st.composite
def metric_inputs(draw):
    protocol = draw(st.sampled_from(["flownet3d", "hpl"]))
    n = draw(st.integers(1, 30))
    out = []
    for _ in range(2):
        pred, gt, mask = draw(_flows(n))
        out.append(dict(pred=pred, gt=gt, mask=mask, protocol=protocol))
    return out


# ---------------------------------------------------------------------------------------------- comparators
def close(got, want, tol, what=""):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape}"
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol, err_msg=what, equal_nan=True)


def cmp_fps(got, want, kw, tol):
    if tol == TOL[torch.float64]:
        np.testing.assert_array_equal(got, want)
        return
    # float32: each step must maximise the distance to the chosen set within the tolerance
    x = kw["points"]
    assert got[0] == 0 and len(set(got.tolist())) == len(got)
    min_d = np.full(len(x), np.inf)
    for m, s in enumerate(got):
        if m:
            cand = np.delete(min_d, got[:m])
            assert min_d[s] >= cand.max() - 10 * tol * (1 + cand.max()), f"step {m}: {s} not a farthest point"
        min_d = np.minimum(min_d, np.sum((x - x[s]) ** 2, axis=1))


def cmp_ball(got, want, kw, tol):
    if tol == TOL[torch.float64]:          # grid inputs: every squared distance and r^2 exact, ties true ones
        np.testing.assert_array_equal(got, want)
        return
    x, c, r = kw["points"], kw["centers"], kw["radius"]
    d2 = np.sum((c[:, None] - x[None]) ** 2, -1)
    sure = ~np.any(np.abs(d2 - r * r) < 10 * tol, axis=1)          # no point near the sphere
    second = np.sort(d2, axis=1)[:, : 2]
    sure &= (second.shape[1] < 2) | (second[:, -1] - second[:, 0] > 10 * tol) | (second[:, 0] < r * r)
    np.testing.assert_array_equal(got[sure], want[sure])


def cmp_knn(got, want, kw, tol):
    (gd, gi), (wd, wi) = got, want
    close(gd, wd, tol, "knn distances")
    d_all = np.sort(np.linalg.norm(kw["queries"][:, None] - kw["points"][None], axis=-1), axis=1)
    k = kw["k"]
    if tol == TOL[torch.float64]:          # exact on the grid: ties to the lower index, as the reference
        np.testing.assert_array_equal(gi, wi)
        return
    gaps = np.diff(d_all[:, : k + 1], axis=1) if d_all.shape[1] > k else np.diff(d_all, axis=1)
    for row in range(len(wi)):
        if np.all(gaps[row] > 10 * tol):                                  # unambiguous order
            np.testing.assert_array_equal(gi[row], wi[row])


def cmp_interp(got, want, kw, tol):
    d = np.sort(np.linalg.norm(kw["unknown"][:, None] - kw["known"][None], axis=-1), axis=1)
    sure = (d.shape[1] == 3) | (d[:, min(3, d.shape[1] - 1)] - d[:, 2] > 10 * tol)
    close(got[sure], want[sure], 10 * tol, "interpolated features")


def cmp_normals(got, want, kw, tol):
    x, v = kw["points"], kw["viewpoint"]
    close(np.linalg.norm(got, axis=1), np.ones(len(got)), 10 * tol, "unit length")
    # rows whose smallest eigenvalue is well separated from the next have a unique normal
    _, idx = reference.knn(x, x, kw["k"])
    nb = x[idx] - x[idx].mean(axis=1, keepdims=True)
    lam = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb))
    sure = (lam[:, 1] - lam[:, 0]) > 1e-2 * lam[:, 2]
    got, want, x = got[sure], want[sure], x[sure]
    dots = np.abs(np.einsum("ij,ij->i", got, want))
    facing = np.abs(np.einsum("ij,ij->i", want, v - x)) > 1e-3
    np.testing.assert_array_less(1 - dots - 100 * tol, 0.0, err_msg="normal directions")
    np.testing.assert_array_equal(np.einsum("ij,ij->i", got, want)[facing] > 0, True, err_msg="orientation")


def cmp_scalar(got, want, kw, tol):
    close(float(got), want, tol)


def cmp_point_to_plane(got, want, kw, tol):
    """As `cmp_scalar`, unless in float32 a valid point's nearest frame-2 point is ambiguous: two points
    at other positions equally near within the tolerance (the grid makes such ties; float32 rounding of
    the warped point may then pick either, both right)."""
    if tol > 1e-6:
        x2 = kw["pc2"]
        anchor = kw["pc1"] + (kw["gt"] if kw.get("anchor") == "gt" else kw["pred"])
        d = np.linalg.norm(anchor[kw["mask"]][:, None] - x2[None], axis=-1)              # (M, N2)
        nearest = x2[d.argmin(axis=1)]
        other = np.where(np.all(x2[None] == nearest[:, None], axis=-1), np.inf, d)   # other positions only
        if np.any(other.min(axis=1, initial=np.inf) - d.min(axis=1) <= 10 * tol * (1 + d.min(axis=1))):
            return
    cmp_scalar(got, want, kw, tol)


def _at_a_threshold(kw, tol) -> int:
    """How many valid points have an error or relative error within `tol` (relative) of a threshold of
    ACC or the outliers (0.05, 0.1, 0.3): on grid inputs exact ties happen (error 1/32 on a flow of
    norm 20/32 is a relative error of exactly 0.05), and either side of the threshold is then right."""
    m = kw["mask"]
    err = np.linalg.norm(kw["pred"] - kw["gt"], axis=1)[m]
    norm = np.linalg.norm(kw["gt"], axis=1)[m]
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.r_[err / norm, err / (norm + 1e-4)]
    values = np.r_[err, rel]
    near = np.zeros(len(values), dtype=bool)
    for t in (0.05, 0.1, 0.3):
        near |= np.abs(values - t) <= 10 * max(tol, 1e-12) * t
    return int(near.reshape(-1, len(err)).any(axis=0).sum())


def cmp_metrics(got, want, kw, tol):
    n = int(np.sum(kw["mask"]))
    ties = _at_a_threshold(kw, tol)
    for key, w in want.items():
        g = float(got[key])
        slack = (ties + (1.5 if tol > 1e-6 else 0.0)) / n if key in ("acc05", "acc10", "outliers") else 0.0
        if key == "ade_deg" and not np.isnan(w):
            slack = 1e-2          # arccos near 0 amplifies float32 rounding
        assert abs(g - w) <= tol * (1 + abs(w)) + slack or (np.isnan(g) and np.isnan(w)), f"{key}: {g} vs {w}"


@dataclass
class Row:
    name: str
    inputs: Callable
    compare: Callable
    batched: bool = True   # call fast once on B stacked inputs (else once per input, unbatched)


TABLE = [
    Row("farthest_point_sample", fps_inputs, cmp_fps),
    Row("ball_query", ball_inputs, cmp_ball),
    Row("knn", knn_inputs, cmp_knn),
    Row("interpolate_three_nn", interp_inputs, cmp_interp),
    Row("estimate_normals", normals_inputs, cmp_normals),
    Row("l2_loss", flow_pair_inputs, cmp_scalar, batched=False),
    Row("squared_l2_loss", flow_pair_inputs, cmp_scalar, batched=False),
    Row("cosine_loss", flow_pair_inputs, cmp_scalar, batched=False),
    Row("point_to_plane_loss", pp_inputs, cmp_point_to_plane, batched=False),
    Row("combined_loss", combined_inputs, cmp_point_to_plane, batched=False),
    Row("scene_flow_metrics", metric_inputs, cmp_metrics),
]


def to_torch(kw: dict, dtype) -> dict:
    out = {}
    for key, v in kw.items():
        if isinstance(v, np.ndarray) and v.dtype == bool:
            out[key] = torch.from_numpy(v)
        elif isinstance(v, np.ndarray) and key != "viewpoint":
            out[key] = torch.from_numpy(v).to(dtype)
        else:
            out[key] = v
    return out


def stack(kws: list[dict]) -> dict:
    """B per-cloud inputs as one batched input (arrays stacked, scalars shared)."""
    return {k: (np.stack([kw[k] for kw in kws]) if isinstance(v, np.ndarray) and k != "viewpoint" else v)
            for k, v in kws[0].items()}


def to_numpy(x):
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if isinstance(x, tuple):
        return tuple(to_numpy(v) for v in x)
    if isinstance(x, dict):
        return {k: to_numpy(v) for k, v in x.items()}
    return x


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("row", TABLE, ids=[r.name for r in TABLE])
def test_fast_matches_reference(row: Row, dtype):
    ref_fn, fast_fn = getattr(reference, row.name), getattr(fast, row.name)

    @given(row.inputs())
    def check(kws):
        wants = [ref_fn(**kw) for kw in kws]
        if row.batched:
            got = to_numpy(fast_fn(**to_torch(stack(kws), dtype)))
            for b, (kw, want) in enumerate(zip(kws, wants)):
                g = tuple(v[b] for v in got) if isinstance(got, tuple) else (
                    {k: v[b] for k, v in got.items()} if isinstance(got, dict) else got[b])
                row.compare(g, want, kw, TOL[dtype])
        else:
            for kw, want in zip(kws, wants):
                row.compare(to_numpy(fast_fn(**to_torch(kw, dtype))), want, kw, TOL[dtype])

    check()


def test_table_covers_every_foundation_function():
    """A function added to both packages without a parity row would go untested."""
    names = {"farthest_point_sample", "ball_query", "knn", "interpolate_three_nn", "estimate_normals", "l2_loss",
             "squared_l2_loss", "cosine_loss", "point_to_plane_loss", "combined_loss", "scene_flow_metrics"}
    assert names == {r.name for r in TABLE}


def test_knn_ranks_on_squared_distances_like_fast():
    """On gridded coordinates two different squared distances can share one rounded square root;
    both paths rank on the squared distances, so neither sees a tie there that is not one (the
    reference once ranked on the roots: 335 of 2400 such rows came out in another order)."""
    rng = np.random.default_rng(3)
    for _ in range(4):
        x = np.round(rng.uniform(-1, 1, size=(200, 3)), 1)
        x = np.concatenate([x, x[:60]])  # exact duplicates: true ties, to the lower index
        q = np.round(rng.uniform(-1, 1, size=(80, 3)), 1)
        d_ref, i_ref = reference.knn(x, q, 8)
        d_fast, i_fast = fast.knn(torch.from_numpy(x), torch.from_numpy(q), 8)
        np.testing.assert_array_equal(i_fast.numpy(), i_ref)
        np.testing.assert_allclose(d_fast.numpy(), d_ref, rtol=0, atol=1e-15)
