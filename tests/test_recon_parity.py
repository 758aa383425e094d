"""fast == reference for every reconstruction function, from one table (small volumes, 8^3-16^3).

Each row: a function name (looked up in both packages), a builder of random valid inputs from a
seed, and the tolerance. fast runs in float64 (must agree to ~1e-9) and, for the interpolation and
volume functions, in float32 as well. Functions that round to pixels (integration, z-buffer, ray
casting) are compared in float64 only: float32 legitimately moves a voxel or ray across a pixel or
sample boundary.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings, strategies as st

import fast
import reference
from recon_scenes import camera, pose, sphere_depth, sphere_tsdf

TOL = {torch.float64: 1e-8, torch.float32: 2e-4}
#: The iterative solvers run tens of steps of trilinear sampling and stencils; float32 rounding
#: (~1e-7 per operation) compounds over the iterations, so their float32 bound is 10x looser (the
#: float64 comparison stays at 1e-8 and pins the algorithm down).
F32_ITERATIVE_TOL = {"killing_fusion": 2e-3, "sobolev_fusion": 2e-3}


pytestmark = pytest.mark.usefixtures("one_thread")


def _shape(rng):
    return tuple(int(s) for s in rng.integers(8, 17, size=3))


def _sphere_pair(rng, shape):
    c = np.asarray(shape) / 2 + rng.uniform(-1, 1, 3)
    r = rng.uniform(2.0, min(shape) / 2 - 1)
    return sphere_tsdf(shape, c, r), sphere_tsdf(shape, c + rng.uniform(-1, 1, 3), r)


def _field(rng, shape, scale=0.7):
    return rng.uniform(-scale, scale, size=shape + (3,))


def _scan(rng):
    """A sphere scanned from a random pose near the identity into a random grid (and a prior volume)."""
    n = _shape(rng)
    vs = 0.01
    K = camera(18, 22, f=25.0)
    T = pose(rng.normal(size=3), rng.uniform(0, 0.1), rng.uniform(-0.02, 0.02, 3))
    centre = np.array([0.0, 0.0, 0.45]) + rng.uniform(-0.02, 0.02, 3)
    depth = sphere_depth(K, T, 18, 22, centre, 0.06)
    origin = centre - np.asarray(n) / 2 * vs
    tsdf = rng.uniform(-1, 1, size=n)
    weight = np.where(rng.uniform(size=n) < 0.3, rng.integers(1, 4, size=n), 0).astype(float)
    tsdf[weight == 0] = 1.0
    return dict(tsdf=tsdf, weight=weight, depth=depth, K=K, cam_to_world=T, origin=origin, voxel_size=vs)


def integrate_inputs(rng):
    args = _scan(rng)
    return args, dict(max_weight=float(rng.choice([np.inf, 2.0])))


def raycast_inputs(rng):
    a = _scan(rng)
    F, W = reference.integrate_tsdf(np.ones_like(a["tsdf"]), np.zeros_like(a["weight"]), a["depth"], a["K"],
                                    a["cam_to_world"], a["origin"], a["voxel_size"])
    return dict(tsdf=F, weight=W, K=a["K"], cam_to_world=a["cam_to_world"], height=18, width=22,
                origin=a["origin"], voxel_size=a["voxel_size"]), {}


def mesh_inputs(rng):
    a, _ = raycast_inputs(rng)
    return dict(tsdf=a["tsdf"], weight=a["weight"], origin=a["origin"], voxel_size=a["voxel_size"]), {}


def camera_inputs(rng):
    a = _scan(rng)
    return dict(depth=a["depth"], K=a["K"], cam_to_world=a["cam_to_world"]), {}


def project_inputs(rng):
    a = _scan(rng)
    pts = reference.depth_to_points(a["depth"], a["K"], a["cam_to_world"])
    pts = pts + rng.normal(scale=1e-3, size=pts.shape)
    return dict(points_world=pts, K=a["K"], cam_to_world=a["cam_to_world"], height=18, width=22), {}


def sample_inputs(rng):
    shape = _shape(rng)
    vol = rng.normal(size=shape + ((3,) if rng.uniform() < 0.5 else ()))
    coords = rng.uniform(-1.5, np.asarray(shape) + 0.5, size=(40, 3))
    return dict(volume=vol, coords_vox=coords), {}


def gradient_inputs(rng):
    return dict(volume=rng.normal(size=_shape(rng))), {}


def refine_inputs(rng):
    live, glob = _sphere_pair(rng, _shape(rng))
    return dict(phi_live=live, phi_global=glob, v0=_field(rng, live.shape, 0.3)), dict(iterations=5)


def energy_inputs(rng):
    live, glob = _sphere_pair(rng, _shape(rng))
    return dict(phi_live=live, phi_global=glob, v=_field(rng, live.shape)), {}


def data_inputs(rng):
    live, glob = _sphere_pair(rng, _shape(rng))
    return dict(phi_live=live, phi_global=glob, u=_field(rng, live.shape)), {}


def level_inputs(rng):
    live, _ = _sphere_pair(rng, _shape(rng))
    return dict(phi_live=4 * live, u=_field(rng, live.shape)), dict(omega_s=0.2, target=1.0)


def killing_inputs(rng):
    return dict(u=_field(rng, _shape(rng))), dict(omega_k=0.5, gamma=float(rng.uniform(0, 1)))


def smoothness_inputs(rng):
    return dict(u=_field(rng, _shape(rng))), dict(omega=float(rng.uniform(0.05, 1.0)))


def warp_inputs(rng):
    live, _ = _sphere_pair(rng, _shape(rng))
    return dict(phi=live, v=_field(rng, live.shape, 2.0)), {}


def fuse_inputs(rng):
    a, b = _sphere_pair(rng, _shape(rng))
    wa = rng.integers(0, 3, size=a.shape).astype(float)
    wb = rng.integers(0, 3, size=a.shape).astype(float)
    return dict(phi_g=a, w_g=wa, phi_l=b, w_l=wb), dict(max_weight=3.0)


def solver_inputs(rng):
    live, glob = _sphere_pair(rng, _shape(rng))
    return dict(phi_live=live, phi_global=glob), dict(iterations=3, min_update=0.0)


def icp_inputs(rng):
    pts = rng.uniform(0, 1, size=(300, 3))
    pts[:100, 0] = 0.0
    pts[100:200, 1] = 0.0
    pts[200:, 2] = 0.0
    normals = np.repeat(np.eye(3), 100, axis=0)
    motion = pose(rng.normal(size=3), rng.uniform(0.01, 0.05), rng.uniform(-0.02, 0.02, 3))
    src = (pts - motion[:3, 3]) @ motion[:3, :3] + rng.normal(scale=1e-3, size=pts.shape)
    return dict(src=src, dst=pts, dst_normals=normals), dict(iterations=5, max_distance=0.2)


# name, inputs, float32 too?, output kind
TABLE = [
    ("integrate_tsdf", integrate_inputs, False),
    ("raycast", raycast_inputs, False),
    ("extract_mesh", mesh_inputs, False),
    ("depth_to_points", camera_inputs, True),
    ("project_to_depth", project_inputs, False),
    ("trilinear_sample", sample_inputs, True),
    ("trilinear_derivative", sample_inputs, True),
    ("sdf_gradient", gradient_inputs, True),
    ("refine_field", refine_inputs, True),
    ("refine_energy", energy_inputs, True),
    ("refine_energy_grad", energy_inputs, True),
    ("data_energy_grad", data_inputs, True),
    ("level_set_energy", level_inputs, True),
    ("level_set_energy_grad", level_inputs, True),
    ("killing_energy", killing_inputs, True),
    ("killing_energy_grad", killing_inputs, True),
    ("smoothness_energy", smoothness_inputs, True),
    ("smoothness_energy_grad", smoothness_inputs, True),
    ("warp_volume", warp_inputs, True),
    ("fuse", fuse_inputs, True),
    ("killing_fusion", solver_inputs, True),
    ("sobolev_fusion", solver_inputs, True),
    ("point_to_plane_icp", icp_inputs, True),
]


def _to_fast(x, dtype):
    return torch.from_numpy(x).to(dtype) if isinstance(x, np.ndarray) and x.dtype.kind == "f" else x


def _compare(name, got, want, tol):
    got = got if isinstance(got, tuple) else (got,)
    want = want if isinstance(want, tuple) else (want,)
    for g, w in zip(got, want):
        g = g.double().numpy() if isinstance(g, torch.Tensor) else np.asarray(g, dtype=np.float64)
        w = np.asarray(w, dtype=np.float64)
        assert g.shape == w.shape, f"{name}: shape {g.shape} but reference {w.shape}"
        np.testing.assert_array_equal(np.isnan(g), np.isnan(w), err_msg=f"{name}: NaN pattern differs")
        ok = ~np.isnan(w)
        scale = max(1.0, float(np.abs(w[ok]).max())) if ok.any() else 1.0
        err = np.abs(g[ok] - w[ok]).max() if ok.any() else 0.0
        assert err <= tol * scale, f"{name}: max |fast - reference| = {err:.3g} (tolerance {tol * scale:.3g})"


@pytest.mark.parametrize("name, build, float32", TABLE, ids=[row[0] for row in TABLE])
@settings(max_examples=4)
@given(seed=st.integers(0, 2**32 - 1))
def test_fast_matches_reference(name, build, float32, seed):
    rng = np.random.default_rng(seed)
    args, kwargs = build(rng)
    want = getattr(reference, name)(**args, **kwargs)
    for dtype in (torch.float64, torch.float32) if float32 else (torch.float64,):
        got = getattr(fast, name)(**{k: _to_fast(v, dtype) for k, v in args.items()}, **kwargs)
        if dtype == torch.float32 and name in F32_ITERATIVE_TOL:
            _compare_iterative_f32(name, got, want, F32_ITERATIVE_TOL[name])
        else:
            _compare(name, got, want, TOL[dtype])


def _compare_iterative_f32(name, got, want, tol):
    """float32 runs of the variational solvers: at most 1 % of the entries beyond `tol` and none beyond
    10 `tol` (relative to the field's largest entry). Where a component of u is near 1e-6 voxel,
    float32 rounds the sample onto a cell face, where the trilinear derivative jumps, so a few voxels
    take a different branch than in float64 and drift apart over the iterations (seen: 4 of 2904
    entries at 7e-3 with a largest entry of 0.26, the same before and after the solver's rewrite)."""
    g, w = got.double().numpy(), np.asarray(want, dtype=np.float64)
    assert g.shape == w.shape, f"{name}: shape {g.shape} but reference {w.shape}"
    scale = max(1.0, float(np.abs(w).max()))
    err = np.abs(g - w)
    assert err.max() <= 10 * tol * scale, f"{name}: max |fast - reference| = {err.max():.3g} (bound {10 * tol * scale:.3g})"
    assert (err > tol * scale).mean() <= 0.01, f"{name}: {(err > tol * scale).mean():.2%} of entries beyond {tol * scale:.3g}"


@settings(max_examples=4)
@given(seed=st.integers(0, 2**32 - 1))
def test_icp_grid_search_matches_the_reference(seed):
    """The torch hashed-grid search (used on accelerators) gives the reference's transform on the CPU too."""
    args, kwargs = icp_inputs(np.random.default_rng(seed))
    want = reference.point_to_plane_icp(**args, **kwargs)
    got = fast.point_to_plane_icp(**{k: torch.from_numpy(v) for k, v in args.items()}, **kwargs, search="grid")
    _compare("point_to_plane_icp(search='grid')", got, want, TOL[torch.float64])


@settings(max_examples=6)
@given(seed=st.integers(0, 2**32 - 1), radius=st.floats(0.02, 0.5))
@example(seed=10001, radius=0.5)                     # a draw that once failed (then on a 0.01 lattice)
def test_grid_nearest_is_exact_within_the_radius(seed, radius):
    """nearest_within == brute force: every match within `radius`, none beyond, ties to the lower index.

    A tie is an equal *squared* distance, the quantity the search compares (docs/SPECIFICATION.md,
    "Conventions"). The points lie on a lattice of step 1/64, so every squared distance is exact in
    float64 and a tie is a true one whatever order the sum is taken in; brute force ranks by the
    squared distance too, never by its square root, which can merge two squared distances one ulp
    apart into a false tie."""
    from fast.icp import _grids, nearest_within
    rng = np.random.default_rng(seed)
    pts = np.round(rng.uniform(0, 1, size=(int(rng.integers(5, 300)), 3)) * 64) / 64   # coarse lattice: real ties
    queries = np.round(rng.uniform(-0.2, 1.2, size=(50, 3)) * 64) / 64
    d, i = nearest_within(_grids(torch.from_numpy(pts), radius), torch.from_numpy(queries), radius)
    dist = np.sqrt(((queries[:, None] - pts[None]) ** 2).sum(axis=2))
    want = np.argmin(((queries[:, None] - pts[None]) ** 2).sum(axis=2), axis=1)  # first minimum: lower index
    near = dist.min(axis=1) <= radius
    assert np.array_equal(i.numpy()[~near], np.full((~near).sum(), -1))
    np.testing.assert_allclose(d.numpy()[near], dist.min(axis=1)[near], atol=1e-12)
    assert np.array_equal(i.numpy()[near], want[near])


def test_grid_nearest_ranks_by_squared_distance_not_its_root():
    """Issue 17's case: two points whose squared distances to the query differ by one ulp
    (0x1.141205bc01a38p-4 and ...a37p-4) share one square root. The search ranks by the squared distance,
    so the second point (the smaller square) wins; a tie rule on the rounded root would say the first."""
    from fast.icp import _grids, nearest_within
    pts = np.array([[0.07, 0.95, 0.02], [0.4, 0.9, 0.08]])
    query = np.array([[0.28, 1.03, -0.11]])
    d2 = ((pts - query) ** 2).sum(axis=1)
    assert d2[1] < d2[0] and np.sqrt(d2[0]) == np.sqrt(d2[1])               # the premise
    d, i = nearest_within(_grids(torch.from_numpy(pts), 0.5), torch.from_numpy(query), 0.5)
    assert i.tolist() == [1]


@pytest.mark.parametrize("kind", ["kdtree_search", "grid_search"])
@settings(max_examples=6)
@given(seed=st.integers(0, 2**32 - 1), radius=st.floats(0.02, 0.3))
def test_icp_searches_with_certified_reuse_are_exact_at_every_step(kind, seed, radius):
    """The ICP searches keep a match without searching when the triangle inequality proves it unchanged;
    along a sequence of moves (small ones and jumps) every answer equals brute force: the nearest point
    within `radius` (ties between duplicated points to the lower index), -1 when there is none."""
    import fast.icp
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 1, size=(int(rng.integers(5, 400)), 3))
    dup = rng.choice(len(pts), size=len(pts) // 10, replace=False)
    pts = np.concatenate([pts, pts[dup]])                                     # exact two-way ties
    search = getattr(fast.icp, kind)(torch.from_numpy(pts), radius)
    queries = rng.uniform(-0.2, 1.2, size=(60, 3))
    for step in range(8):
        scale = 0.3 if step == 4 else radius * 10.0 ** -rng.uniform(0, 3)
        queries = queries + rng.normal(scale=scale, size=queries.shape) * (rng.uniform(size=(60, 1)) < 0.7)
        d, i = search(torch.from_numpy(queries), radius)
        d2 = ((queries[:, None] - pts[None]) ** 2).sum(axis=2)             # ranked as the search ranks
        dist = np.sqrt(d2)
        near = dist.min(axis=1) <= radius
        assert np.array_equal(i.numpy()[~near], np.full((~near).sum(), -1))
        assert np.array_equal(i.numpy()[near], np.argmin(d2, axis=1)[near])
        np.testing.assert_allclose(d.numpy()[near], dist.min(axis=1)[near], atol=1e-12)


@pytest.mark.parametrize("kind", ["kdtree_search", "grid_search"])
def test_icp_searches_reuse_most_answers_under_small_moves(kind):
    import fast.icp
    rng = np.random.default_rng(0)
    pts = torch.from_numpy(rng.uniform(0, 1, size=(2000, 3)))
    search = getattr(fast.icp, kind)(pts, 0.1)
    queries = pts[:500] + 0.01
    search(queries, 0.1)
    moved = queries + 1e-5
    search(moved, 0.1)
    assert (search.ref == moved).all(dim=1).float().mean() < 0.05             # at most 5% queried again
