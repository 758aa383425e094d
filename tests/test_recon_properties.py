"""Closed forms and invariants of the reconstruction core, on both paths.

TSDF zero levels of analytic spheres and planes; ray-cast points on the input surface; integrate then
ray-cast gives back the depth map; ICP recovers a known rigid motion to 1e-6; Eq. 6 falls under
`refine_field`; every KillingFusion / SobolevFusion energy term's gradient equals central finite
differences of its energy (each stencil, the Killing divergence part and the sign included).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import fast
import reference
from recon_scenes import camera, plane_depth, pose, sphere_depth, sphere_tsdf, sphere_volume_setup
from conformance.bad_inputs import naming

PATHS = {
    "reference": lambda f, *a, **k: getattr(reference, f)(*a, **k),
    "fast": lambda f, *a, **k: _np(getattr(fast, f)(*_t(a), **{n: _t1(v) for n, v in k.items()})),
}


def _t1(x):
    return torch.from_numpy(x) if isinstance(x, np.ndarray) and x.dtype.kind == "f" else x


def _t(args):
    return [_t1(a) for a in args]


def _np(x):
    if isinstance(x, tuple):
        return tuple(_np(y) for y in x)
    return x.numpy() if isinstance(x, torch.Tensor) else x


path = pytest.mark.parametrize("impl", list(PATHS))


pytestmark = pytest.mark.usefixtures("one_thread")


# --- camera ------------------------------------------------------------------------------------------

@path
def test_back_projection_then_projection_is_the_identity(impl):
    call = PATHS[impl]
    K = camera(24, 32)
    T = pose((1, 2, 3), 0.3, (0.1, -0.2, 0.05))
    depth = plane_depth(K, 24, 32, z=0.8, tilt=0.3)
    depth[5:9, 3:7] = 0.0                                         # a hole stays a hole
    pts = call("depth_to_points", depth, K, T)
    assert pts.shape == ((depth > 0).sum(), 3)
    np.testing.assert_allclose(call("project_to_depth", pts, K, T, 24, 32), depth, atol=1e-12)


@path
def test_zbuffer_keeps_the_nearest_point(impl):
    K = camera(8, 8)
    near = np.array([[0.0, 0.0, 1.0]])
    far = np.array([[0.0, 0.0, 2.0]])
    behind = np.array([[0.0, 0.0, -1.0]])
    depth = PATHS[impl]("project_to_depth", np.concatenate([far, near, behind]), K, np.eye(4), 8, 8)
    centre = (int(np.floor(K[1, 2] + 0.5)), int(np.floor(K[0, 2] + 0.5)))
    assert depth[centre] == 1.0 and np.count_nonzero(depth) == 1


# --- TSDF ----------------------------------------------------------------------------------------------

@path
def test_plane_tsdf_zero_level_and_values(impl):
    """Fronto-parallel plane at z = 0.5: d = clip((0.5 - z) / mu) in front, untouched beyond -mu."""
    call = PATHS[impl]
    n, vs = 16, 0.01
    K = camera(40, 40, f=20.0)
    depth = plane_depth(K, 40, 40, z=0.5)
    origin = np.array([-0.075, -0.075, 0.42])
    F, W = reference.empty_volume((n, n, n))
    F, W = call("integrate_tsdf", F, W, depth, K, np.eye(4), origin, vs)
    z = origin[2] + np.arange(n) * vs
    expect = np.clip((0.5 - z) / (4 * vs), -1, 1)
    clear = np.abs((0.5 - z) + 4 * vs) > 1e-9                     # not on the eta = -mu cut itself
    seen = (0.5 - z) > -4 * vs
    np.testing.assert_allclose(F[n // 2, n // 2][seen & clear], expect[seen & clear], atol=1e-9)
    assert np.all(W[n // 2, n // 2][seen & clear] == 1) and np.all(W[n // 2, n // 2][~seen & clear] == 0)
    assert np.all(F[n // 2, n // 2][~seen & clear] == 1)           # unobserved convention
    assert (~seen & clear).sum() >= 2


@pytest.mark.parametrize("block", [None, (4, 4, 4), (5, 3, 7)])
@settings(max_examples=6)
@given(seed=st.integers(0, 2**32 - 1), float32=st.booleans())
def test_culled_integration_equals_the_per_voxel_pass_bit_for_bit(block, seed, float32):
    """fast.integrate_tsdf skips boxes it proves untouched and gives boxes in free space d = 1 without
    projecting them; that must change nothing: the same bits as projecting every voxel (cull=False),
    on scenes whose volume reaches behind the camera, past the image border and beyond the surface,
    with odd sizes (partial blocks), prior weights above the cap, and in place or not."""
    import fast.tsdf as tsdf_module
    rng = np.random.default_rng(seed)
    dtype = torch.float32 if float32 else torch.float64
    shape = tuple(int(s) for s in rng.integers(17, 41, size=3))
    vs = float(rng.uniform(0.005, 0.02))
    K = camera(48, 64, f=float(rng.uniform(40, 80)))
    T = pose(rng.normal(size=3), rng.uniform(0, 0.4), rng.uniform(-0.1, 0.1, 3))
    centre = T[:3, :3] @ np.array([0.0, 0.0, rng.uniform(0.3, 0.6)]) + T[:3, 3]
    depth = sphere_depth(K, T, 48, 64, centre, rng.uniform(0.05, 0.2))
    depth = np.where(depth > 0, depth, plane_depth(K, 48, 64, z=rng.uniform(0.4, 1.0), tilt=rng.uniform(-0.3, 0.3)))
    depth[rng.uniform(size=depth.shape) < 0.02] = 0.0                     # holes
    origin = centre - np.asarray(shape) * vs * rng.uniform(0.2, 0.8, 3)   # often straddles the camera
    tsdf = torch.from_numpy(rng.uniform(-1, 1, size=shape)).to(dtype)
    weight = torch.from_numpy(rng.integers(0, 4, size=shape).astype(float)).to(dtype)
    cap = float(rng.choice([np.inf, 2.0]))
    args = (torch.from_numpy(depth).to(dtype), K, T, origin, vs)
    want = fast.integrate_tsdf(tsdf, weight, *args, max_weight=cap, cull=False)
    saved = tsdf_module._CULL_BLOCK
    tsdf_module._CULL_BLOCK = block or saved                              # small blocks: many boxes of each kind
    try:
        got = fast.integrate_tsdf(tsdf, weight, *args, max_weight=cap)
        F, W = tsdf.clone(), weight.clone()
        out = fast.integrate_tsdf(F, W, *args, max_weight=cap, inplace=True)
    finally:
        tsdf_module._CULL_BLOCK = saved
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    assert out[0] is F and out[1] is W and torch.equal(F, want[0]) and torch.equal(W, want[1])


def test_integration_flags_are_checked():
    F, W = fast.empty_volume((4, 4, 4))
    K = camera(8, 8, f=8.0)
    for name, bad in (("inplace", 1), ("cull", "yes")):
        with pytest.raises(ValueError, match=naming(name)):
            fast.integrate_tsdf(F, W, torch.ones(8, 8), K, np.eye(4), np.zeros(3), 0.1, **{name: bad})
    with pytest.raises(ValueError, match=naming("inplace")):
        fast.integrate_tsdf(F, F, torch.ones(8, 8), K, np.eye(4), np.zeros(3), 0.1, inplace=True)


def integrated_sphere(call, n: int = 24):
    """A sphere's depth map seen by `sphere_volume_setup`'s camera, integrated into an empty n^3 volume by `call`."""
    K, T, H, W, centre, radius, origin, vs = sphere_volume_setup(n)
    depth = sphere_depth(K, T, H, W, centre, radius)
    F, Wt = reference.empty_volume((n, n, n))
    F, Wt = call("integrate_tsdf", F, Wt, depth, K, T, origin, vs)
    return K, T, H, W, centre, radius, origin, vs, depth, F, Wt


@path
def test_sphere_tsdf_zero_level_lies_on_the_sphere(impl):
    call = PATHS[impl]
    K, T, H, W, centre, radius, origin, vs, depth, F, Wt = integrated_sphere(call)
    verts, faces = call("extract_mesh", F, Wt, origin, vs)
    assert len(faces) > 50
    err = np.abs(np.linalg.norm(verts - centre, axis=1) - radius)
    facing = (verts - centre)[:, 2] < -0.5 * radius               # the part the camera sees head-on
    assert np.median(err) < 0.1 * vs and err[facing].max() < 0.25 * vs
    # faces wound so that their normals point outwards (towards positive TSDF)
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.mean(np.einsum("ij,ij->i", normal, tri.mean(axis=1) - centre) > 0) > 0.95


def _cubes_meshed(verts, faces, origin, vs) -> set:
    """The cube (lower corner, voxel units) of each triangle: the floor of its centroid (the centroid of
    a marching-cubes triangle lies inside the cube that produced it)."""
    centroid = (verts[faces].mean(axis=1) - origin) / vs
    return {tuple(c) for c in np.floor(centroid).astype(int)}


def _cubes_expected(F, Wt) -> set:
    """Brute force: the cubes whose 8 voxels are observed and whose corners change sign (scikit-image's
    test, value > 0), one cube at a time."""
    X, Y, Z = F.shape
    out = set()
    for i, j, k in np.ndindex(X - 1, Y - 1, Z - 1):
        w = Wt[i:i + 2, j:j + 2, k:k + 2]
        f = F[i:i + 2, j:j + 2, k:k + 2]
        if (w > 0).all() and (f > 0).any() and not (f > 0).all():
            out.add((i, j, k))
    return out


@path
@pytest.mark.parametrize("hole", [None, (0, 0, 0), (5, 6, 4), (2, 3, 1), (3, 0, 4)])
def test_mesh_covers_exactly_the_fully_observed_cubes(impl, hole):
    """Every observed cube with a sign change has triangles, no other cube does: one unobserved voxel
    (`hole`, at a corner, an edge or inside) removes exactly the up to 8 cubes it is a corner of."""
    call = PATHS[impl]
    rng = np.random.default_rng(20)
    F = rng.uniform(-1.0, 1.0, size=(6, 7, 5))
    Wt = np.ones_like(F)
    if hole is not None:
        Wt[hole] = 0.0
    origin, vs = np.array([0.1, -0.2, 0.3]), 0.25
    verts, faces = call("extract_mesh", F, Wt, origin, vs)
    want = _cubes_expected(F, Wt)
    assert len(want) > 50 and _cubes_meshed(verts, faces, origin, vs) == want
    if hole is not None:
        touching = {tuple(np.subtract(hole, d)) for d in np.ndindex(2, 2, 2)}
        assert not touching & _cubes_meshed(verts, faces, origin, vs)


@path
@pytest.mark.parametrize("corner", [(0, 0, 0), (-1, -1, -1)])
def test_mesh_of_a_single_negative_corner_voxel(impl, corner):
    """The only crossing lies in the first (or the last) cube of the volume: it is meshed, by one
    triangle cutting off that corner."""
    call = PATHS[impl]
    F = np.ones((4, 5, 3))
    F[corner] = -1.0
    verts, faces = call("extract_mesh", F, np.ones_like(F), np.zeros(3), 1.0)
    cube = tuple(0 if c == 0 else n - 2 for c, n in zip(corner, F.shape))
    assert len(faces) == 1 and _cubes_meshed(verts, faces, np.zeros(3), 1.0) == {cube}


@path
def test_raycast_points_lie_on_the_surface_and_give_back_the_depth(impl):
    """Bounds from the errors measured on this scene (both paths, in voxels: radial max 0.246, median
    0.038; depth max 0.567, median 0.049; normals' smallest cosine to the true one 0.953, median
    0.99934; 720 of 952 pixels hit), each with a margin of 25 % of the error: a ray cast that skips
    the linear refinement of the crossing (hit at the mid-step) exceeds them (radial median 0.10)."""
    call = PATHS[impl]
    K, T, H, W, centre, radius, origin, vs, depth, F, Wt = integrated_sphere(call)
    points, normals = call("raycast", F, Wt, K, T, H, W, origin, vs)
    hit = np.isfinite(points[..., 0])
    assert hit.sum() >= 0.74 * (depth > 0).sum() and not (hit & (depth == 0)).any()
    radial = np.abs(np.linalg.norm(points[hit] - centre, axis=1) - radius) / vs      # on the input surface
    assert radial.max() < 0.31 and np.median(radial) < 0.047
    dz = np.abs(points[hit][:, 2] - depth[hit]) / vs                                 # the depth map comes back
    assert dz.max() < 0.71 and np.median(dz) < 0.062
    outward = (points[hit] - centre) / np.linalg.norm(points[hit] - centre, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", normals[hit], outward)
    assert 1 - cos.min() < 1.25 * 0.0473 and 1 - np.median(cos) < 1.25 * 0.00066


@path
def test_raycast_of_a_rotated_camera_gives_back_its_depth(impl):
    """Integrate two views, ray-cast from each: each depth map within a voxel (pose conventions exercised)."""
    call = PATHS[impl]
    K, _, H, W, centre, radius, origin, vs = sphere_volume_setup(24)
    views = [np.eye(4), pose((0, 1, 0), -0.2, (0.1, 0.0, 0.01))]   # both look at the sphere
    F, Wt = reference.empty_volume((24, 24, 24))
    depths = [sphere_depth(K, T, H, W, centre, radius) for T in views]
    for depth, T in zip(depths, views):
        F, Wt = call("integrate_tsdf", F, Wt, depth, K, T, origin, vs)
    for depth, T in zip(depths, views):
        points, _ = call("raycast", F, Wt, K, T, H, W, origin, vs)
        hit = np.isfinite(points[..., 0]) & (depth > 0)
        z = (points[hit] - T[:3, 3]) @ T[:3, :3][:, 2]
        assert (depth > 0).sum() > 300 and hit.sum() > 0.6 * (depth > 0).sum() and np.abs(z - depth[hit]).max() < vs


@path
def test_fuse_and_max_weight(impl):
    call = PATHS[impl]
    a = np.full((2, 2, 2), 0.5)
    b = np.full((2, 2, 2), -0.5)
    wa, wb = np.full((2, 2, 2), 3.0), np.full((2, 2, 2), 1.0)
    wa[0, 0, 0] = wb[0, 0, 0] = 0.0
    phi, w = call("fuse", a, wa, b, wb, max_weight=3.5)
    assert phi[0, 0, 0] == 1.0 and w[0, 0, 0] == 0.0
    assert np.allclose(phi[1, 1, 1], 0.25) and w[1, 1, 1] == 3.5


# --- ICP -----------------------------------------------------------------------------------------------

def _icp_scene(seed: int):
    """Points on three non-parallel planes (a corner: every motion constrained) with exact normals."""
    rng = np.random.default_rng(seed)
    parts, normals = [], []
    for axis in range(3):
        p = rng.uniform(0, 1, size=(400, 3))
        p[:, axis] = 0.0
        n = np.zeros((400, 3))
        n[:, axis] = 1.0
        parts.append(p)
        normals.append(n)
    p = np.concatenate(parts)
    return p, np.concatenate(normals)


@path
@settings(max_examples=3)
@given(seed=st.integers(0, 2**16), angle=st.floats(0.005, 0.05), shift=st.floats(0.002, 0.02))
def test_icp_recovers_a_known_rigid_motion(impl, seed, angle, shift):
    dst, normals = _icp_scene(seed)
    rng = np.random.default_rng(seed + 1)
    motion = pose(rng.normal(size=3), angle, rng.normal(size=3) * shift)   # dst = motion(src)
    src = (dst - motion[:3, 3]) @ motion[:3, :3]                           # motion^-1 applied to dst
    T = PATHS[impl]("point_to_plane_icp", src, dst, normals, iterations=50, max_distance=0.1)
    assert np.abs(T - motion).max() < 1e-6


@path
def test_icp_with_too_few_matches_is_an_error(impl):
    dst, normals = _icp_scene(0)
    with pytest.raises(ValueError, match=naming("max_distance")):
        PATHS[impl]("point_to_plane_icp", dst + 5.0, dst, normals, max_distance=0.1)


# --- refinement ------------------------------------------------------------------------------------------

@path
def test_eq6_energy_falls_under_refine_field(impl):
    call = PATHS[impl]
    shape = (16, 16, 16)
    phi_global = sphere_tsdf(shape, (7.5, 7.5, 7.5), 4.0)
    phi_live = sphere_tsdf(shape, (8.7, 7.5, 7.0), 4.0)           # shifted by (1.2, 0, -0.5) voxels
    v0 = np.zeros(shape + (3,))
    mask = reference.band_mask(phi_live, phi_global)
    energies = [reference.refine_energy(phi_live, phi_global, v0, mask)]
    v = v0
    for _ in range(4):
        v = call("refine_field", phi_live, phi_global, v, iterations=10)
        energies.append(reference.refine_energy(phi_live, phi_global, v, mask))
    assert all(b < a for a, b in zip(energies, energies[1:]))
    assert energies[-1] < 0.75 * energies[0]
    mean_v = v[mask].mean(axis=0)                                 # the field points along the shift (1.2, 0, -0.5)
    assert mean_v[0] > 0.05 and -mean_v[2] > 0.02 and mean_v[0] > 2 * -mean_v[2] and abs(mean_v[1]) < 1e-9


@path
def test_warp_by_an_integer_shift_is_a_translation(impl):
    phi = sphere_tsdf((12, 12, 12), (5.0, 6.0, 5.5), 3.0)
    v = np.zeros((12, 12, 12, 3))
    v[..., 0] = 1.0
    warped = PATHS[impl]("warp_volume", phi, v)
    np.testing.assert_allclose(warped[:-1], phi[1:], atol=1e-12)


# --- KillingFusion / SobolevFusion energies: gradient == central finite differences ----------------------

def _fd_check(energy, grad, u, rng, n_checks=12, h=1e-5, tol=1e-6):
    g = grad(u)
    idx = [tuple(rng.integers(0, s) for s in u.shape) for _ in range(n_checks)]
    for i in idx:
        up, um = u.copy(), u.copy()
        up[i] += h
        um[i] -= h
        fd = (energy(up) - energy(um)) / (2 * h)
        assert abs(fd - g[i]) < tol * max(1.0, abs(fd)), (i, fd, g[i])
    return g


def _fd_field(rng, shape):
    """A smooth random field plus a little noise, away from integer coordinates (trilinear kinks)."""
    u = 0.3 * np.sin(np.linspace(0, 3, shape[0]))[:, None, None, None] * rng.normal(size=(1, 1, 1, 3))
    return np.broadcast_to(u, shape + (3,)).copy() + rng.uniform(0.15, 0.35, size=shape + (3,))


@pytest.mark.parametrize("gamma", [0.0, 0.1, 1.0])
@path
def test_killing_gradient_matches_finite_differences(impl, gamma):
    rng = np.random.default_rng(3)
    u = rng.normal(size=(6, 5, 7, 3))                             # anisotropic: a swapped axis cannot pass
    call = PATHS[impl]
    _fd_check(lambda x: float(call("killing_energy", x, 0.5, gamma)),
              lambda x: call("killing_energy_grad", x, 0.5, gamma), u, rng, n_checks=25)


def test_killing_gradient_is_minus_twice_the_laplacian_plus_grad_div_inside():
    """Sign and stencils: for a quadratic field the interior gradient is -2 w (Lap u + gamma grad div u)."""
    shape = (9, 9, 9)
    x, y, z = np.meshgrid(*(np.arange(9.0),) * 3, indexing="ij")
    u = np.stack([x * y, y ** 2 + z * x, x * z + 0.5 * z ** 2], axis=-1)
    div = np.gradient(u[..., 0], axis=0) + np.gradient(u[..., 1], axis=1) + np.gradient(u[..., 2], axis=2)
    grad_div = np.stack(np.gradient(div), axis=-1)
    lap = np.stack([sum(np.gradient(np.gradient(u[..., a], axis=b), axis=b) for b in range(3)) for a in range(3)], -1)
    for impl, call in PATHS.items():
        g = call("killing_energy_grad", u, 0.5, 0.1)
        inner = (slice(2, -2),) * 3
        np.testing.assert_allclose(g[inner], (-2 * 0.5 * (lap + 0.1 * grad_div))[inner], atol=1e-9, err_msg=impl)
    assert shape == u.shape[:3]


@path
def test_data_gradient_matches_finite_differences(impl):
    rng = np.random.default_rng(4)
    shape = (7, 8, 6)
    phi_l = sphere_tsdf(shape, (3.2, 3.9, 2.7), 2.5, 3.0)
    phi_g = sphere_tsdf(shape, (3.0, 4.2, 2.5), 2.5, 3.0)
    u = _fd_field(rng, shape)
    call = PATHS[impl]
    _fd_check(lambda x: float(call("data_energy", phi_l, phi_g, x)),
              lambda x: call("data_energy_grad", phi_l, phi_g, x), u, rng, n_checks=25)


@path
def test_level_set_gradient_matches_finite_differences(impl):
    rng = np.random.default_rng(5)
    shape = (7, 8, 6)
    psi = 3.0 * sphere_tsdf(shape, (3.2, 3.9, 2.7), 2.5, 3.0)
    u = _fd_field(rng, shape)
    call = PATHS[impl]
    _fd_check(lambda x: float(call("level_set_energy", psi, x, 0.2, 1.0)),
              lambda x: call("level_set_energy_grad", psi, x, 0.2, 1.0), u, rng, n_checks=25)


@path
def test_smoothness_term_is_tikhonov_and_its_gradient_matches_finite_differences(impl):
    """SobolevFusion's E_smooth = omega/2 sum ||J||_F^2 with forward differences (zero past the last
    voxel), written out here independently of the Killing term it is computed from."""
    rng = np.random.default_rng(6)
    shape = (6, 7, 5)
    u = _fd_field(rng, shape)
    call = PATHS[impl]
    diffs = [np.diff(u[..., a], axis=b, append=u[..., a].take([-1], axis=b)) for a in range(3) for b in range(3)]
    want = 0.5 * 0.3 * sum(float(np.sum(d ** 2)) for d in diffs)
    assert float(call("smoothness_energy", u, 0.3)) == pytest.approx(want, rel=1e-12)
    _fd_check(lambda x: float(call("smoothness_energy", x, 0.3)),
              lambda x: call("smoothness_energy_grad", x, 0.3), u, rng, n_checks=25)


def test_sobolev_kernel_inverts_the_operator():
    for impl in ("reference", "fast"):
        s = _np(__import__(impl).sobolev_kernel(0.1, 7))
        lap = sum(np.roll(s, sh, axis=a) for a in range(3) for sh in (-1, 1)) - 6 * s
        residual = s - 0.1 * lap
        delta = np.zeros_like(s)
        delta[3, 3, 3] = 1.0
        assert abs(s.sum() - 1) < 1e-12 and np.allclose(s, s[::-1, ::-1, ::-1])
        assert np.abs(residual / residual[3, 3, 3] - delta)[1:-1, 1:-1, 1:-1].max() < 1e-9  # (I - lam Lap) s ~ delta


@pytest.mark.parametrize("solver", ["killing_fusion", "sobolev_fusion"])
@path
def test_baselines_reduce_the_misalignment(impl, solver):
    shape = (14, 14, 14)
    phi_global = sphere_tsdf(shape, (6.5, 6.5, 6.5), 3.5)
    phi_live = sphere_tsdf(shape, (7.3, 6.5, 6.5), 3.5)           # live = canonical shifted by +0.8 voxel in x
    u, info = PATHS[impl](solver, phi_live, phi_global, iterations=40, min_update=0.0, return_info=True)
    before = reference.data_energy(phi_live, phi_global, np.zeros(shape + (3,)))
    after = reference.data_energy(phi_live, phi_global, u)
    assert info["iterations"] == 40 and after < 0.5 * before
    near = np.abs(phi_global) < 0.5                               # within 2 voxels of the surface
    assert u[near][:, 0].mean() > 0.2 and np.abs(u[near][:, 1:].mean(axis=0)).max() < 0.02


@path
def test_fuse_stays_within_the_normalised_range(impl):
    """A weighted average of values in [-1, 1] must stay in [-1, 1], last-ulp rounding included."""
    call = PATHS[impl]
    rng = np.random.default_rng(5)
    phi_g = np.where(rng.uniform(size=(8, 8, 8)) < 0.5, 1.0, np.nextafter(1.0, 0.0))
    phi_g[0] = -1.0
    phi_l = np.where(rng.uniform(size=(8, 8, 8)) < 0.5, 1.0, np.nextafter(1.0, 0.0))
    phi_l[0] = np.nextafter(-1.0, 0.0)
    w_g, w_l = rng.uniform(0.1, 7.0, size=(8, 8, 8)), rng.uniform(0.1, 3.0, size=(8, 8, 8))
    phi, w = call("fuse", phi_g, w_g, phi_l, w_l)
    assert np.abs(phi).max() <= 1.0 and np.allclose(w, w_g + w_l)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("float32", [False, True])
def test_raycast_skipping_equals_the_full_march_bit_for_bit(seed, float32, monkeypatch):
    """fast.raycast skips the sample pairs outside the box of observed voxels with TSDF <= 0 (grown by a
    voxel and a half); the full half-voxel march from the volume's entry must give the same bits.
    A small sphere off-centre in a larger volume (most of each ray skipped), random camera poses,
    one camera inside the volume, and a slab of observed negative voxels on the volume's face."""
    rng = np.random.default_rng(seed)
    n, vs = 32, 0.01
    dtype = torch.float32 if float32 else torch.float64
    F = sphere_tsdf((n, n, n), rng.uniform(10, 22, 3), rng.uniform(5, 9))
    W = np.ones_like(F)
    W[rng.random(F.shape) < 0.01] = 0                      # holes in the observation
    F[:, :, 0] = np.where(rng.random((n, n)) < 0.3, -0.5, F[:, :, 0])   # negative voxels on a face
    origin = np.array([-0.155, -0.155, 0.3])
    K = camera(24, 32, f=60.0)
    poses = [np.eye(4), pose((0, 1, 0), rng.uniform(-0.3, 0.3), (rng.uniform(-0.05, 0.05), 0.0, 0.0)),
             pose((1, 0, 0), 0.1, (0.0, 0.0, 0.31))]       # the last camera sits inside the volume
    slab = np.ones_like(F)                                 # one layer of negative voxels: crossings end
    slab[:, :, 17] = -0.2                                  # up to 0.17 voxel before the layer
    hits = []
    for (vol, T) in [((F, W), T) for T in poses] + [((slab, np.ones_like(F)), poses[0])]:
        args = [torch.as_tensor(a, dtype=dtype) for a in vol]
        call = (*args, torch.as_tensor(K, dtype=dtype), torch.as_tensor(T, dtype=dtype), 24, 32,
                torch.as_tensor(origin, dtype=dtype), vs)
        skipped = fast.raycast(*call)
        with monkeypatch.context() as m:
            m.setattr(fast.tsdf, "_crossing_range",
                      lambda cells, K, T, height, width, t_near, n_pairs, *rest: (torch.zeros_like(n_pairs), n_pairs))
            full = fast.raycast(*call)
        hits.append(int(np.isfinite(_np(full[0])[..., 0]).sum()))
        for a, b in zip(skipped, full):
            np.testing.assert_array_equal(_np(a), _np(b))
    assert min(hits) > 20, hits


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_trilinear_weights_are_the_per_axis_products_in_order(dtype):
    """fast.tsdf._interpolate forms the corner weights (w_x w_y) w_z from (1 - f, f) per axis; they must
    be `_corner_weights(f).prod(dim=2)`'s to the bit (ray casting's crossings and the refinement's
    energies depend on the exact values), and the interpolation the same einsum's."""
    from fast.tsdf import _corner_weights, _interpolate
    g = torch.Generator().manual_seed(0)
    f = torch.rand(200_000, 3, generator=g, dtype=dtype)
    f[:1000] = torch.tensor([0.0, 1.0, 0.5], dtype=dtype)                    # the cell's faces
    corners = torch.randn(200_000, 8, 3, generator=g, dtype=dtype)
    want = torch.einsum("nk,nkc->nc", _corner_weights(f).prod(dim=2), corners)
    assert torch.equal(_interpolate(corners, f), want)


