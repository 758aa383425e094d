"""TSDF volumes in torch: integration, trilinear sampling, gradients, ray casting, meshing.

Same names and meanings as `reference/tsdf.py` (see its docstrings for the equations): voxel (i, j, k)
at `origin + (i, j, k) * voxel_size`, arrays indexed [i, j, k], TSDF in [-1, 1], truncation
`trunc_voxels * voxel_size`, unobserved voxels weight 0 and TSDF 1. Volumes are single `(X, Y, Z)`
tensors (a 256^3 volume is the unit of work; batch by looping); any float dtype, CPU or CUDA.
"""
from __future__ import annotations

import math

import numpy as np
import skimage.measure
import torch
import trimesh

from ._checks import as_int, as_positive, as_tensor, check_finite
from .camera import check_depth, check_intrinsics, check_pose

_RAY_CHUNK = 16  # ray-marching samples evaluated together per ray


def empty_volume(shape, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """An unobserved volume: TSDF 1, weight 0."""
    shape = tuple(as_int(s, "shape", low=2) for s in shape)
    if len(shape) != 3:
        raise ValueError(f"shape must have three entries (X, Y, Z), got {shape}")
    return (torch.ones(shape, dtype=dtype, device=device), torch.zeros(shape, dtype=dtype, device=device))


def check_volume(volume, name: str, channels: bool = False) -> torch.Tensor:
    """A finite floating `(X, Y, Z)` (or `(X, Y, Z, C)`) tensor with every side at least 2."""
    vol = as_tensor(volume, name)
    if vol.dim() != (4 if channels else 3) or min(vol.shape[:3]) < 2:
        want = "(X, Y, Z, C)" if channels else "(X, Y, Z)"
        raise ValueError(f"{name} must have shape {want} with sides >= 2, got {tuple(vol.shape)}")
    check_finite(vol, name)
    return vol


def check_tsdf(tsdf, weight) -> tuple[torch.Tensor, torch.Tensor]:
    tsdf = check_volume(tsdf, "tsdf")
    weight = check_volume(weight, "weight")
    if weight.shape != tsdf.shape:
        raise ValueError(f"weight has shape {tuple(weight.shape)} but tsdf has {tuple(tsdf.shape)}; they must match")
    if weight.dtype != tsdf.dtype or weight.device != tsdf.device:
        raise ValueError(f"weight ({weight.dtype}, {weight.device}) must match tsdf ({tsdf.dtype}, {tsdf.device})")
    if bool((tsdf.abs() > 1).any()):
        raise ValueError(f"tsdf must be normalised to [-1, 1], got values up to {tsdf.abs().max().item():.6g} in magnitude")
    if bool((weight < 0).any()):
        raise ValueError(f"weight must be >= 0, got {weight.min().item():.6g}")
    return tsdf, weight


def check_grid(origin, voxel_size, like: torch.Tensor) -> tuple[torch.Tensor, float]:
    o = as_tensor(np.asarray(origin, dtype=np.float64) if not isinstance(origin, torch.Tensor) else origin, "origin")
    if tuple(o.shape) != (3,):
        raise ValueError(f"origin must have shape (3,), got {tuple(o.shape)}")
    check_finite(o, "origin")
    return o.to(like.device, like.dtype), as_positive(voxel_size, "voxel_size")


def check_max_weight(max_weight) -> float:
    """A weight cap >= 1 (one frame has weight 1); inf means no cap."""
    if isinstance(max_weight, bool) or not isinstance(max_weight, (int, float, np.integer, np.floating)) \
            or not max_weight >= 1:
        raise ValueError(f"max_weight must be a number >= 1 (inf for no cap), got {max_weight!r}")
    return float(max_weight)


# --- integration -----------------------------------------------------------------------------------

def integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, voxel_size, trunc_voxels=4, max_weight=math.inf):
    """KinectFusion projective update with a capped running average; returns new `(tsdf, weight)`."""
    tsdf, weight = check_tsdf(tsdf, weight)
    depth = check_depth(depth).to(tsdf.device, tsdf.dtype)
    K = check_intrinsics(K, like=tsdf)
    T = check_pose(cam_to_world, like=tsdf)
    origin, voxel_size = check_grid(origin, voxel_size, tsdf)
    mu = as_positive(trunc_voxels, "trunc_voxels") * voxel_size
    max_weight = check_max_weight(max_weight)
    X, Y, Z = tsdf.shape
    height, width = depth.shape
    R, t = T[:3, :3], T[:3, 3]
    # camera coordinates are affine in (i, j, k): p = R^T (origin - t) + voxel_size * (i R^T e_x + j R^T e_y + k R^T e_z)
    base = (origin - t) @ R                                                   # (3,)
    axes = voxel_size * R                                                     # (3 world axes, 3 camera coords)
    ar = [torch.arange(n, device=tsdf.device, dtype=tsdf.dtype) for n in (X, Y, Z)]
    ij = [base[c] + ar[0][:, None] * axes[0, c] + ar[1][None, :] * axes[1, c] for c in range(3)]  # (X, Y) each
    kz = [ar[2] * axes[2, c] for c in range(3)]                               # (Z,) each
    depth_flat = depth.reshape(-1)
    new_tsdf, new_weight = torch.empty_like(tsdf), torch.empty_like(weight)
    slab = max(1, (1 << 20) // (Y * Z))  # ~1M voxels at a time: the temporaries stay in cache
    for i0 in range(0, X, slab):
        i1 = min(X, i0 + slab)
        px, py, pz = (ij[c][i0:i1, :, None] + kz[c] for c in range(3))        # (S, Y, Z) each
        inv_z = torch.reciprocal(pz)
        col = torch.floor((K[0, 0] * px + K[0, 1] * py) * inv_z + (K[0, 2] + 0.5))   # nearest pixel column
        row = torch.floor(K[1, 1] * py * inv_z + (K[1, 2] + 0.5))
        on_image = (pz > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        pixel = torch.where(on_image, row * width + col, 0.0).long()          # (z <= 0 gives inf / NaN: masked)
        measured = depth_flat[pixel]                                          # meaningful where on_image
        eta = measured - pz
        update = on_image & (measured > 0) & (eta >= -mu)
        d = torch.clamp(eta / mu, max=1.0)
        F, W = tsdf[i0:i1], weight[i0:i1]
        new_tsdf[i0:i1] = torch.where(update, (W * F + d) / (W + 1), F)
        new_weight[i0:i1] = torch.where(update, torch.clamp(W + 1, max=max_weight), W)
    return new_tsdf, new_weight


# --- interpolation and gradients -------------------------------------------------------------------

def _trilinear(volume: torch.Tensor, coords: torch.Tensor, derivative: bool = False) -> torch.Tensor:
    """Trilinear value `(N, C)` (or its coordinate derivative `(N, C, 3)`) of a `(X, Y, Z, C)` volume."""
    X, Y, Z, C = volume.shape
    size = torch.tensor([X, Y, Z], dtype=coords.dtype, device=coords.device)
    clamped = torch.minimum(torch.clamp(coords, min=0.0), size - 1)           # (N, 3)
    lower = torch.minimum(torch.floor(clamped), size - 2)
    f = clamped - lower                                                       # (N, 3) in [0, 1]
    lower = lower.long()
    flat = volume.reshape(-1, C)
    base = (lower[:, 0] * Y + lower[:, 1]) * Z + lower[:, 2]                  # (N,)
    corners = torch.stack([flat[base + (a * Y + b) * Z + c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], 1)  # (N, 8, C)
    bits = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)],
                        dtype=coords.dtype, device=coords.device)             # (8, 3)
    w = bits[None] * f[:, None] + (1 - bits[None]) * (1 - f[:, None])         # (N, 8, 3) per-axis weights
    if not derivative:
        return torch.einsum("nk,nkc->nc", w.prod(dim=2), corners)
    inside = ((coords >= 0) & (coords <= size - 1)).to(coords.dtype)          # (N, 3): 0 where clamped
    sign = 2 * bits - 1                                                       # (8, 3)
    out = []
    for axis in range(3):
        others = [ax for ax in range(3) if ax != axis]
        wa = sign[None, :, axis] * w[:, :, others[0]] * w[:, :, others[1]]    # (N, 8)
        out.append(torch.einsum("nk,nkc->nc", wa, corners) * inside[:, axis:axis + 1])
    return torch.stack(out, dim=-1)                                           # (N, C, 3)


