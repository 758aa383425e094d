r"""Voxel-based vector field refinement (paper Eq. 6-8), volume warping and weighted fusion.

Vector fields `v` are `(X, Y, Z, 3)` arrays in voxel units: voxel (i, j, k) samples the live volume at
voxel coordinates (i, j, k) + v[i, j, k] (trilinear, clamped at the border).

Band (the paper sums over "x in V" without saying which voxels): refinement runs over the voxels
inside both truncation bands, :math:`|\phi_{live}(\mathbf x)| < 1` and :math:`|\phi_{global}(\mathbf x)| < 1`,
evaluated at the voxel itself when refinement starts, and, when weight volumes are given, observed in
both (weight > 0). Elsewhere one of the two volumes carries no distance information and `v` keeps
its initial value.
"""
from __future__ import annotations

import numpy as np

from ._checks import as_float_array, as_int, as_positive
from .tsdf import check_max_weight, check_volume, sdf_gradient, trilinear_sample


def voxel_grid(shape) -> np.ndarray:
    """Integer voxel coordinates of every voxel, `(X, Y, Z, 3)` float64."""
    return np.stack(np.meshgrid(*(np.arange(n, dtype=np.float64) for n in shape), indexing="ij"), axis=-1)


def check_field(v, shape, name: str = "v") -> np.ndarray:
    v = as_float_array(v, name, shape=(None, None, None, 3))
    if v.shape[:3] != tuple(shape):
        raise ValueError(f"{name} has shape {v.shape} but the volumes are {tuple(shape)}; need {tuple(shape) + (3,)}")
    return v


def check_pair(phi_live, phi_global, names=("phi_live", "phi_global")) -> tuple[np.ndarray, np.ndarray]:
    a = check_volume(phi_live, names[0])
    b = check_volume(phi_global, names[1])
    if a.shape != b.shape:
        raise ValueError(f"{names[1]} has shape {b.shape} but {names[0]} has {a.shape}; they must match")
    return a, b


