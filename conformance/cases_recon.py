"""Golden inputs of the dynamic-reconstruction functions (docs/SPECIFICATION.md, "Dynamic reconstruction").

Small analytic scenes: a sphere seen by a pinhole camera (exact depth map), its truncated signed
distance volume, and a moved copy of it. Edge cases: pixels without depth, voxels outside the
truncation band (in front: clamped to 1; far behind: untouched), a camera on the volume's face
(voxels behind it and in its plane), points behind the camera or off the image, a z-buffer
conflict, sample coordinates outside the volume (clamped), fields that leave the band, fusion where
both weights are 0.

Functions that round to pixels or voxels (integration, z-buffer, ray casting) are compared on the
elements that do not change under perturbations of float32 size (`compare.stable_elements`), so
a float32 port owes the reference everything the input determines, and nothing it does not.
"""
from __future__ import annotations

import numpy as np

from .cases import lattice, rng_for, unit_rows

VOXEL = 2.0 ** -6                      # 1/64 m voxels
SHAPE = (16, 16, 16)


def camera(height: int = 24, width: int = 32, f: float = 32.0) -> np.ndarray:
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def pose(angle: float = 0.0, t=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """A camera-to-world transform: rotation by `angle` about `axis` (Rodrigues), then `t`."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    W = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * W + (1 - np.cos(angle)) * W @ W
    T[:3, 3] = t
    return T


def sphere_depth(K, T, height, width, centre, radius) -> np.ndarray:
    """Exact z-depth of a sphere seen from camera-to-world `T`; 0 where a ray misses it."""
    v, u = np.mgrid[0:height, 0:width].astype(float)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    c = T[:3, :3].T @ (np.asarray(centre, float) - T[:3, 3])
    b = d @ c
    disc = b ** 2 - (c @ c - radius ** 2)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc > 0) & (t > 0), t * d[..., 2], 0.0)


def sphere_tsdf(shape, centre_vox, radius_vox, trunc_voxels: float = 4.0) -> np.ndarray:
    grid = np.stack(np.meshgrid(*(np.arange(n, dtype=float) for n in shape), indexing="ij"), -1)
    return np.clip((np.linalg.norm(grid - np.asarray(centre_vox, float), axis=-1) - radius_vox) / trunc_voxels, -1, 1)


def _scene():
    """A sphere of radius 6.5 voxels, 0.5 m in front of an identity camera, and a 16^3 grid around it."""
    centre, radius = np.array([0.01, -0.005, 0.5]), 6.5 * VOXEL
    origin = centre - 7.5 * VOXEL + np.array([0.3, -0.2, 0.1]) * VOXEL    # off the camera's symmetries
    return camera(), centre, radius, origin


def camera_cases():
    r = rng_for("camera")
    K, centre, radius, _ = _scene()
    T = pose(0.3, (0.02, -0.01, 0.05), axis=(0.2, 1.0, 0.1))
    depth = sphere_depth(K, T, 24, 32, centre, radius)
    holes = depth.copy()
    holes[:, 12:15] = 0.0                                                 # pixels without depth
    # points for the z-buffer: on pixel centres +- 0.3 px, two landing on one pixel, one behind, one off
    z = r.uniform(0.3, 0.8, size=40)
    uv = np.c_[r.integers(0, 32, 40), r.integers(0, 24, 40)] + r.uniform(-0.3, 0.3, size=(40, 2))
    cam = np.c_[(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z]
    cam = np.r_[cam, cam[3:4] * 1.25, [[0.0, 0.0, -0.5]], [[5.0, 0.0, 0.5]]]   # farther twin, behind, off the image
    world = cam @ T[:3, :3].T + T[:3, 3]
    # points on the first and last rows and columns, and one pixel outside each edge (dropped)
    edge_uv = np.array([[0, 5], [31, 7], [10, 0], [12, 23], [0, 0], [31, 23],
                        [-1, 6], [32, 8], [14, -1], [16, 24], [-1, -1], [32, 24]], float)
    edge_uv += r.uniform(-0.3, 0.3, size=edge_uv.shape)
    edge_z = r.uniform(0.4, 0.7, size=len(edge_uv))
    edge_cam = np.c_[(edge_uv[:, 0] - K[0, 2]) / K[0, 0] * edge_z, (edge_uv[:, 1] - K[1, 2]) / K[1, 1] * edge_z, edge_z]
    return [
        ("depth_to_points", "sphere", dict(depth=depth, K=K, cam_to_world=T)),
        ("depth_to_points", "pixels_without_depth", dict(depth=holes, K=K, cam_to_world=pose())),
        ("depth_to_points", "no_valid_pixel_but_one", dict(depth=np.where(np.arange(24 * 32).reshape(24, 32) == 77,
                                                                            0.5, 0.0), K=K, cam_to_world=T)),
        ("project_to_depth", "z_buffer", dict(points_world=world, K=K, cam_to_world=T, height=24, width=32)),
        ("project_to_depth", "round_trip", dict(points_world=np.asarray(
            _back_project(depth, K, T)), K=K, cam_to_world=T, height=24, width=32)),
        ("depth_to_points", "focal_length_below_1", dict(depth=depth[::4, ::4], K=np.array(
            [[0.9, 0.0, 0.4], [0.0, 0.8, 0.3], [0.0, 0.0, 1.0]]), cam_to_world=T)),   # normalised image coordinates
        ("project_to_depth", "one_pixel", dict(points_world=edge_cam[:6] @ T[:3, :3].T + T[:3, 3], K=np.array(
            [[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 1.0]]), cam_to_world=T, height=1, width=1)),
        ("project_to_depth", "image_border", dict(points_world=edge_cam @ T[:3, :3].T + T[:3, 3], K=K, cam_to_world=T,
                                                  height=24, width=32)),
    ]


def _back_project(depth, K, T):
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols]
    cam = np.c_[(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z]
    return cam @ T[:3, :3].T + T[:3, 3]


def tsdf_cases():
    r = rng_for("tsdf")
    K, centre, radius, origin = _scene()
    depth = sphere_depth(K, pose(), 24, 32, centre, radius)
    empty = (np.ones(SHAPE), np.zeros(SHAPE))
    prior_w = np.where(r.uniform(size=SHAPE) < 0.4, r.integers(1, 4, size=SHAPE), 0).astype(float)
    prior_f = np.where(prior_w > 0, r.uniform(-1, 1, size=SHAPE), 1.0)
    holes = depth.copy()
    holes[8:14, :] = 0.0
    base = dict(K=K, cam_to_world=pose(), origin=origin, voxel_size=VOXEL)
    # the camera on a plane of voxel centres (inside the volume's box); a dyadic grid, so that z = 0
    # exactly for that plane and the voxels behind have z < 0, in float32 as in float64
    edge_origin = np.array([-8.0, -8.0, 0.0]) * VOXEL
    edge = pose(t=edge_origin + np.array([7.5, 7.5, 4.0]) * VOXEL)
    edge_depth = np.full((24, 32), 4.5 * VOXEL)
    edge_depth[:, :10] = 0.0
    # a wall filling the image and a volume reaching two pixels past every edge of it: the voxels on
    # the image's first and last rows and columns are updated, the ones just outside are not
    border_shape = (36, 28, 6)
    border = dict(K=K, cam_to_world=pose(), origin=np.array([-17.7, -13.6, 32.0 - 2.7]) * VOXEL, voxel_size=VOXEL,
                  tsdf=np.ones(border_shape), weight=np.zeros(border_shape), depth=np.full((24, 32), 0.5 + 0.2 * VOXEL))
    F, W = _integrate_reference(empty, depth, base)
    out = [
        ("integrate_tsdf", "sphere_empty_volume", dict(base, tsdf=empty[0], weight=empty[1], depth=depth)),
        ("integrate_tsdf", "prior_volume_max_weight", dict(base, tsdf=prior_f, weight=prior_w, depth=depth,
                                                           max_weight=2.0)),
        ("integrate_tsdf", "pixels_without_depth", dict(base, tsdf=empty[0], weight=empty[1], depth=holes)),
        ("integrate_tsdf", "narrow_band", dict(base, tsdf=empty[0], weight=empty[1], depth=depth, trunc_voxels=1.5)),
        ("integrate_tsdf", "camera_at_volume_edge", dict(base, tsdf=empty[0], weight=empty[1], depth=edge_depth,
                                                         cam_to_world=edge, origin=edge_origin)),
        ("integrate_tsdf", "image_border", border),
        ("integrate_tsdf", "max_weight_1", dict(base, tsdf=prior_f, weight=prior_w, depth=depth, max_weight=1.0)),
        ("raycast", "sphere", dict(base, tsdf=F, weight=W, height=24, width=32)),
        ("raycast", "moved_camera", dict(base, tsdf=F, weight=W, height=20, width=26, cam_to_world=pose(
            0.05, (0.01, 0.0, -0.02), axis=(1.0, 0.5, 0.0)), K=camera(20, 26, 28.0))),
        ("raycast", "unobserved_everywhere", dict(base, tsdf=empty[0], weight=empty[1], height=6, width=8,
                                                  K=camera(6, 8, 8.0))),
        ("extract_mesh", "sphere", dict(tsdf=F, weight=W, origin=origin, voxel_size=VOXEL)),
        ("extract_mesh", "analytic_sphere", dict(tsdf=sphere_tsdf(SHAPE, (7.3, 7.9, 8.2), 5.1),
                                                 weight=np.ones(SHAPE), origin=np.zeros(3), voxel_size=0.5)),
        ("extract_mesh", "no_surface", dict(tsdf=empty[0], weight=empty[1], origin=origin, voxel_size=VOXEL)),
        # values >= 0 that reach 0: a surface (on the zero voxels), not "no crossing"
        ("extract_mesh", "touching_zero", dict(tsdf=np.where(np.arange(6)[:, None, None] >= 3, 0.0, 0.75)
                                               * np.ones((6, 5, 4)), weight=np.ones((6, 5, 4)), origin=origin,
                                               voxel_size=VOXEL)),
        # both signs among the observed cubes, but no observed cube holds a crossing: an empty mesh
        ("extract_mesh", "crossing_outside_observed", dict(
            tsdf=np.where(np.arange(10)[:, None, None] >= 5, -0.5, 0.5) * np.ones((10, 4, 4)),
            weight=np.where(np.isin(np.arange(10), (4, 5))[:, None, None], 0.0, 1.0) * np.ones((10, 4, 4)),
            origin=origin, voxel_size=VOXEL)),
    ]
    out += raycast_edge_cases()
    vol = sphere_tsdf((9, 10, 11), (4.2, 5.1, 4.7), 3.3)
    coords = np.r_[r.uniform(-1.5, 11.5, size=(60, 3)), [[0, 0, 0], [8, 9, 10], [4, 5, 6], [8.0, -3.0, 12.0]]]
    out += [
        ("trilinear_sample", "scalar_volume", dict(volume=vol, coords_vox=coords)),
        ("trilinear_sample", "vector_volume", dict(volume=r.normal(size=(5, 4, 6, 3)), coords_vox=coords / 2)),
        ("sdf_gradient", "sphere", dict(volume=vol)),
        ("sdf_gradient", "two_voxels_thick", dict(volume=r.uniform(-1, 1, size=(2, 5, 3)))),
        ("trilinear_sample", "two_voxels_thick", dict(volume=r.uniform(-1, 1, size=(2, 5, 3)), coords_vox=coords[:20] / 4)),
    ]
    return out


def raycast_edge_cases():
    """Ray casting's edges, on analytic volumes (weight 1 everywhere) seen by an 8 x 6 camera:

    - ``camera_inside``: the camera inside the volume, a wall ahead and a slab behind it: the march
      starts at the camera (t >= 0), so the slab behind, the first crossing along the whole line, is
      not the hit;
    - ``surface_at_far_face``: a plane just before the box's far face: rays whose last pair of
      samples inside the box ends before the plane miss it (no sample beyond the box);
    - ``vanishing_gradient``: TSDF values alternating -1, 1 along z, whose central differences are 0
      inside: the normal at every hit is the one for a vanishing gradient, -d (facing the camera).
    """
    K = camera(6, 8, 8.0)
    k = np.arange(16, dtype=float)
    inside = np.minimum(np.clip((np.abs(k - 2.5) - 0.8) / 2, -1, 1), np.clip((12.4 - k) / 2, -1, 1))
    far = np.clip((8.8 - np.arange(10, dtype=float)) / 2, -1, 1)
    alternating = np.where(np.arange(8) % 2 == 0, -1.0, 1.0)

    def volume(profile, nx, ny):
        tsdf = np.broadcast_to(profile, (nx, ny, len(profile))).copy()
        return dict(tsdf=tsdf, weight=np.ones_like(tsdf), K=K, height=6, width=8, voxel_size=VOXEL)

    # one pixel on the optical axis (cx = cy = 0): the ray is (0, 0, +-1) exactly, parallel to the box's
    # x and y faces (their slabs hold the camera). Looking along -z, the samples fall on voxel centres
    # and half-voxels, where the profile is exactly 0: a sample at 0 between negative ones is no hit
    # (F(t_n) > 0 is strict), one at 0 after a positive one is (F(t_{n+1}) <= 0), and that last pair
    # of samples ends exactly on the box's far face
    forward = np.array([1.0, 1.0, 0.5, -0.5, -1.0, -1.0])
    backward = np.array([0.0, 1.0, 1.0, -1.0, 0.0, -1.0])              # seen from z = 12: -1, 0, -1, 1, 1, 0
    axis_vol = dict(K=np.array([[8.0, 0.0, 0.0], [0.0, 8.0, 0.0], [0.0, 0.0, 1.0]]), height=1, width=1,
                    origin=np.array([-0.5, -0.5, 3.0]) * VOXEL, voxel_size=VOXEL)
    backwards = np.eye(4)
    backwards[:3, :3] = np.diag([-1.0, 1.0, -1.0])                     # looking along -z
    backwards[:3, 3] = np.array([0.0, 0.0, 12.0]) * VOXEL
    # a plane x = const crossing the box's near face, seen from in front by a wider camera: rays
    # entering just past the plane (TSDF < 0 at the entry, falling along the ray) miss; the march
    # starts at the entry, with no sample before the box
    across = np.clip((7.3 - np.arange(12, dtype=float)) / 2, -1, 1)
    across_tsdf = np.broadcast_to(across[:, None, None], (12, 8, 8)).copy()
    across_vol = dict(tsdf=across_tsdf, weight=np.ones_like(across_tsdf), K=camera(12, 16, 16.0), height=12,
                      width=16, voxel_size=VOXEL, origin=np.array([-5.6, -3.4, 5.2]) * VOXEL, cam_to_world=pose())
    return [
        ("raycast", "surface_across_the_near_face", across_vol),
        ("raycast", "axis_ray", dict(volume(forward, 2, 2), **axis_vol, cam_to_world=pose())),
        ("raycast", "axis_ray_backwards", dict(volume(backward, 2, 2), **axis_vol, cam_to_world=backwards)),
        ("raycast", "camera_inside", dict(volume(inside, 12, 12), origin=np.array([-5.6, -5.3, -6.2]) * VOXEL,
                                          cam_to_world=pose())),
        ("raycast", "surface_at_far_face", dict(volume(far, 8, 8), origin=np.array([-3.6, -3.4, 5.2]) * VOXEL,
                                                cam_to_world=pose())),
        ("raycast", "vanishing_gradient", dict(volume(alternating, 8, 8), origin=np.array([-3.6, -3.4, 5.2]) * VOXEL,
                                               cam_to_world=pose())),
    ]


def _integrate_reference(empty, depth, base):
    import reference

    return reference.integrate_tsdf(empty[0], empty[1], depth, **base)


def field_cases():
    r = rng_for("fields")
    shape = (10, 11, 12)
    live = sphere_tsdf(shape, (5.1, 5.6, 6.2), 3.4)
    canon = sphere_tsdf(shape, (4.6, 5.3, 6.0), 3.4)
    field = r.uniform(-0.7, 0.7, size=shape + (3,))
    w_g = np.where(r.uniform(size=shape) < 0.5, r.integers(1, 5, size=shape), 0).astype(float)
    w_l = np.where(r.uniform(size=shape) < 0.5, 1.0, 0.0)
    w_l[0, 0, 0] = w_g[0, 0, 0] = 0.0                                      # unobserved in both
    small = (6, 6, 6)
    banded = (10, 9, 11)
    band_v0 = r.uniform(-1, 1, size=banded + (3,))
    return [
        ("refine_field", "sphere_shift", dict(phi_live=live, phi_global=canon, v0=np.zeros(shape + (3,)))),
        ("refine_field", "from_a_field_few_steps", dict(phi_live=live, phi_global=canon, v0=0.3 * field,
                                                        iterations=5, step=0.2)),
        ("refine_field", "observed_only", dict(phi_live=live, phi_global=canon, v0=np.zeros(shape + (3,)),
                                               weight_live=w_l, weight_global=w_g)),
        ("refine_field", "zero_iterations", dict(phi_live=live, phi_global=canon, v0=field, iterations=0)),
        ("refine_field", "normalised_units", dict(phi_live=live, phi_global=canon, v0=np.zeros(shape + (3,)),
                                                  iterations=5, trunc_voxels=1.0)),   # Eq. 7 on phi as given
        ("refine_field", "two_voxel_truncation", dict(phi_live=live, phi_global=canon, v0=0.3 * field,
                                                      iterations=5, trunc_voxels=2.0)),  # rate alpha s^2
        ("refine_field", "two_voxels_thick", dict(phi_live=live[3:5], phi_global=canon[3:5],
                                                  v0=np.zeros((2,) + shape[1:] + (3,)), iterations=3)),
        ("warp_volume", "random_field", dict(phi=live, v=field)),
        ("warp_volume", "field_leaves_the_volume", dict(phi=live, v=field * 8.0)),
        ("fuse", "weights", dict(phi_g=canon, w_g=w_g, phi_l=live, w_l=w_l)),
        ("fuse", "capped", dict(phi_g=canon, w_g=w_g, phi_l=live, w_l=w_l, max_weight=3.0)),
        ("killing_fusion", "sphere_shift", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8),
                                                phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8),
                                                iterations=8, min_update=0.0)),
        ("killing_fusion", "from_v0_custom_weights", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8),
                                                          phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8),
                                                          v0=0.2 * r.uniform(-1, 1, size=small + (3,)), iterations=5,
                                                          omega_k=0.3, gamma=0.5, omega_s=0.1, min_update=0.0)),
        ("sobolev_fusion", "sphere_shift", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8),
                                                phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8),
                                                iterations=8, min_update=0.0)),
        ("sobolev_fusion", "small_kernel", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8),
                                                phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8),
                                                iterations=4, lam=0.2, kernel_size=3, min_update=0.0)),
        ("sobolev_fusion", "level_set_variant", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8),
                                                     phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8),
                                                     iterations=5, omega_smooth=0.0, omega_s=0.2, min_update=0.0)),
        ("sobolev_fusion", "strong_smoothing", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8),
                                                    phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8),
                                                    iterations=5, omega_smooth=1.0, min_update=0.0)),
        # a band (truncation 2 voxels) that leaves out the volume's corners, where the field is held at v0
        *[(fn, name, dict(phi_live=sphere_tsdf(banded, (4.7, 4.4, 5.2), 2.6, 2.0),
                          phi_global=sphere_tsdf(banded, (4.3, 4.6, 5.0), 2.6, 2.0), trunc_voxels=2.0,
                          v0=0.1 * band_v0, iterations=6, min_update=0.0, **extra))
          for fn in ("killing_fusion", "sobolev_fusion")
          for name, extra in (("band_union", {}), ("whole_volume", {"band_union_only": False}))],
        # the defaults: 100 iterations at most, stopping at the first update under 0.01 voxel (after
        # 13-15 here); then the 100 iterations run to the end (min_update 0)
        *[(fn, name, dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8), phi_global=sphere_tsdf(
            small, (2.3, 2.5, 2.6), 1.8), **extra))
          for fn in ("killing_fusion", "sobolev_fusion")
          for name, extra in (("defaults", {}), ("hundred_iterations", {"min_update": 0.0}))],
        ("killing_fusion", "two_voxels_thick", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8)[2:4],
                                                    phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8)[2:4],
                                                    iterations=3, min_update=0.0)),
        ("sobolev_fusion", "kernel_size_1", dict(phi_live=sphere_tsdf(small, (2.6, 2.4, 2.5), 1.8),
                                                 phi_global=sphere_tsdf(small, (2.3, 2.5, 2.6), 1.8),
                                                 iterations=4, kernel_size=1, min_update=0.0)),   # S = delta
    ]


def icp_cases():
    r = rng_for("icp")
    # a bumpy surface (every rigid motion constrained) and its analytic normals
    uv = r.uniform(-0.2, 0.2, size=(500, 2))
    h = 0.05 * np.sin(9 * uv[:, 0]) * np.cos(7 * uv[:, 1])
    dst = np.c_[uv, 0.6 + h]
    grad = np.c_[0.45 * np.cos(9 * uv[:, 0]) * np.cos(7 * uv[:, 1]), -0.35 * np.sin(9 * uv[:, 0]) * np.sin(7 * uv[:, 1])]
    normals = np.c_[-grad, np.ones(500)]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    motion = pose(0.02, (0.005, -0.004, 0.003), axis=(0.3, -0.2, 1.0))
    src = (dst[::2] - motion[:3, 3]) @ motion[:3, :3]                      # motion^-1 applied: ICP recovers it
    nudge = pose(0.001, (0.0005, -0.0003, 0.0002), axis=(0.3, -0.2, 1.0))
    return [
        ("point_to_plane_icp", "bumpy_surface", dict(src=src, dst=dst, dst_normals=normals, iterations=15,
                                                     max_distance=0.05)),
        ("point_to_plane_icp", "from_init", dict(src=src, dst=dst, dst_normals=normals, init=pose(0.01, (0.002, 0, 0)),
                                                 iterations=10, max_distance=0.05)),
        ("point_to_plane_icp", "outliers_rejected", dict(src=np.r_[src, lattice(r, 20) + 3.0], dst=dst,
                                                         dst_normals=normals, iterations=15, max_distance=0.03)),
        # two iterations, far from converged: the count of iterations shows in the result
        ("point_to_plane_icp", "two_iterations", dict(src=src, dst=dst, dst_normals=normals, iterations=2,
                                                      max_distance=0.05)),
        # the defaults (20 iterations, 5 cm), with points 10-50 cm off the surface that they reject
        ("point_to_plane_icp", "defaults", dict(src=np.r_[src[:120], src[120:160] + [0.0, 0.0, 0.1]
                                                          + r.uniform(0, 0.4, size=(40, 1)) * [0.0, 0.0, 1.0]],
                                                dst=dst, dst_normals=normals)),
        # exactly 6 matches (the fewest that constrain a rigid motion), the rest 1 m away; one step of a
        # small motion (a step's second-order terms, where parametrisations of the rotation differ, stay
        # under the tolerance)
        ("point_to_plane_icp", "six_matches", dict(src=np.r_[(dst[[6, 80, 154, 240, 322, 460]] - nudge[:3, 3])
                                                             @ nudge[:3, :3], src[:30] + 1.0],
                                                   dst=dst, dst_normals=normals, iterations=1, max_distance=0.05)),
    ]


def mesh_error_cases():
    r = rng_for("mesh_error")
    import trimesh

    gt = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    rec = trimesh.creation.icosphere(subdivisions=1, radius=0.52)
    noisy = rec.vertices + 0.01 * unit_rows(r, len(rec.vertices))
    faces, gt_v, gt_f = np.asarray(rec.faces, np.int64), np.asarray(gt.vertices), np.asarray(gt.faces, np.int64)
    return [
        ("mesh_error", "coarser_larger_sphere", dict(verts=np.asarray(rec.vertices), faces=faces, gt_verts=gt_v,
                                                     gt_faces=gt_f)),
        ("mesh_error", "noisy", dict(verts=noisy, faces=faces, gt_verts=gt_v, gt_faces=gt_f)),
        ("mesh_error", "identical", dict(verts=gt_v, faces=gt_f, gt_verts=gt_v, gt_faces=gt_f)),
    ]


def recon_inputs() -> list[tuple[str, str, dict]]:
    return camera_cases() + tsdf_cases() + field_cases() + icp_cases() + mesh_error_cases()