def _coords(coords_vox, like: torch.Tensor) -> torch.Tensor:
    c = as_tensor(coords_vox, "coords_vox")
    if c.dim() != 2 or c.shape[1] != 3 or c.shape[0] == 0:
        raise ValueError(f"coords_vox must have shape (N, 3) with N > 0, got {tuple(c.shape)}")
    check_finite(c, "coords_vox")
    return c.to(like.device, like.dtype)


def _as_channels(volume) -> tuple[torch.Tensor, bool]:
    vol = as_tensor(volume, "volume")
    if vol.dim() not in (3, 4) or min(vol.shape[:3]) < 2:
        raise ValueError(f"volume must have shape (X, Y, Z) or (X, Y, Z, C) with sides >= 2, got {tuple(vol.shape)}")
    check_finite(vol, "volume")
    return (vol[..., None], True) if vol.dim() == 3 else (vol, False)


def trilinear_sample(volume, coords_vox) -> torch.Tensor:
    """Trilinear interpolation at voxel coordinates `(N, 3)`, clamped to [0, n - 1]: `(N,)` or `(N, C)`."""
    vol, scalar = _as_channels(volume)
    out = _trilinear(vol, _coords(coords_vox, vol))
    return out[:, 0] if scalar else out


def trilinear_derivative(volume, coords_vox) -> torch.Tensor:
    """Exact derivative of `trilinear_sample` with respect to the coordinates: `(N, 3)` or `(N, C, 3)`."""
    vol, scalar = _as_channels(volume)
    out = _trilinear(vol, _coords(coords_vox, vol), derivative=True)
    return out[:, 0] if scalar else out


