"""pykdtree as a port: `pykdtree.kdtree.KDTree.query` (kNN, and a radius-bounded query as ball query).

Translations (pykdtree's README and ``KDTree.query`` docstring,
https://github.com/storpipfugl/pykdtree#usage):
- `knn(points, queries, k)`: ``KDTree(points).query(queries, k=k)`` returns ``(dist, idx)``,
  Euclidean distances (``sqr_dists=False``, the default), nearest first, ``eps=0`` (exact). For
  ``k=1`` the result is 1-D; the adapter reshapes to ``(M, k)``. pykdtree returns ``uint32``
  indices, passed on as they are (any integer dtype is allowed). The order among equidistant
  points is pykdtree's.
- `ball_query(points, centers, radius, nsample)`: pykdtree has no radius search; its documented way
  to restrict neighbours to a radius is ``query(centers, k=nsample, distance_upper_bound=radius)``
  ("Return only neighbors within this distance"), the ``nsample`` nearest inside, missing ones
  marked with index ``N`` (the number of points). The adapter keeps the valid ones in pykdtree's
  order, pads with the first, and fills an empty ball with pykdtree's nearest point
  (``query(center, k=1)``).
"""
from __future__ import annotations

from importlib.metadata import version

import numpy as np
from pykdtree.kdtree import KDTree

__version__ = f"pykdtree {version('pykdtree')}"


def knn(points, queries, k):
    q = np.ascontiguousarray(queries, dtype=np.float64)
    dist, idx = KDTree(np.ascontiguousarray(points, dtype=np.float64)).query(q, k=k)
    return np.asarray(dist).reshape(len(q), k), np.asarray(idx).reshape(len(q), k)


def ball_query(points, centers, radius, nsample):
    x = np.ascontiguousarray(points, dtype=np.float64)
    c = np.ascontiguousarray(centers, dtype=np.float64)
    tree = KDTree(x)
    kk = min(nsample, len(x))
    _, idx = tree.query(c, k=kk, distance_upper_bound=radius)
    idx = np.asarray(idx).reshape(len(c), kk).astype(np.int64)
    _, nearest = tree.query(c, k=1)
    nearest = np.asarray(nearest).reshape(len(c)).astype(np.int64)
    out = np.empty((len(c), nsample), dtype=np.int64)
    for m in range(len(c)):
        inside = idx[m][idx[m] < len(x)]
        if inside.size == 0:
            out[m] = nearest[m]
        else:
            out[m, : inside.size] = inside
            out[m, inside.size:] = inside[0]
    return out
