"""scikit-learn as a port: `sklearn.neighbors.KDTree` (kNN, radius query as ball query).

Translations (https://scikit-learn.org/stable/modules/generated/sklearn.neighbors.KDTree.html):
- `knn(points, queries, k)`: ``KDTree(points).query(queries, k=k)`` returns ``(dist, ind)``,
  Euclidean (the default metric ``"minkowski"``, p=2), sorted nearest first
  (``sort_results=True``, the default). The order among equidistant points is scikit-learn's.
- `ball_query(points, centers, radius, nsample)`: ``query_radius(centers, r=radius,
  return_distance=True, sort_results=True)``, the neighbours "within distance r", sorted by distance
  (without ``sort_results`` their order is the tree's, unspecified). The adapter lays the list out
  as the protocol's ``(M, nsample)``: the first ``nsample`` in scikit-learn's order, the rest padded
  with the first; an empty ball is filled with scikit-learn's nearest point (``query(center, k=1)``).
"""
from __future__ import annotations

import numpy as np
import sklearn
from sklearn.neighbors import KDTree

__version__ = f"scikit-learn {sklearn.__version__}"


def knn(points, queries, k):
    dist, idx = KDTree(np.asarray(points)).query(np.asarray(queries), k=k)
    return dist, idx


def ball_query(points, centers, radius, nsample):
    tree = KDTree(np.asarray(points))
    c = np.asarray(centers)
    lists, _ = tree.query_radius(c, r=radius, return_distance=True, sort_results=True)
    _, nearest = tree.query(c, k=1)
    out = np.empty((len(c), nsample), dtype=np.int64)
    for m, inside in enumerate(lists):
        if len(inside) == 0:
            out[m] = nearest[m, 0]
        else:
            take = inside[:nsample]
            out[m, : len(take)] = take
            out[m, len(take):] = take[0]
    return out