@pytest.mark.parametrize("float32", [False, True])
def test_gradient_at_voxels_is_the_gradient_volume_bit_for_bit(float32):
    from fast.tsdf import _gradient_at, sdf_gradient_unchecked
    rng = np.random.default_rng(1)
    phi = torch.from_numpy(rng.uniform(-1, 1, size=(5, 2, 7))).to(torch.float32 if float32 else torch.float64)
    voxels = torch.stack(torch.meshgrid(*(torch.arange(n) for n in phi.shape), indexing="ij"), dim=-1)
    assert torch.equal(_gradient_at(phi, voxels), sdf_gradient_unchecked(phi))


def test_depth_extremes_over_tile_rectangles_are_the_direct_ones():
    """fast.tsdf._range_extremes (the integration's culling: max and min depth over rectangles of tiles,
    from sparse tables built level by level) equals the extremes taken rectangle by rectangle."""
    from fast.tsdf import _range_extremes
    g = torch.Generator().manual_seed(0)
    hi = torch.randn(37, 53, generator=g, dtype=torch.float64)
    lo = torch.randn(37, 53, generator=g, dtype=torch.float64)
    hi[torch.rand(37, 53, generator=g) < 0.3] = -math.inf                     # tiles without depth
    r0 = torch.randint(0, 37, (500,), generator=g)
    r1 = torch.minimum(r0 + torch.randint(0, 37, (500,), generator=g), torch.tensor(36))
    c0 = torch.randint(0, 53, (500,), generator=g)
    c1 = torch.minimum(c0 + torch.randint(0, 53, (500,), generator=g), torch.tensor(52))
    got_hi, got_lo = _range_extremes(hi, lo, r0, r1, c0, c1)
    boxes = list(zip(r0.tolist(), r1.tolist(), c0.tolist(), c1.tolist()))
    assert torch.equal(got_hi, torch.stack([hi[a:b + 1, c:d + 1].max() for a, b, c, d in boxes]))
    assert torch.equal(got_lo, torch.stack([lo[a:b + 1, c:d + 1].min() for a, b, c, d in boxes]))
