"""Surface normals of point clouds by PCA over the k nearest neighbours (torch twin of `reference/normals.py`)."""
from __future__ import annotations

import numpy as np
import torch

from ._checks import as_batched, as_int, check_finite
from .neighbours import _knn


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


def estimate_normals(points, k=16, viewpoint=(0.0, 0.0, 0.0)):
    r"""Unit normals `(B, N, 3)` of `points (B, N, 3)` (or `(N, 3)` -> `(N, 3)`).

    For each point, its `k` nearest neighbours (the point itself included, ties to the lower
    index) with mean `\bar p`; the normal is the eigenvector of the smallest eigenvalue of
    `C = \sum_j (p_j - \bar p)(p_j - \bar p)^T` (`torch.linalg.eigh`, batched), flipped so that
    `n . (viewpoint - p) >= 0`. `eigh` returns orthonormal eigenvectors even for a degenerate
    `C` (collinear or duplicate points), so the result is a unit vector, never NaN; its
    direction is then any the solver picks within the degenerate eigenspace.

    `viewpoint` is `(3,)` (all clouds) or `(B, 3)` (one per cloud). `3 <= k <= N`.
    """
    points, unbatched = as_batched(points, "points")
    b, n, _ = points.shape
    k = as_int(k, "k", low=3, high=n)
    view = _as_viewpoint(viewpoint).to(device=points.device, dtype=points.dtype)
    if view.shape == (3,):
        view = view.expand(b, 3)
    if view.shape != (b, 3):
        raise ValueError(f"viewpoint must have shape (3,) or ({b}, 3), got {tuple(view.shape)}")
    check_finite(view, "viewpoint")
    with torch.no_grad():
        _, idx = _knn(points, points, k)  # (B, N, k)
    nb = torch.gather(points, 1, idx.reshape(b, n * k, 1).expand(b, n * k, 3)).view(b, n, k, 3)  # (B, N, k, 3)
    centred = nb - nb.mean(dim=2, keepdim=True)  # (B, N, k, 3)
    cov = centred.transpose(-1, -2) @ centred  # (B, N, 3, 3)
    _, vecs = torch.linalg.eigh(cov)  # eigenvalues ascending; vecs (B, N, 3, 3), columns
    normal = vecs[..., 0]  # (B, N, 3): smallest eigenvalue
    normal = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True).clamp_min(torch.finfo(normal.dtype).tiny)
    facing = (normal * (view.unsqueeze(1) - points)).sum(dim=-1, keepdim=True)  # (B, N, 1)
    normal = torch.where(facing < 0, -normal, normal)
    return normal[0] if unbatched else normal
