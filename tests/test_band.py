"""The narrow band: the solvers restricted to it against the whole volume, where the two must agree.

KillingFusion and SobolevFusion update the voxels of B = {|phi_live| < 1 or |phi_global| < 1} and hold
the field at v0 elsewhere (`band_union_only=True`, the default); `refine_field` updates the voxels
inside both bands. The band variant equals the whole-volume one

* on B, for any number of iterations, when the update is pointwise (KillingFusion without its Killing
  term, omega_k = 0; `refine_field`, whose Eq. 8 reads only the voxel's own v), while outside B it
  is v0;
* everywhere, when B is the whole volume;
* after k iterations, on the voxels of B whose neighbourhood of radius k - 1 (KillingFusion: its
  stencil reaches one voxel) or 3k (SobolevFusion: the 7^3 kernel reaches three, applied to a
  gradient the whole-volume solver computes outside B too) lies inside B: their dependency cone never
  leaves the band.

On both paths (reference and fast), and fast == reference for the band variant itself.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.ndimage
import torch
from hypothesis import given, settings, strategies as st

import fast
import reference
from recon_scenes import sphere_tsdf

pytestmark = pytest.mark.usefixtures("one_thread")

SOLVERS = ("killing_fusion", "sobolev_fusion")


def _call(impl, fn, *args, **kwargs):
    if impl == "reference":
        return getattr(reference, fn)(*args, **kwargs)
    t = lambda x: torch.from_numpy(x) if isinstance(x, np.ndarray) else x  # noqa: E731
    out = getattr(fast, fn)(*map(t, args), **{k: t(v) for k, v in kwargs.items()})
    return (out[0].numpy(), out[1]) if isinstance(out, tuple) else out.numpy()


def _pair(rng, shape, trunc):
    """Two spheres one voxel or so apart, truncated at `trunc` voxels (normalised TSDFs)."""
    c = np.asarray(shape) / 2 + rng.uniform(-1, 1, 3)
    r = rng.uniform(2.0, min(shape) / 2 - 1)
    return sphere_tsdf(shape, c, r, trunc), sphere_tsdf(shape, c + rng.uniform(-1, 1, 3), r, trunc)


def _interior(band: np.ndarray, radius: int) -> np.ndarray:
    """The voxels whose Chebyshev ball of `radius` (within the volume) lies inside `band`."""
    if radius == 0:
        return band
    return scipy.ndimage.binary_erosion(band, np.ones((2 * radius + 1,) * 3, dtype=bool), border_value=1)


@pytest.mark.parametrize("fn", SOLVERS)
@settings(max_examples=6)
@given(seed=st.integers(0, 2**32 - 1), float32=st.booleans())
def test_fast_band_solver_matches_the_reference(fn, seed, float32):
    """fast == reference with the band rule: a band that leaves voxels out (truncation 1-2 voxels) and a
    random v0, which the band solver must hold outside B and move inside."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(8, 15, size=3))
    trunc = float(rng.choice([1.0, 2.0]))
    live, canon = _pair(rng, shape, trunc)
    v0 = rng.uniform(-0.4, 0.4, size=shape + (3,))
    kw = dict(v0=v0, iterations=4, min_update=0.0, trunc_voxels=trunc, return_info=True)
    want, want_info = getattr(reference, fn)(live, canon, **kw)
    dtype = torch.float32 if float32 else torch.float64
    got, info = getattr(fast, fn)(torch.from_numpy(live).to(dtype), torch.from_numpy(canon).to(dtype),
                                  **{**kw, "v0": torch.from_numpy(v0).to(dtype)})
    band = reference.solver_band(live, canon)
    assert 0 < band.sum() < band.size
    got = got.double().numpy()
    np.testing.assert_array_equal(got[~band], v0.astype(np.float32 if float32 else np.float64)[~band])  # held
    tol = 2e-3 if float32 else 1e-8
    scale = max(1.0, np.abs(want).max())
    assert np.abs(got - want).max() <= tol * scale
    assert info["iterations"] == want_info["iterations"] == 4
    assert abs(info["max_update"] - want_info["max_update"]) <= tol * scale


