"""Voxel-based vector field refinement (paper Eq. 6-8), warping and fusion in torch (twin of reference/refine.py).

Fields `v` are `(X, Y, Z, 3)` tensors in voxel units. `refine_field` gathers the band (voxels inside
both truncation bands, observed in both when weights are given) once, by flat index, and iterates on it
alone, so an iteration costs O(band), not O(volume); the gradient of phi_live at x + v is interpolated
from central differences taken on the fly at the cell's corners (`trilinear_with_gradient`), so no
(X, Y, Z, 3) gradient volume is built either; what a point needs of its cell is gathered again only
when the point moves into another cell (`descend_band`). `fuse` has an in-place twin on a set of
voxels for the pipeline (`fuse_region`).
"""
from __future__ import annotations

import math

import torch

from ._checks import as_int, as_positive, as_tensor, check_finite
from .tsdf import (cell_fractions, check_max_weight, check_volume, check_volume_shape, finite_range, gather_cell_lines,
                   interpolate_cell_lines, trilinear_unchecked, trilinear_with_gradient)

_SLAB = 1 << 18        # voxels per pass of the band test (a few MiB of temporaries)
_BAND_CHUNK = 1 << 15  # band voxels iterated together (fewer, larger passes: measured 1.4x faster than 2^13)


def voxel_grid(shape, like: torch.Tensor) -> torch.Tensor:
    """Integer voxel coordinates of every voxel, `(X, Y, Z, 3)` in the dtype of `like`."""
    axes = [torch.arange(n, device=like.device, dtype=like.dtype) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def check_field(v, like: torch.Tensor, name: str = "v") -> torch.Tensor:
    v = as_tensor(v, name)
    if tuple(v.shape) != tuple(like.shape) + (3,):
        raise ValueError(f"{name} has shape {tuple(v.shape)} but the volumes are {tuple(like.shape)}; "
                         f"need {tuple(like.shape) + (3,)}")
    finite_range(v, name)                                                     # one pass (isfinite().all() is 10x slower)
    return v.to(like.device, like.dtype)


def check_pair(a, b, names=("phi_live", "phi_global")) -> tuple[torch.Tensor, torch.Tensor]:
    a = check_volume(a, names[0])
    b = check_volume(b, names[1])
    if a.shape != b.shape:
        raise ValueError(f"{names[1]} has shape {tuple(b.shape)} but {names[0]} has {tuple(a.shape)}; they must match")
    return a, b.to(a.device, a.dtype)


def band_mask(phi_live, phi_global, weight_live=None, weight_global=None) -> torch.Tensor:
    """|phi_live| < 1 and |phi_global| < 1 (and weight > 0 in both where weights are given), `(X, Y, Z)` bool."""
    return _checked_band(phi_live, phi_global, weight_live, weight_global)[0]


def _checked_band(phi_live, phi_global, weight_live=None, weight_global=None):
    """The band mask and the validated `(phi_live, phi_global)`, in one pass over the volumes.

    Slab by slab (each read once from memory, then worked on in cache) it takes each volume's extremes
    (the finiteness check: NaN and inf reach them) and the band test (`in_band`)."""
    names = ["phi_live", "phi_global"]
    vols = [check_volume_shape(phi_live, "phi_live"), check_volume_shape(phi_global, "phi_global")]
    if vols[1].shape != vols[0].shape:
        raise ValueError(f"phi_global has shape {tuple(vols[1].shape)} but phi_live has {tuple(vols[0].shape)}; "
                         "they must match")
    vols[1] = vols[1].to(vols[0].device, vols[0].dtype)
    for w, name in ((weight_live, "weight_live"), (weight_global, "weight_global")):
        if w is not None:
            w = check_volume_shape(w, name)
            if w.shape != vols[0].shape:
                raise ValueError(f"{name} has shape {tuple(w.shape)} but phi_live has {tuple(vols[0].shape)}; "
                                 "they must match")
            vols.append(w.to(vols[0].device))
            names.append(name)
    X, Y, Z = vols[0].shape
    mask = torch.empty((X, Y, Z), dtype=torch.bool, device=vols[0].device)
    extremes = []
    slab = max(1, _SLAB // (Y * Z))
    for i in range(0, X, slab):
        s = [v[i:i + slab] for v in vols]
        extremes.append(torch.stack([torch.stack(torch.aminmax(v)).to(torch.float64) for v in s]))  # (V, 2)
        in_band(*s, out=mask[i:i + slab])
    finite = torch.isfinite(torch.stack(extremes)).all(dim=0).all(dim=1).tolist()
    for ok, v, name in zip(finite, vols, names):
        if not ok:
            check_finite(v, name)                                             # names the first bad element
    return mask, vols[0], vols[1]


def in_band(phi_live: torch.Tensor, phi_global: torch.Tensor, *weights: torch.Tensor, out=None) -> torch.Tensor:
    """`band_mask`'s test, elementwise on tensors of any one shape and unchecked (for values a caller
    gathered from checked volumes: `fast.pipeline.Reconstruction`): |phi_l| < 1 and |phi_g| < 1, and
    every weight given > 0; computed as max(max(|phi_l|, |phi_g|) - 1, -min(weights)) < 0, which is
    exact (t - 1 < 0 iff t < 1 for floats) and cheaper than boolean ops on the CPU."""
    t = torch.maximum(phi_live.abs(), phi_global.abs()).sub_(1.0)                # max |phi| - 1
    if weights:
        w = torch.minimum(weights[0], weights[1]) if len(weights) == 2 else weights[0].clone()
        t = torch.maximum(t, w.neg_().to(t.dtype))
    return torch.lt(t, 0, out=out)


def _band(mask: torch.Tensor):
    """Flat indices `(M,)` of the True voxels of an `(X, Y, Z)` mask and their voxel coordinates `(3, M)` (int64)."""
    flat = torch.nonzero(mask.reshape(-1)).squeeze(1)
    _, Y, Z = mask.shape
    return flat, torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z])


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
    flat, idx = _band(_check_mask(mask, phi_live))
    return band_energy(phi_live, phi_global.reshape(-1).index_select(0, flat), idx.T.to(v.dtype),
                        v.reshape(-1, 3).index_select(0, flat))