def _sdf_gradient(phi: torch.Tensor) -> torch.Tensor:
    grad = torch.empty(phi.shape + (3,), dtype=phi.dtype, device=phi.device)  # (X, Y, Z, 3)
    for axis in range(3):
        p = phi.movedim(axis, 0)
        g = grad[..., axis].movedim(axis, 0)                                  # a view into grad
        g[1:-1] = 0.5 * (p[2:] - p[:-2])
        g[0] = p[1] - p[0]
        g[-1] = p[-1] - p[-2]
    return grad


def sdf_gradient(volume) -> torch.Tensor:
    """Central differences per voxel (one-sided at the border), `(X, Y, Z, 3)`, TSDF units per voxel."""
    return _sdf_gradient(check_volume(volume, "volume"))


# --- ray casting ------------------------------------------------------------------------------------

def pixel_rays(K: torch.Tensor, T: torch.Tensor, height: int, width: int):
    """Camera centre (3,) and unit world directions (H * W, 3) through the pixel centres, row-major."""
    v, u = torch.meshgrid(torch.arange(height, device=K.device, dtype=K.dtype),
                          torch.arange(width, device=K.device, dtype=K.dtype), indexing="ij")
    y = (v.reshape(-1) - K[1, 2]) / K[1, 1]
    x = (u.reshape(-1) - K[0, 2] - K[0, 1] * y) / K[0, 0]
    rays = torch.stack([x, y, torch.ones_like(x)], dim=1) @ T[:3, :3].T      # (H W, 3)
    return T[:3, 3], rays / rays.norm(dim=1, keepdim=True)