@pytest.mark.parametrize("impl", ["reference", "fast"])
@settings(max_examples=4)
@given(seed=st.integers(0, 2**32 - 1))
def test_pointwise_killing_fusion_agrees_with_the_whole_volume_on_the_band(impl, seed):
    """omega_k = 0: every voxel evolves on its own, so band and whole volume agree on B, and outside B
    the band solver leaves v0."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(8, 15, size=3))
    live, canon = _pair(rng, shape, 2.0)
    v0 = rng.uniform(-0.3, 0.3, size=shape + (3,))
    kw = dict(v0=v0, iterations=6, min_update=0.0, trunc_voxels=2.0, omega_k=0.0)
    band_u = _call(impl, "killing_fusion", live, canon, **kw)
    whole_u = _call(impl, "killing_fusion", live, canon, band_union_only=False, **kw)
    band = reference.solver_band(live, canon)
    np.testing.assert_allclose(band_u[band], whole_u[band], atol=1e-10)
    np.testing.assert_array_equal(band_u[~band], v0[~band])
    assert np.abs(whole_u[~band] - v0[~band]).max() > 0      # the whole-volume solver moves them: a real test


@pytest.mark.parametrize("fn", SOLVERS)
@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_a_band_covering_the_volume_is_the_whole_volume_solver(impl, fn):
    """Truncation larger than the volume: every voxel is in B, so the two variants are one solver."""
    rng = np.random.default_rng(7)
    live, canon = _pair(rng, (9, 10, 8), 40.0)
    assert reference.solver_band(live, canon).all()
    kw = dict(v0=rng.uniform(-0.2, 0.2, size=live.shape + (3,)), iterations=5, min_update=0.0, trunc_voxels=40.0)
    np.testing.assert_allclose(_call(impl, fn, live, canon, **kw),
                               _call(impl, fn, live, canon, band_union_only=False, **kw), atol=1e-10)


@pytest.mark.parametrize("fn, iterations, radius", [("killing_fusion", 3, 2), ("killing_fusion", 5, 4),
                                                    ("sobolev_fusion", 1, 3), ("sobolev_fusion", 2, 6)])
@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_band_and_whole_volume_agree_where_the_dependency_cone_stays_in_the_band(impl, fn, iterations, radius):
    """After k iterations a voxel's value depends on the field within k - 1 voxels (KillingFusion's
    stencil, one voxel per step; the first step sees v0 alike) or 3k voxels (SobolevFusion's kernel of
    radius 3 smooths a gradient the whole-volume solver has outside B too). Where that cone lies in B
    the band solver computes what the whole-volume solver does; the thick band (truncation 8) leaves
    such voxels, and the rest of B differs (so the cone is also the best one can say)."""
    rng = np.random.default_rng(3)
    shape = (26, 24, 25)
    live = sphere_tsdf(shape, (12.6, 11.7, 12.3), 5.0, 8.0)
    canon = sphere_tsdf(shape, (12.1, 12.2, 11.9), 5.0, 8.0)
    kw = dict(v0=rng.uniform(-0.2, 0.2, size=shape + (3,)), iterations=iterations, min_update=0.0, trunc_voxels=8.0)
    band_u = _call(impl, fn, live, canon, **kw)
    whole_u = _call(impl, fn, live, canon, band_union_only=False, **kw)
    band = reference.solver_band(live, canon)
    inner = _interior(band, radius)
    assert inner.sum() > 100 and (band & ~inner).sum() > 500
    np.testing.assert_allclose(band_u[inner], whole_u[inner], atol=1e-10)
    np.testing.assert_array_equal(band_u[~band], kw["v0"][~band])
    assert np.abs(band_u - whole_u)[band & ~inner].max() > 1e-6   # the rim of the band does differ


@pytest.mark.parametrize("fn", SOLVERS)
@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_the_stopping_rule_takes_the_largest_update_over_the_band(impl, fn):
    """max_update is the largest |u_k - u_(k-1)| over B (outside B nothing moves), and a min_update just
    above it stops the solve at that iteration."""
    rng = np.random.default_rng(11)
    live, canon = _pair(rng, (12, 11, 13), 2.0)
    kw = dict(min_update=0.0, trunc_voxels=2.0, return_info=True)
    before, _ = _call(impl, fn, live, canon, iterations=3, **kw)
    after, info = _call(impl, fn, live, canon, iterations=4, **kw)
    band = reference.solver_band(live, canon)
    step = np.linalg.norm(after - before, axis=-1)
    assert step[~band].max() == 0
    np.testing.assert_allclose(info["max_update"], step[band].max(), rtol=1e-9)
    _, stopped = _call(impl, fn, live, canon, iterations=50, **{**kw, "min_update": 1.0001 * info["max_update"]})
    assert stopped["iterations"] <= 4


@pytest.mark.parametrize("fn", SOLVERS)
@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_an_empty_band_moves_nothing(impl, fn):
    """Both TSDFs at least 1 everywhere in magnitude but sloped, and a random v0: every gradient is
    non-zero (the whole-volume solver moves every voxel far), yet B is empty, so nothing moves."""
    ramp = np.indices((6, 6, 6)).astype(float)
    live, canon = 1.0 + 0.3 * ramp.sum(axis=0), -1.0 - 0.2 * ramp[0]
    v0 = np.random.default_rng(3).uniform(-0.3, 0.3, size=(6, 6, 6, 3))
    assert not reference.solver_band(live, canon).any()
    whole, _ = _call(impl, fn, live, canon, v0=v0, iterations=5, return_info=True, band_union_only=False)
    assert np.linalg.norm(whole - v0, axis=-1).min() > 1e-3      # the fields do pull: a band is needed to stop it
    u, info = _call(impl, fn, live, canon, v0=v0, iterations=5, return_info=True)
    np.testing.assert_array_equal(u, v0)
    assert info == {"iterations": 1, "max_update": 0.0}


@pytest.mark.parametrize("impl", ["reference", "fast"])
@settings(max_examples=4)
@given(seed=st.integers(0, 2**32 - 1))
def test_refine_field_is_the_whole_volume_descent_on_its_band(impl, seed):
    """Eq. 7 over every voxel (refine_energy_grad with no mask, iterated) and refine_field agree on the
    band (Eq. 8 is pointwise), and refine_field leaves v0 elsewhere."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(8, 15, size=3))
    live, canon = _pair(rng, shape, 2.0)
    w_l = (rng.uniform(size=shape) < 0.8).astype(float)
    w_g = (rng.uniform(size=shape) < 0.8).astype(float)
    v0 = rng.uniform(-0.3, 0.3, size=shape + (3,))
    got = _call(impl, "refine_field", live, canon, v0, iterations=5, step=0.3, weight_live=w_l, weight_global=w_g,
                trunc_voxels=2.0)
    v = v0.copy()
    for _ in range(5):                         # Eq. 7 on psi = 2 phi: the rate on phi is 0.3 * 2^2
        v = v - (0.3 * 2.0 ** 2) * _call(impl, "refine_energy_grad", live, canon, v)
    band = reference.band_mask(live, canon, w_l, w_g)
    assert 0 < band.sum() < band.size
    np.testing.assert_allclose(got[band], v[band], atol=1e-10)
    np.testing.assert_array_equal(got[~band], v0[~band])
