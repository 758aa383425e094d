"""PointNet++ / FlowNet3D neighbourhoods: farthest point sampling, ball query, kNN, three-NN interpolation.

Readable NumPy/SciPy in float64; `scipy.spatial.cKDTree` finds the neighbours. The edge rules are those
of FlowNet3D's CUDA kernels (docs/SPECIFICATION.md, Neighbours), with ties broken towards the lower index so that
every function is deterministic.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ._checks import as_float_array, as_int, as_points, as_positive


def farthest_point_sample(points, npoint: int) -> np.ndarray:
    r"""Farthest point sampling (PointNet++), starting at index 0 as FlowNet3D's CUDA kernel.

    .. math::
        s_0 = 0, \qquad s_{m} = \arg\max_{i \notin S_{m}} \; \min_{s \in S_{m}} \|x_i - x_s\|^2,
        \qquad S_m = \{s_0, \dots, s_{m-1}\}

    Ties go to the lower index. Decision (SPEC leaves it open): points already chosen are excluded
    from the arg max, so the indices are distinct even when the cloud holds duplicate points (the
    CUDA kernel would repeat index 0 once every remaining distance is zero).

    points: (N, 3); npoint: 1 <= npoint <= N. Returns (npoint,) int64.
    """
    x = as_points(points, "points")
    n = x.shape[0]
    npoint = as_int(npoint, "npoint", low=1, high=n)
    chosen = np.empty(npoint, dtype=np.int64)
    min_d2 = np.full(n, np.inf)                       # min_{s in S} ||x_i - x_s||^2
    last = 0
    for m in range(npoint):
        chosen[m] = last
        d2 = np.sum((x - x[last]) ** 2, axis=1)
        min_d2 = np.minimum(min_d2, d2)
        min_d2[chosen[: m + 1]] = -1.0                # never pick a chosen point again
        last = int(np.argmax(min_d2))                 # argmax returns the first (lowest) maximum
    return chosen


def ball_query(points, centers, radius: float, nsample: int) -> np.ndarray:
    r"""Ball query with FlowNet3D's CUDA semantics: the first `nsample` points inside the ball.

    .. math::
        B(c) = \{\, j : \|x_j - c\|^2 < r^2 \,\} \quad \text{(in increasing index order)}

    The first `nsample` indices of :math:`B(c)` are returned; with fewer, the remaining slots repeat
    the first index found; with none, every slot holds the nearest point (lowest index on ties).
    The comparison is strict and on squared distances, as the kernel's ``d2 < radius * radius``.

    points: (N, 3); centers: (M, 3); radius > 0; nsample >= 1. Returns (M, nsample) int64.
    """
    x = as_points(points, "points")
    c = as_points(centers, "centers")
    radius = as_positive(radius, "radius")
    nsample = as_int(nsample, "nsample", low=1)
    out = np.empty((c.shape[0], nsample), dtype=np.int64)
    r2 = radius * radius
    for m, center in enumerate(c):
        d2 = np.sum((x - center) ** 2, axis=1)        # ||x_j - c||^2 for every j
        inside = np.flatnonzero(d2 < r2)              # B(c), ascending index
        if inside.size == 0:
            out[m] = int(np.argmin(d2))               # empty ball: the nearest point
        else:
            take = inside[:nsample]
            out[m, : take.size] = take
            out[m, take.size:] = take[0]              # pad with the first found
    return out


def knn(points, queries, k: int) -> tuple[np.ndarray, np.ndarray]:
    r"""The `k` nearest neighbours in `points` of each query, by ascending Euclidean distance.

    .. math::
        \mathcal N_k(q) = \arg\,\mathrm{sort}_j \; \|x_j - q\| \;[:k]

    Ties go to the lower index: cKDTree's candidates within the k-th distance are re-ranked by
    (squared distance, index), so a tie at the boundary keeps the lower index, not whichever the tree
    met first. The ranking is on the squared distances, like the ball query's test: a square root
    can round two different squared distances to one value and so make a tie that is not there.

    points: (N, 3); queries: (M, 3); 1 <= k <= N. Returns (dist (M, k) float64, idx (M, k) int64).
    """
    x = as_points(points, "points")
    q = as_points(queries, "queries")
    k = as_int(k, "k", low=1, high=x.shape[0])
    tree = cKDTree(x)
    d_k, _ = tree.query(q, k=k)
    d_k = np.asarray(d_k).reshape(q.shape[0], k)[:, -1]   # distance of the k-th neighbour
    dist = np.empty((q.shape[0], k))
    idx = np.empty((q.shape[0], k), dtype=np.int64)
    for m, query in enumerate(q):
        # every point within the k-th distance (a hair more, for rounding), then a stable ranking
        cand = np.asarray(tree.query_ball_point(query, d_k[m] * (1 + 1e-9) + 1e-12), dtype=np.int64)
        cand.sort()
        d2 = np.sum((x[cand] - query) ** 2, axis=1)
        order = np.lexsort((cand, d2))[:k]            # by squared distance, then by index
        dist[m], idx[m] = np.sqrt(d2[order]), cand[order]
    return dist, idx


def interpolate_three_nn(known, known_feats, unknown, power: float = 2.0) -> np.ndarray:
    r"""Inverse-distance interpolation from the three nearest known points (PointNet++ feature propagation).

    .. math::
        f(u) = \frac{\sum_{j \in \mathcal N_3(u)} w_j f_j}{\sum_{j \in \mathcal N_3(u)} w_j},
        \qquad w_j = \frac{1}{\max(\|x_j - u\|, 10^{-10})^{p}}

    p = 2 is TF FlowNet3D's choice (its ``three_nn`` returns squared distances and weights by their
    inverse).

    known: (N, 3), N >= 3; known_feats: (N, C); unknown: (M, 3); power > 0. Returns (M, C).
    """
    x = as_points(known, "known")
    if x.shape[0] < 3:
        raise ValueError(f"known must hold at least 3 points for three-NN interpolation, got {x.shape[0]}")
    f = as_float_array(known_feats, "known_feats", shape=(x.shape[0], None))
    u = as_points(unknown, "unknown")
    power = as_positive(power, "power")
    dist, idx = knn(x, u, 3)                          # (M, 3)
    w = 1.0 / np.maximum(dist, 1e-10) ** power        # w_j
    w = w / w.sum(axis=1, keepdims=True)              # normalised
    return np.einsum("mk,mkc->mc", w, f[idx])         # sum_j w_j f_j
