"""Surface normals of point clouds by PCA over the k nearest neighbours (torch twin of `reference/normals.py`)."""
from __future__ import annotations

import numpy as np
import torch

from ._checks import as_batched, as_int, check_finite
from .neighbours import knn_unchecked


def _as_viewpoint(viewpoint) -> torch.Tensor:
    """Any real-valued sequence, array or tensor (integers included) as a float64 tensor."""
    if isinstance(viewpoint, torch.Tensor):
        if viewpoint.dtype == torch.bool or viewpoint.is_complex():
            raise ValueError(f"viewpoint must be real-valued, got dtype {viewpoint.dtype}")
        return viewpoint.to(torch.float64)
    try:
        arr = np.asarray(viewpoint)
    except Exception as exc:
        raise ValueError(f"viewpoint could not be read as an array: {exc}") from None
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"viewpoint must be real-valued, got dtype {arr.dtype}")
    return torch.from_numpy(arr.astype(np.float64))


def _covariance(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The six entries `(6, B, N)` (xx, yy, zz, xy, xz, yz) of each neighbourhood's scatter matrix `C`.

    `idx (B, N, k)`; coordinates are gathered axis by axis (contiguous planes), centred on the
    neighbourhood mean, and the products summed over the k neighbours.
    """
    b, n, k = idx.shape
    flat = idx.reshape(b, n * k)
    c = [torch.gather(points[..., a], 1, flat).view(b, n, k) for a in range(3)]  # 3 x (B, N, k)
    c = [v - v.mean(dim=-1, keepdim=True) for v in c]
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    return torch.stack([(c[i] * c[j]).sum(dim=-1) for i, j in pairs])  # (6, B, N)


def _smallest_eigenvector(cov: torch.Tensor) -> torch.Tensor:
    r"""Eigenvector `(B, N, 3)` of the smallest eigenvalue of symmetric 3x3 matrices given as `cov (6, B, N)`.

    Closed form (Smith 1961): with `q = tr C / 3`, `p = \sqrt{tr (C - qI)^2 / 6}` and
    `r = \det((C - qI) / p) / 2`, the eigenvalues are `q + 2p \cos(\phi + 2\pi j / 3)`,
    `\phi = \arccos(r) / 3`; the smallest is `j = 1`. Its eigenvector is orthogonal to the rows of
    `C - \lambda I`, so it is the largest of the three cross products of those rows. That
    product's norm is about `(\lambda_1 - \lambda_0)(\lambda_2 - \lambda_0)`: where it is below
    `1e-3` of `(\lambda_2 - \lambda_0)^2` (a near-repeated smallest eigenvalue, or all equal),
    the eigenvector is ill-conditioned and those few rows are solved by `torch.linalg.eigh`.
    Error otherwise: the eigenvalue is exact to a few `eps * |C|`, moving the vector by about
    that over the eigenvalue gap.
    """
    xx, yy, zz, xy, xz, yz = cov
    q = (xx + yy + zz) / 3
    a, d, f = xx - q, yy - q, zz - q  # diagonal of C - qI
    p2 = (a * a + d * d + f * f + 2 * (xy * xy + xz * xz + yz * yz)) / 6
    p = p2.sqrt().clamp_min(torch.finfo(cov.dtype).tiny)
    det = a * (d * f - yz * yz) - xy * (xy * f - yz * xz) + xz * (xy * yz - d * xz)
    r = (det / (2 * p * p * p).clamp_min(torch.finfo(cov.dtype).tiny)).clamp(-1, 1)
    phi = torch.acos(r) / 3
    lam = q + 2 * p * torch.cos(phi + 2 * torch.pi / 3)  # smallest eigenvalue
    spread = 2 * p * (torch.cos(phi) - torch.cos(phi + 2 * torch.pi / 3))  # lambda_2 - lambda_0
    r0 = torch.stack([xx - lam, xy, xz], dim=-1)  # (B, N, 3): rows of C - lambda I
    r1 = torch.stack([xy, yy - lam, yz], dim=-1)
    r2 = torch.stack([xz, yz, zz - lam], dim=-1)
    cands = torch.stack([torch.linalg.cross(r0, r1), torch.linalg.cross(r0, r2), torch.linalg.cross(r1, r2)])  # (3, B, N, 3)
    norm2 = (cands * cands).sum(dim=-1)  # (3, B, N)
    best = norm2.argmax(dim=0)  # (B, N)
    vec = torch.gather(cands, 0, best[None, ..., None].expand(1, *best.shape, 3))[0]  # (B, N, 3)
    top = norm2.amax(dim=0)  # (B, N)
    bad = ~(top > (1e-3 * spread * spread) ** 2)  # ill-conditioned rows (or not finite)
    if bool(bad.any()):
        m = torch.stack([torch.stack([xx, xy, xz], -1), torch.stack([xy, yy, yz], -1), torch.stack([xz, yz, zz], -1)], -2)
        vec[bad] = torch.linalg.eigh(m[bad])[1][..., 0]
    return vec


def estimate_normals(points, k=16, viewpoint=(0.0, 0.0, 0.0)):
    r"""Unit normals `(B, N, 3)` of `points (B, N, 3)` (or `(N, 3)` -> `(N, 3)`).

    For each point, its `k` nearest neighbours (the point itself included, ties to the lower
    index) with mean `\bar p`; the normal is the eigenvector of the smallest eigenvalue of
    `C = \sum_j (p_j - \bar p)(p_j - \bar p)^T`, flipped so that `n . (viewpoint - p) >= 0`.
    The eigenvector comes in closed form (`_smallest_eigenvector`); where the smallest eigenvalue
    is not well separated (collinear or duplicate points) it comes from `torch.linalg.eigh`, which
    returns orthonormal eigenvectors even for a degenerate `C`, so the result is a unit vector,
    never NaN; its direction is then any the solver picks within the degenerate eigenspace. When
    `points` requires a gradient, `eigh` is used throughout (differentiable).

    `viewpoint` is `(3,)` (all clouds) or `(B, 3)` (one per cloud). `3 <= k <= N`. Half-precision
    points (float16, bfloat16) are computed in float32 and returned in their dtype.
    """
    points, unbatched = as_batched(points, "points")
    if points.dtype in (torch.float16, torch.bfloat16):  # as knn does; eigh and acos have no half kernels
        return estimate_normals(points.float()[0] if unbatched else points.float(), k, viewpoint).to(points.dtype)
    b, n, _ = points.shape
    k = as_int(k, "k", low=3, high=n)
    view = _as_viewpoint(viewpoint).to(device=points.device, dtype=points.dtype)
    if view.shape == (3,):
        view = view.expand(b, 3)
    if view.shape != (b, 3):
        raise ValueError(f"viewpoint must have shape (3,) or ({b}, 3), got {tuple(view.shape)}")
    check_finite(view, "viewpoint")
    with torch.no_grad():
        _, idx = knn_unchecked(points, points, k)  # (B, N, k)
    if torch.is_grad_enabled() and points.requires_grad:
        nb = torch.gather(points, 1, idx.reshape(b, n * k, 1).expand(b, n * k, 3)).view(b, n, k, 3)  # (B, N, k, 3)
        centred = nb - nb.mean(dim=2, keepdim=True)  # (B, N, k, 3)
        normal = torch.linalg.eigh(centred.transpose(-1, -2) @ centred)[1][..., 0]  # (B, N, 3): differentiable
    else:
        with torch.no_grad():
            normal = _smallest_eigenvector(_covariance(points, idx))
    normal = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True).clamp_min(torch.finfo(normal.dtype).tiny)
    facing = (normal * (view.unsqueeze(1) - points)).sum(dim=-1, keepdim=True)  # (B, N, 1)
    normal = torch.where(facing < 0, -normal, normal)
    return normal[0] if unbatched else normal