def band_mask(phi_live, phi_global, weight_live=None, weight_global=None) -> np.ndarray:
    r"""Voxels inside both truncation bands, :math:`|\phi_{live}| < 1 \wedge |\phi_{global}| < 1`, observed in both."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    mask = (np.abs(phi_live) < 1) & (np.abs(phi_global) < 1)
    for w, name in ((weight_live, "weight_live"), (weight_global, "weight_global")):
        if w is not None:
            w = check_volume(w, name)
            if w.shape != phi_live.shape:
                raise ValueError(f"{name} has shape {w.shape} but phi_live has {phi_live.shape}; they must match")
            mask &= w > 0
    return mask


def refine_energy(phi_live, phi_global, v, mask=None) -> float:
    r"""Paper Eq. 6:
    :math:`E(\Psi_V) = \tfrac12 \sum_{\mathbf x} \big(\phi_n(\mathbf x + \mathbf v) - \phi_{global}(\mathbf x)\big)^2`.

    Summed over `mask` (`(X, Y, Z)` bool; None = every voxel); :math:`\phi_n(\mathbf x + \mathbf v)` is trilinear.
    """
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v = check_field(v, phi_live.shape)
    mask = _check_mask(mask, phi_live.shape)
    x = voxel_grid(phi_live.shape)[mask]
    residual = trilinear_sample(phi_live, x + v[mask]) - phi_global[mask]
    return float(0.5 * np.sum(residual ** 2))


def refine_energy_grad(phi_live, phi_global, v, mask=None) -> np.ndarray:
    r"""Paper Eq. 8:
    :math:`E'(\mathbf v) = \big(\phi_n(\mathbf x + \mathbf v) - \phi_{global}(\mathbf x)\big)\,
    \nabla\phi_n(\mathbf x + \mathbf v)`.

    :math:`\nabla\phi_n(\mathbf x + \mathbf v)` is the central-difference gradient (`sdf_gradient`) sampled
    trilinearly at :math:`\mathbf x + \mathbf v`, as the paper writes it (it approximates, but is not exactly,
    the derivative of the trilinear interpolant). `(X, Y, Z, 3)`, zero outside `mask`.
    """
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v = check_field(v, phi_live.shape)
    mask = _check_mask(mask, phi_live.shape)
    return _refine_grad(phi_live, phi_global, sdf_gradient(phi_live), v, mask)


def _refine_grad(phi_live, phi_global, grad_live, v, mask, band=None) -> np.ndarray:
    """Eq. 8 on the voxels of `mask` (their integer coordinates `band`, computed here if not given)."""
    band = np.argwhere(mask).astype(np.float64) if band is None else band
    x = band + v[mask]
    residual = trilinear_sample(phi_live, x) - phi_global[mask]       # phi_n(x + v) - phi_global(x)
    out = np.zeros_like(v)
    out[mask] = residual[:, None] * trilinear_sample(grad_live, x)    # times grad phi_n(x + v)
    return out


def refine_field(phi_live, phi_global, v0, iterations=30, step=0.1, weight_live=None, weight_global=None,
                 trunc_voxels=4):
    r"""Paper Eq. 7: gradient descent :math:`\mathbf v^{(k+1)} = \mathbf v^{(k)} - \alpha E'(\mathbf v^{(k)})` on Eq. 6,
    with Eq. 6 taken on the TSDFs in voxel distances :math:`\psi = s\,\phi`, :math:`s` = `trunc_voxels`:

    .. math:: \mathbf v \leftarrow \mathbf v - \alpha \big(\psi_n(\mathbf x + \mathbf v) - \psi_{global}(\mathbf x)\big)
              \nabla\psi_n(\mathbf x + \mathbf v) = \mathbf v - \alpha s^2 E'_\phi(\mathbf v)

    the units of the KillingFusion / SobolevFusion baselines, so that one `step` means the same in all
    three (docs/SPECIFICATION.md, section 10). `trunc_voxels=1` descends on the normalised TSDF as
    given (this project's convention before 2026-12-18, :math:`s^2` = 16 times weaker at 4 voxels).
    A fixed number of iterations (the paper benchmarks with 30, alpha = 0.1), over the band
    (module docstring). `v0` is `(X, Y, Z, 3)` in voxel units; returns the refined field.
    """
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v = check_field(v0, phi_live.shape, "v0").copy()
    iterations = as_int(iterations, "iterations", low=0)
    step = as_positive(step, "step")
    rate = step * as_positive(trunc_voxels, "trunc_voxels") ** 2  # alpha s^2: Eq. 7 on psi = s phi
    mask = band_mask(phi_live, phi_global, weight_live, weight_global)
    grad_live = sdf_gradient(phi_live)  # the live volume is fixed; only where it is sampled moves
    band = np.argwhere(mask).astype(np.float64)
    for _ in range(iterations):
        v = v - rate * _refine_grad(phi_live, phi_global, grad_live, v, mask, band)
    return v


def warp_volume(phi, v) -> np.ndarray:
    r"""The volume resampled along a vector field: :math:`\phi'(\mathbf x) = \phi(\mathbf x + \mathbf v(\mathbf x))`,
    trilinear."""
    phi = check_volume(phi, "phi")
    v = check_field(v, phi.shape)
    return trilinear_sample(phi, (voxel_grid(phi.shape) + v).reshape(-1, 3)).reshape(phi.shape)


def fuse(phi_g, w_g, phi_l, w_l, max_weight=np.inf):
    r"""Curless and Levoy's weighted average of two TSDFs, weights summed (capped at `max_weight`).

    .. math:: \phi \leftarrow \frac{w_g \phi_g + w_l \phi_l}{w_g + w_l}, \qquad w \leftarrow \min(w_g + w_l, w_{\max})

    Where both weights are 0 the voxel stays unobserved (TSDF 1, weight 0). Returns `(phi, w)`.
    """
    phi_g, phi_l = check_pair(phi_g, phi_l, ("phi_g", "phi_l"))
    w_g, w_l = check_pair(w_g, w_l, ("w_g", "w_l"))
    if w_g.shape != phi_g.shape:
        raise ValueError(f"w_g has shape {w_g.shape} but phi_g has {phi_g.shape}; they must match")
    for w, name in ((w_g, "w_g"), (w_l, "w_l")):
        if w.min() < 0:
            raise ValueError(f"{name} must be >= 0, got {w.min():.6g}")
    max_weight = check_max_weight(max_weight)
    total = w_g + w_l
    seen = total > 0
    phi = np.ones_like(phi_g)
    phi[seen] = (w_g[seen] * phi_g[seen] + w_l[seen] * phi_l[seen]) / total[seen]
    np.clip(phi, -1.0, 1.0, out=phi)       # a convex combination; clip the last-ulp rounding past +-1
    return phi, np.minimum(total, max_weight)


def _check_mask(mask, shape) -> np.ndarray:
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = np.asarray(mask)
    if mask.dtype != bool or mask.shape != tuple(shape):
        raise ValueError(f"mask must be a bool array of shape {tuple(shape)}, got dtype {mask.dtype}, shape {mask.shape}")
    return mask