def band_energy(phi_live, target, x, v) -> torch.Tensor:
    """Eq. 6 over M voxels: coordinates `x` `(M, 3)` (float), their field `v` `(M, 3)` and phi_global there."""
    residual = trilinear_unchecked(phi_live[..., None], x + v)[:, 0] - target
    return 0.5 * (residual ** 2).sum()


def refine_energy_grad(phi_live, phi_global, v, mask=None) -> torch.Tensor:
    """Eq. 8: (phi_live(x + v) - phi_global(x)) * grad phi_live(x + v), central-difference gradient sampled
    trilinearly; `(X, Y, Z, 3)`, zero outside `mask`."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v = check_field(v, phi_live)
    flat, x = _band(_check_mask(mask, phi_live))
    out = torch.zeros(v.shape, dtype=v.dtype, device=v.device)
    grad = _band_grad(phi_live, phi_global.reshape(-1).index_select(0, flat), x.to(v.dtype),
                      v.reshape(-1, 3).index_select(0, flat).T)
    out.view(-1, 3).index_copy_(0, flat, grad.T)
    return out


def _band_grad(live: torch.Tensor, target: torch.Tensor, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Eq. 8 on M band voxels: live (X, Y, Z), x (3, M) voxel coordinates, v (3, M), target (M,) -> (3, M)."""
    value, grad = trilinear_with_gradient(live, x + v)                       # phi_live(x + v), grad phi_live(x + v)
    return (value - target) * grad                                            # (3, M)


def refine_field(phi_live, phi_global, v0, iterations=30, step=0.1, weight_live=None, weight_global=None,
                 trunc_voxels=4):
    """Eq. 7 on the voxel-distance TSDFs psi = trunc_voxels * phi: v <- v - step * trunc_voxels^2 * E'(v),
    a fixed number of iterations over the band; returns the new field (`reference.refine_field`)."""
    mask, phi_live, phi_global = _checked_band(phi_live, phi_global, weight_live, weight_global)
    v = check_field(v0, phi_live, "v0").clone(memory_format=torch.contiguous_format)
    iterations = as_int(iterations, "iterations", low=0)
    rate = as_positive(step, "step") * as_positive(trunc_voxels, "trunc_voxels") ** 2   # Eq. 7 on psi = s phi
    flat, x = _band(mask)                                                     # (M,), (3, M) band voxels
    rows = v.view(-1, 3)
    vb = descend_band(phi_live, phi_global.reshape(-1).index_select(0, flat), x.to(phi_live.dtype),
                       rows.index_select(0, flat).T.contiguous(), iterations, rate)
    rows.index_copy_(0, flat, vb.T)
    return v


