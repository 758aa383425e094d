"""Voxel-based vector field refinement (paper Eq. 6-8), warping and fusion in torch (twin of reference/refine.py).

Fields `v` are `(X, Y, Z, 3)` tensors in voxel units. `refine_field` gathers the band (voxels inside
both truncation bands, observed in both when weights are given) once and iterates on it alone, so an
iteration costs O(band), not O(volume).
"""
from __future__ import annotations

import math

import torch

from ._checks import as_int, as_positive, as_tensor, check_finite
from .tsdf import _sdf_gradient, _trilinear, check_max_weight, check_volume


def voxel_grid(shape, like: torch.Tensor) -> torch.Tensor:
    """Integer voxel coordinates of every voxel, `(X, Y, Z, 3)` in the dtype of `like`."""
    axes = [torch.arange(n, device=like.device, dtype=like.dtype) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def check_field(v, like: torch.Tensor, name: str = "v") -> torch.Tensor:
    v = as_tensor(v, name)
    if tuple(v.shape) != tuple(like.shape) + (3,):
        raise ValueError(f"{name} has shape {tuple(v.shape)} but the volumes are {tuple(like.shape)}; "
                         f"need {tuple(like.shape) + (3,)}")
    check_finite(v, name)
    return v.to(like.device, like.dtype)


def check_pair(a, b, names=("phi_live", "phi_global")) -> tuple[torch.Tensor, torch.Tensor]:
    a = check_volume(a, names[0])
    b = check_volume(b, names[1])
    if a.shape != b.shape:
        raise ValueError(f"{names[1]} has shape {tuple(b.shape)} but {names[0]} has {tuple(a.shape)}; they must match")
    return a, b.to(a.device, a.dtype)


def band_mask(phi_live, phi_global, weight_live=None, weight_global=None) -> torch.Tensor:
    """|phi_live| < 1 and |phi_global| < 1 (and weight > 0 in both where weights are given), `(X, Y, Z)` bool."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    mask = (phi_live.abs() < 1) & (phi_global.abs() < 1)
    for w, name in ((weight_live, "weight_live"), (weight_global, "weight_global")):
        if w is not None:
            w = check_volume(w, name)
            if w.shape != phi_live.shape:
                raise ValueError(f"{name} has shape {tuple(w.shape)} but phi_live has {tuple(phi_live.shape)}; they must match")
            mask &= w.to(phi_live.device) > 0
    return mask


def _check_mask(mask, like: torch.Tensor) -> torch.Tensor:
    if mask is None:
        return torch.ones(like.shape, dtype=torch.bool, device=like.device)
    mask = torch.as_tensor(mask)
    if mask.dtype != torch.bool or mask.shape != like.shape:
        raise ValueError(f"mask must be a bool tensor of shape {tuple(like.shape)}, got {mask.dtype}, {tuple(mask.shape)}")
    return mask.to(like.device)


def refine_energy(phi_live, phi_global, v, mask=None) -> torch.Tensor:
    """Eq. 6: 0.5 * sum over `mask` of (phi_live(x + v) - phi_global(x))^2 (a 0-d tensor)."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v = check_field(v, phi_live)
    mask = _check_mask(mask, phi_live)
    x = voxel_grid(phi_live.shape, phi_live)[mask] + v[mask]                  # (M, 3)
    residual = _trilinear(phi_live[..., None], x)[:, 0] - phi_global[mask]
    return 0.5 * (residual ** 2).sum()


def refine_energy_grad(phi_live, phi_global, v, mask=None) -> torch.Tensor:
    """Eq. 8: (phi_live(x + v) - phi_global(x)) * grad phi_live(x + v), central-difference gradient sampled
    trilinearly; `(X, Y, Z, 3)`, zero outside `mask`."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v = check_field(v, phi_live)
    mask = _check_mask(mask, phi_live)
    idx = torch.nonzero(mask)                                                 # (M, 3)
    out = torch.zeros_like(v)
    out[mask] = _band_grad(phi_live[..., None], _sdf_gradient(phi_live), phi_global[mask], idx.to(v.dtype), v[mask])
    return out


def _band_grad(live: torch.Tensor, grad_live: torch.Tensor, target: torch.Tensor, x: torch.Tensor,
               v: torch.Tensor) -> torch.Tensor:
    """Eq. 8 on M band voxels: x (M, 3) voxel coordinates, v (M, 3), target (M,) -> (M, 3)."""
    p = x + v
    residual = _trilinear(live, p)[:, 0] - target                             # (M,)
    return residual[:, None] * _trilinear(grad_live, p)                       # (M, 3)


def refine_field(phi_live, phi_global, v0, iterations=30, step=0.1, weight_live=None, weight_global=None):
    """Eq. 7: v <- v - step * E'(v), a fixed number of iterations over the band; returns the new field."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v = check_field(v0, phi_live, "v0").clone()
    iterations = as_int(iterations, "iterations", low=0)
    step = as_positive(step, "step")
    mask = band_mask(phi_live, phi_global, weight_live, weight_global)
    idx = torch.nonzero(mask)                                                 # (M, 3) band voxels
    x = idx.to(phi_live.dtype)
    target = phi_global[mask]                                                 # (M,)
    live = phi_live[..., None]
    grad_live = _sdf_gradient(phi_live)                                       # (X, Y, Z, 3), fixed
    vb = v[mask]                                                              # (M, 3)
    for _ in range(iterations):
        vb = vb - step * _band_grad(live, grad_live, target, x, vb)
    v[mask] = vb
    return v


def warp_volume(phi, v) -> torch.Tensor:
    """phi(x + v(x)), trilinear with the border clamped; `(X, Y, Z)`."""
    phi = check_volume(phi, "phi")
    v = check_field(v, phi)
    coords = (voxel_grid(phi.shape, phi) + v).reshape(-1, 3)
    return _trilinear(phi[..., None], coords)[:, 0].reshape(phi.shape)


def fuse(phi_g, w_g, phi_l, w_l, max_weight=math.inf):
    """Weighted average (w_g phi_g + w_l phi_l) / (w_g + w_l), weights summed and capped; unobserved stays 1."""
    phi_g, phi_l = check_pair(phi_g, phi_l, ("phi_g", "phi_l"))
    w_g, w_l = check_pair(w_g, w_l, ("w_g", "w_l"))
    if w_g.shape != phi_g.shape:
        raise ValueError(f"w_g has shape {tuple(w_g.shape)} but phi_g has {tuple(phi_g.shape)}; they must match")
    for w, name in ((w_g, "w_g"), (w_l, "w_l")):
        if bool((w < 0).any()):
            raise ValueError(f"{name} must be >= 0, got {w.min().item():.6g}")
    max_weight = check_max_weight(max_weight)
    w_g, w_l = w_g.to(phi_g.device, phi_g.dtype), w_l.to(phi_g.device, phi_g.dtype)
    total = w_g + w_l
    phi = torch.where(total > 0, (w_g * phi_g + w_l * phi_l) / total.clamp(min=torch.finfo(total.dtype).tiny),
                      torch.ones_like(phi_g)).clamp(-1.0, 1.0)   # convex combination: clip rounding past +-1
    return phi, total.clamp(max=max_weight)
