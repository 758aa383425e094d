"""Analytic scenes for the reconstruction tests: spheres and planes with exact depth maps and SDFs."""
from __future__ import annotations

import numpy as np


def camera(height: int = 24, width: int = 32, f: float = 30.0) -> np.ndarray:
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    W = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * W + (1 - np.cos(angle)) * W @ W


def pose(axis=(0, 0, 1), angle: float = 0.0, t=(0, 0, 0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation(axis, angle)
    T[:3, 3] = t
    return T


def pixel_rays_cam(K, height, width):
    v, u = np.mgrid[0:height, 0:width].astype(float)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)  # (H, W, 3), z = 1


def sphere_depth(K, cam_to_world, height, width, centre, radius) -> np.ndarray:
    """Exact z-depth of a sphere (world centre, radius); 0 where the ray misses."""
    rays = pixel_rays_cam(K, height, width)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    c = cam_to_world[:3, :3].T @ (np.asarray(centre, float) - cam_to_world[:3, 3])  # centre in the camera
    b = d @ c
    disc = b ** 2 - (c @ c - radius ** 2)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc > 0) & (t > 0), t * d[..., 2], 0.0)


def plane_depth(K, height, width, z: float, tilt: float = 0.0) -> np.ndarray:
    """Depth of the plane z = z0 + tilt * x (camera frame): along each ray z = s, x = s * xr."""
    rays = pixel_rays_cam(K, height, width)
    return z / (1.0 - tilt * rays[..., 0])


def sphere_tsdf(shape, centre_vox, radius_vox, trunc_voxels: float = 4.0) -> np.ndarray:
    """Normalised, truncated signed distance of a sphere, in voxel units."""
    grid = np.stack(np.meshgrid(*(np.arange(n, dtype=float) for n in shape), indexing="ij"), -1)
    sdf = np.linalg.norm(grid - np.asarray(centre_vox, float), axis=-1) - radius_vox
    return np.clip(sdf / trunc_voxels, -1.0, 1.0)


def sphere_volume_setup(n: int = 24, voxel_size: float = 0.01):
    """A sphere in front of an identity camera and a grid around it: (K, T, H, W, centre, radius, origin, vs)."""
    H, W = 48, 64
    K = camera(H, W, f=120.0)   # a pixel is about 0.4 voxel on the sphere
    centre = np.array([0.0, 0.0, 0.5])
    radius = 0.3 * n * voxel_size
    origin = centre - (n - 1) / 2 * voxel_size
    return K, np.eye(4), H, W, centre, radius, origin, voxel_size