def raycast(tsdf, weight, K, cam_to_world, height, width, origin, voxel_size):
    """First + to - zero crossing per pixel ray (half-voxel steps, linear refinement); `(points, normals)`,
    each `(height, width, 3)` in world coordinates, NaN for misses (see reference.raycast)."""
    tsdf, weight = check_tsdf(tsdf, weight)
    K = check_intrinsics(K, like=tsdf)
    T = check_pose(cam_to_world, like=tsdf)
    height = as_int(height, "height", low=1)
    width = as_int(width, "width", low=1)
    origin, voxel_size = check_grid(origin, voxel_size, tsdf)
    o, d = pixel_rays(K, T, height, width)
    size = torch.tensor(tsdf.shape, dtype=tsdf.dtype, device=tsdf.device)
    lo, hi = origin, origin + (size - 1) * voxel_size
    nonzero = d != 0
    safe = torch.where(nonzero, d, torch.ones_like(d))
    t1, t2 = (lo - o) / safe, (hi - o) / safe                                # (R, 3)
    inf = torch.full_like(t1, math.inf)
    t_near = torch.where(nonzero, torch.minimum(t1, t2), -inf).amax(dim=1).clamp(min=0.0)
    t_far = torch.where(nonzero, torch.maximum(t1, t2), inf).amin(dim=1)
    inside_slab = (nonzero | ((o >= lo) & (o <= hi))).all(dim=1)
    step = 0.5 * voxel_size
    n_pairs = torch.floor((t_far - t_near) / step)                            # samples 0..n_pairs lie in the box
    n_pairs = torch.where(inside_slab, n_pairs, torch.zeros_like(n_pairs))
    values = tsdf[..., None]
    observed = (weight > 0).to(tsdf.dtype)[..., None]
    t_hit = torch.full((d.shape[0],), math.nan, dtype=tsdf.dtype, device=tsdf.device)
    active = torch.nonzero(n_pairs >= 1).squeeze(1)                           # rays still marching
    start = 0
    n_samples = _RAY_CHUNK + 1
    offsets = torch.arange(n_samples, device=tsdf.device, dtype=tsdf.dtype)
    while active.numel():
        t = t_near[active, None] + (start + offsets) * step                   # (A, S)
        p = (o + t[..., None] * d[active, None] - origin) / voxel_size        # (A, S, 3) voxel coords
        flat = p.reshape(-1, 3)
        f = _trilinear(values, flat)[:, 0].reshape(t.shape)                   # (A, S)
        ok = _all_corners(observed, flat).reshape(t.shape)
        pair = start + offsets[:-1]                                           # pair index of (s, s + 1)
        crossing = ok[:, :-1] & ok[:, 1:] & (f[:, :-1] > 0) & (f[:, 1:] <= 0) & (pair[None] < n_pairs[active, None])
        any_hit = crossing.any(dim=1)
        first = torch.argmax(crossing.to(torch.uint8), dim=1)                 # first True (0 if none)
        rows = torch.nonzero(any_hit).squeeze(1)
        s = first[rows]
        fa, fb = f[rows, s], f[rows, s + 1]
        t_hit[active[rows]] = t[rows, s] + step * fa / (fa - fb)
        start += _RAY_CHUNK
        keep = ~any_hit & (n_pairs[active] > start)
        active = active[keep]
    points = torch.full((d.shape[0], 3), math.nan, dtype=tsdf.dtype, device=tsdf.device)
    normals = torch.full_like(points, math.nan)
    hit = torch.isfinite(t_hit)
    if bool(hit.any()):
        ph = o + t_hit[hit, None] * d[hit]
        g = _trilinear(_sdf_gradient(tsdf), (ph - origin) / voxel_size)
        norm = g.norm(dim=1, keepdim=True)
        points[hit] = ph
        normals[hit] = torch.where(norm > 1e-12, g / norm.clamp(min=1e-12), -d[hit])
    return points.reshape(height, width, 3), normals.reshape(height, width, 3)


