"""Pinhole camera in torch: validation, back-projection and z-buffer projection (twin of reference/camera.py).

Conventions: `K` 3x3 pinhole [[fx, s, cx], [0, fy, cy], [0, 0, 1]], pixel centres at integer (u, v);
`cam_to_world` 4x4 rigid (x_w = R x_c + t); depth `(H, W)` in metres along the optical axis, 0 = no
measurement; NaN, inf and negative depths are errors. Results take the dtype and device of the data
argument (depth or points); K and the pose are validated in float64 and cast to it.
"""
from __future__ import annotations

import math

import torch

from ._checks import as_int, as_points, as_tensor, check_finite

ROTATION_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1|: 7-Scenes ground-truth poses are off by 1.1e-4


def _matrix(x, name: str, shape: tuple) -> torch.Tensor:
    t = as_tensor(x, name)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    check_finite(t, name)
    return t


def check_intrinsics(K, name: str = "K", like: torch.Tensor | None = None) -> torch.Tensor:
    """`K` validated (fx, fy > 0, rows [., ., .], [0, ., .], [0, 0, 1]), in the dtype/device of `like`."""
    K = _matrix(K, name, (3, 3))
    k = K.detach().to("cpu", torch.float64)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"{name} must have positive focal lengths fx = K[0,0], fy = K[1,1], "
                         f"got {k[0, 0].item()}, {k[1, 1].item()}")
    if k[1, 0] != 0 or not torch.equal(k[2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)):
        raise ValueError(f"{name} must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
    return K if like is None else K.to(like.device, like.dtype)


def check_pose(T, name: str = "cam_to_world", like: torch.Tensor | None = None) -> torch.Tensor:
    """`T` validated as a 4x4 rigid transform (bottom row 0 0 0 1, R orthonormal, det +1 within ROTATION_TOLERANCE)."""
    T = _matrix(T, name, (4, 4))
    t = T.detach().to("cpu", torch.float64)
    if not torch.equal(t[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise ValueError(f"{name} must have bottom row [0, 0, 0, 1], got {t[3].tolist()}")
    R = t[:3, :3]
    ortho = (R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max().item()
    det = torch.linalg.det(R).item()
    if ortho > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise ValueError(f"{name} is not a rigid transform: |R^T R - I| = {ortho:.3g}, det R = {det:.6g} "
                         f"(need a rotation within {ROTATION_TOLERANCE})")
    return T if like is None else T.to(like.device, like.dtype)


def check_depth(depth, name: str = "depth") -> torch.Tensor:
    """`depth` as a finite, non-negative `(H, W)` floating tensor (metres, 0 = no measurement)."""
    depth = as_tensor(depth, name)
    if depth.dim() != 2 or depth.numel() == 0:
        raise ValueError(f"{name} must be a non-empty (H, W) depth map, got shape {tuple(depth.shape)}")
    lo, hi = (float(e) for e in torch.aminmax(depth.detach()))  # one pass; NaN and inf reach the extremes
    if not (math.isfinite(lo) and math.isfinite(hi)):
        check_finite(depth, name)
    if lo < 0:
        bad = torch.nonzero(depth < 0)[0].tolist()
        raise ValueError(f"{name} has a negative depth {depth[tuple(bad)].item()} at pixel {tuple(bad)}; "
                         "depth is in metres and 0 means no measurement")
    return depth


def depth_to_points(depth, K, cam_to_world) -> torch.Tensor:
    """World points `(M, 3)` of the pixels with depth > 0, row-major (x_w = R z K^-1 (u, v, 1) + t)."""
    depth = check_depth(depth)
    return points_of_depth(depth, check_intrinsics(K, like=depth), check_pose(cam_to_world, like=depth))


def points_of_depth(depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """`depth_to_points` on inputs checked already (K and T in depth's dtype and device): for callers
    that validated them at their own boundary (`fast.pipeline.Reconstruction`)."""
    rows, cols = torch.nonzero(depth > 0, as_tuple=True)
    z = depth[rows, cols]                                                          # (M,)
    y = (rows.to(depth.dtype) - K[1, 2]) / K[1, 1]
    x = (cols.to(depth.dtype) - K[0, 2] - K[0, 1] * y) / K[0, 0]
    points_cam = torch.stack([x, y, torch.ones_like(x)], dim=1) * z[:, None]      # (M, 3)
    return points_cam @ T[:3, :3].T + T[:3, 3]


def project_points(points_world: torch.Tensor, K: torch.Tensor, T: torch.Tensor):
    """Camera depth z and unrounded pixel coordinates (u, v) of `(N, 3)` world points."""
    p = (points_world - T[:3, 3]) @ T[:3, :3]                                     # (N, 3) = R^T (x - t)
    z = p[:, 2]
    u = (K[0, 0] * p[:, 0] + K[0, 1] * p[:, 1]) / z + K[0, 2]
    v = K[1, 1] * p[:, 1] / z + K[1, 2]
    return z, u, v


def project_to_depth(points_world, K, cam_to_world, height, width) -> torch.Tensor:
    """Z-buffer: each point with z > 0 on its nearest pixel, smallest depth wins, empty pixels 0."""
    points = as_points(points_world, "points_world")
    return zbuffer(points, check_intrinsics(K, like=points), check_pose(cam_to_world, like=points),
                   as_int(height, "height", low=1), as_int(width, "width", low=1))


def zbuffer(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """`project_to_depth` on inputs checked already (K and T in the points' dtype and device)."""
    z, u, v = project_points(points, K, T)
    col = torch.floor(u + 0.5)
    row = torch.floor(v + 0.5)
    hit = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    pixel = row[hit].long() * width + col[hit].long()                             # (M,)
    depth = torch.full((height * width,), float("inf"), dtype=points.dtype, device=points.device)
    depth.scatter_reduce_(0, pixel, z[hit], reduce="amin")
    depth[torch.isinf(depth)] = 0.0
    return depth.reshape(height, width)
