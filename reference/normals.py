"""Surface normals of a point cloud by PCA over k nearest neighbours (for the point-to-plane loss and ICP)."""
from __future__ import annotations

import numpy as np

from ._checks import as_float_array, as_int, as_points
from .neighbours import knn


def estimate_normals(points, k: int = 16, viewpoint=(0.0, 0.0, 0.0)) -> np.ndarray:
    r"""Unit normals :math:`n(x_i)` by principal component analysis of the k-neighbourhood.

    .. math::
        C_i = \frac{1}{k} \sum_{j \in \mathcal N_k(x_i)} (x_j - \bar x_i)(x_j - \bar x_i)^\top,
        \qquad n(x_i) = \pm e_{\min}(C_i), \qquad n(x_i)^\top (v - x_i) \ge 0

    :math:`\mathcal N_k(x_i)` holds the point itself (it is its own nearest neighbour), :math:`\bar x_i`
    is the neighbourhood mean, :math:`e_{\min}` the eigenvector of the smallest eigenvalue and `v`
    the viewpoint (the camera): each normal is flipped to face it. A degenerate neighbourhood
    (collinear or duplicate points) still gives a unit vector, one of the null-space directions,
    never NaN.

    points: (N, 3); 3 <= k <= N; viewpoint: (3,). Returns (N, 3) float64.
    """
    x = as_points(points, "points")
    k = as_int(k, "k", low=3, high=x.shape[0])
    v = as_float_array(viewpoint, "viewpoint", shape=(3,))
    _, idx = knn(x, x, k)                                   # (N, k)
    nbrs = x[idx]                                           # (N, k, 3)
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)       # x_j - x̄_i
    cov = np.einsum("nki,nkj->nij", centred, centred) / k   # C_i, (N, 3, 3)
    _, vecs = np.linalg.eigh(cov)                           # ascending eigenvalues
    n = vecs[:, :, 0]                                       # e_min, unit length by construction
    flip = np.einsum("ni,ni->n", n, v - x) < 0              # facing away from the viewpoint
    n[flip] *= -1.0
    return n