def _all_corners(observed: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """True where all 8 voxels around each coordinate are observed (a trilinear sample of the 0/1
    indicator equals 1 exactly when every corner with a nonzero weight is 1, so test the corners)."""
    X, Y, Z, _ = observed.shape
    size = torch.tensor([X, Y, Z], dtype=coords.dtype, device=coords.device)
    lower = torch.minimum(torch.floor(torch.minimum(coords.clamp(min=0.0), size - 1)), size - 2).long()
    flat = observed.reshape(-1)
    base = (lower[:, 0] * Y + lower[:, 1]) * Z + lower[:, 2]
    ok = torch.ones(coords.shape[0], dtype=torch.bool, device=coords.device)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                ok &= flat[base + (a * Y + b) * Z + c] > 0
    return ok


# --- meshes -----------------------------------------------------------------------------------------

def extract_mesh(tsdf, weight, origin, voxel_size) -> tuple[torch.Tensor, torch.Tensor]:
    """Marching cubes (scikit-image, Lewiner) at level 0 over fully observed cubes; `verts (V, 3)` in
    world units (dtype of `tsdf`), `faces (F, 3)` int64, normals towards positive TSDF. Runs on the CPU."""
    tsdf, weight = check_tsdf(tsdf, weight)
    origin, voxel_size = check_grid(origin, voxel_size, tsdf)
    obs = weight > 0
    cube = torch.zeros_like(obs)
    X, Y, Z = obs.shape
    cube[:-1, :-1, :-1] = torch.stack([obs[a:X - 1 + a, b:Y - 1 + b, c:Z - 1 + c]
                                       for a in (0, 1) for b in (0, 1) for c in (0, 1)]).all(dim=0)
    empty = (torch.zeros((0, 3), dtype=tsdf.dtype, device=tsdf.device),
             torch.zeros((0, 3), dtype=torch.int64, device=tsdf.device))
    values = tsdf[cube]
    if values.numel() == 0 or values.min() > 0 or values.max() < 0:
        return empty
    try:
        verts, faces, _, _ = skimage.measure.marching_cubes(tsdf.detach().cpu().numpy(), level=0.0,
                                                            mask=cube.cpu().numpy(), method="lewiner",
                                                            gradient_direction="descent")  # outward normals (positive volume)
    except RuntimeError:  # no crossing inside the observed cubes
        return empty
    verts = torch.from_numpy(verts.astype(np.float64)).to(tsdf.device, tsdf.dtype)
    return origin + verts * voxel_size, torch.from_numpy(faces.astype(np.int64)).to(tsdf.device)


def mesh_error(verts, faces, gt_verts, gt_faces) -> dict:
    """Vertex-to-surface distances (exact point-triangle, via trimesh on the CPU): mean, median, rmse,
    and the symmetric mean of both directions. Same as reference.mesh_error."""
    arrays = []
    for x, name in ((verts, "verts"), (gt_verts, "gt_verts")):
        t = as_tensor(x, name)
        if t.dim() != 2 or t.shape[1] != 3 or t.shape[0] == 0:
            raise ValueError(f"{name} must have shape (V, 3) with V > 0, got {tuple(t.shape)}")
        check_finite(t, name)
        arrays.append(t.detach().cpu().double().numpy())
    tris = []
    for f, name, n in ((faces, "faces", len(arrays[0])), (gt_faces, "gt_faces", len(arrays[1]))):
        f = torch.as_tensor(f)
        if f.is_floating_point() or f.dim() != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"{name} must be a non-empty (F, 3) integer tensor, got {f.dtype}, {tuple(f.shape)}")
        if f.min() < 0 or f.max() >= n:
            raise ValueError(f"{name} indexes vertices outside [0, {n})")
        tris.append(f.cpu().numpy())
    mesh = trimesh.Trimesh(arrays[0], tris[0], process=False)
    gt_mesh = trimesh.Trimesh(arrays[1], tris[1], process=False)
    _, d_rec, _ = trimesh.proximity.closest_point(gt_mesh, arrays[0])
    _, d_gt, _ = trimesh.proximity.closest_point(mesh, arrays[1])
    return {"mean": float(np.mean(d_rec)), "median": float(np.median(d_rec)),
            "rmse": float(np.sqrt(np.mean(d_rec ** 2))),
            "symmetric_mean": float(0.5 * (np.mean(d_rec) + np.mean(d_gt)))}