def descend_band(phi_live, target, x, vb, iterations: int, step: float) -> torch.Tensor:
    """Eq. 7 on M band voxels: coordinates `x` `(3, M)`, phi_global there `(M,)`, field `vb` `(3, M)`
    (updated and returned), `step` the rate on phi as given (`refine_field` passes alpha
    trunc_voxels^2); points along the last axis, so every elementwise step runs over contiguous values."""
    for c in range(0, x.shape[1], _BAND_CHUNK):                               # voxels evolve independently: all the
        s = slice(c, c + _BAND_CHUNK)                                         # iterations of a cache-sized chunk
        xc, tc, vc = x[:, s], target[s], vb[:, s]                             # at a time
        cells = lines = None
        for _ in range(iterations):                                           # _band_grad, with each point's
            f, L = cell_fractions(phi_live.shape, xc + vc)                       # cell read again only when the
            if lines is None:                                                 # point has moved into another
                cells, lines = L, list(gather_cell_lines(phi_live, L))
            else:
                moved = torch.nonzero((L != cells).any(dim=0)).squeeze(1)
                if moved.numel():
                    for kept, fresh in zip(lines, gather_cell_lines(phi_live, L[:, moved])):
                        kept[..., moved] = fresh
                    cells[:, moved] = L[:, moved]
            value, grad = interpolate_cell_lines(f, *lines)                              # trilinear_with_gradient's
            vc = vc - step * ((value - tc) * grad)
        vb[:, s] = vc
    return vb


def warp_volume(phi, v) -> torch.Tensor:
    """phi(x + v(x)), trilinear with the border clamped; `(X, Y, Z)`.

    Only voxels with v != 0 are interpolated: at a voxel centre the trilinear weights are 1 for the
    voxel itself and exactly 0 for the other corners, so the sample is phi there bit for bit. The
    refinement's field is zero outside its band, so fusing a 256^3 volume interpolates only the band.
    """
    phi = check_volume(phi, "phi")
    v = check_field(v, phi)
    flat, _ = _band((v != 0).any(dim=-1))                                     # the moving voxels
    out = phi.clone(memory_format=torch.contiguous_format)
    if flat.numel():
        out.view(-1).index_copy_(0, flat, _warped(phi, flat, v.reshape(-1, 3).index_select(0, flat)))
    return out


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
    return _fuse_values(phi_g, w_g, phi_l, w_l, max_weight)


def _fuse_values(phi_g, w_g, phi_l, w_l, max_weight: float):
    """`fuse`'s formula, elementwise on tensors of any (common) shape."""
    total = w_g + w_l
    phi = torch.where(total > 0, (w_g * phi_g + w_l * phi_l) / total.clamp(min=torch.finfo(total.dtype).tiny),
                      torch.ones_like(phi_g)).clamp(-1.0, 1.0)   # convex combination: clip rounding past +-1
    return phi, total.clamp(max=max_weight)


def _warped(phi, flat, v_rows) -> torch.Tensor:
    """phi(x + v) at the voxels `flat` `(M,)` with their field rows `v_rows` `(M, 3)` (`warp_volume`'s samples)."""
    _, Y, Z = phi.shape
    idx = torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z])
    return trilinear_unchecked(phi[..., None], idx.T.to(phi.dtype) + v_rows)[:, 0]


def fuse_region(phi_g, w_g, phi_n, w_n, region, moving, v_moving, max_weight: float) -> None:
    """`fuse_live(phi_g, w_g, phi_n, w_n, v)` written in place into the (contiguous) canonical volume at
    the voxels `region` (flat, any order; repeats allowed), where v is `v_moving` `(M, 3)` at the voxels
    `moving` (inside `region`) and 0 elsewhere.

    Every voxel the whole-volume `fuse_live` would change must lie in `region`: it gets the same
    elementwise arithmetic on the same values (the warped live values where v != 0, `_warped`), so
    the canonical volume ends up as `fuse_live` returns it, bit for bit. The pipeline takes for
    `region` the blocks its live integration touched and the canonical's `active_blocks`: elsewhere
    the live weight is 0 and every canonical voxel is TSDF 1 with a weight within the cap, which
    fusion returns unchanged ((w * 1 + 0) / w = 1 exactly)."""
    G, Wg, L, Wl = (t.view(-1) for t in (phi_g, w_g, phi_n, w_n))
    r = region.reshape(-1)
    phi, w = _fuse_values(G[r], Wg[r], L[r], Wl[r], max_weight)
    if moving.numel():
        pm, wm = _fuse_values(G[moving], Wg[moving], _warped(phi_n, moving, v_moving),
                              _warped(w_n, moving, v_moving), max_weight)
    G[r] = phi.clamp(-1.0, 1.0)
    Wg[r] = w
    if moving.numel():
        G[moving] = pm.clamp(-1.0, 1.0)
        Wg[moving] = wm

