"""Pinhole camera: validation of intrinsics, poses and depth maps; back-projection and z-buffer projection.

Conventions (docs/SPECIFICATION.md, Dynamic reconstruction):
- `K` is the 3x3 pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0; pixel (u, v)
  (column, row) has its centre at integer coordinates, as in OpenCV and Open3D.
- `cam_to_world` is a 4x4 rigid transform taking camera coordinates to world coordinates
  (x_w = R x_c + t). Open3D's `extrinsic` is its inverse.
- Depth maps are `(H, W)` float arrays in metres along the optical axis (z, not ray length);
  0 means "no measurement". NaN, inf and negative depths are rejected: a reader that meets a
  sensor's invalid marker must turn it into 0 (`fast.data.io.read_depth` does).
"""
from __future__ import annotations

import numpy as np

from ._checks import as_float_array, as_int, as_points

ROTATION_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1|: 7-Scenes ground-truth poses are off by 1.1e-4


def check_intrinsics(K, name: str = "K") -> np.ndarray:
    """`K` as a validated 3x3 float64 pinhole matrix (fx, fy > 0, last row [0, 0, 1], K[1, 0] = 0)."""
    K = as_float_array(K, name, shape=(3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name} must have positive focal lengths fx = K[0,0], fy = K[1,1], got {K[0, 0]}, {K[1, 1]}")
    if K[1, 0] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
        raise ValueError(f"{name} must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    return K


def check_pose(T, name: str = "cam_to_world") -> np.ndarray:
    """`T` as a validated 4x4 rigid transform: finite, bottom row [0, 0, 0, 1], R orthonormal, det R = +1."""
    T = as_float_array(T, name, shape=(4, 4))
    if np.any(T[3] != (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"{name} must have bottom row [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    ortho = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if ortho > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise ValueError(
            f"{name} is not a rigid transform: |R^T R - I| = {ortho:.3g}, det R = {det:.6g} "
            f"(need a rotation within {ROTATION_TOLERANCE})")
    return T


def check_depth(depth, name: str = "depth") -> np.ndarray:
    """`depth` as a finite, non-negative `(H, W)` float64 array in metres (0 = no measurement)."""
    depth = as_float_array(depth, name, shape=(None, None))
    if np.any(depth < 0):
        bad = np.argwhere(depth < 0)[0]
        raise ValueError(f"{name} has a negative depth {depth[tuple(bad)]} at pixel {tuple(int(i) for i in bad)}; "
                         "depth is in metres and 0 means no measurement")
    return depth


def depth_to_points(depth, K, cam_to_world) -> np.ndarray:
    r"""Back-project the valid pixels of a depth map into world coordinates.

    .. math:: \mathbf x_w = R \, z \, K^{-1} (u, v, 1)^\top + \mathbf t, \quad z = D(v, u) > 0

    Returns `(M, 3)` float64 points, one per pixel with depth > 0, in row-major pixel order
    (the order of `np.nonzero(depth > 0)`).
    """
    depth = check_depth(depth)
    K = check_intrinsics(K)
    T = check_pose(cam_to_world)
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols]
    pixels = np.stack([cols, rows, np.ones_like(cols)], axis=1).astype(np.float64)  # (M, 3) = (u, v, 1)
    rays = np.linalg.solve(K, pixels.T).T                                           # K^{-1} (u, v, 1)
    points_cam = rays * z[:, None]
    return points_cam @ T[:3, :3].T + T[:3, 3]


def project_points(points_world, K, cam_to_world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera depth `z` and pixel coordinates `(u, v)` (not rounded) of world points."""
    T = check_pose(cam_to_world)
    points_cam = (points_world - T[:3, 3]) @ T[:3, :3]  # R^T (x_w - t)
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = points_cam @ K.T
        u = uvw[:, 0] / z
        v = uvw[:, 1] / z
    return z, u, v


def project_to_depth(points_world, K, cam_to_world, height, width) -> np.ndarray:
    r"""Z-buffer rendering of world points into an `(height, width)` depth map.

    Each point with camera depth z > 0 lands on its nearest pixel
    :math:`(\lfloor u + \tfrac12 \rfloor, \lfloor v + \tfrac12 \rfloor)`,
    :math:`(u, v, 1)^\top \propto K R^\top (\mathbf x_w - \mathbf t)`;
    points off the image are dropped; where several land on one pixel the smallest depth wins;
    pixels no point reaches are 0.
    """
    points = as_points(points_world, "points_world")
    K = check_intrinsics(K)
    height = as_int(height, "height", low=1)
    width = as_int(width, "width", low=1)
    z, u, v = project_points(points, K, cam_to_world)
    col = np.floor(u + 0.5)
    row = np.floor(v + 0.5)
    hit = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (row[hit].astype(np.int64), col[hit].astype(np.int64)), z[hit])  # z-buffer
    depth[np.isinf(depth)] = 0.0
    return depth
