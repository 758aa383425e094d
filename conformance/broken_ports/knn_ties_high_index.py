"""Broken: kNN breaks distance ties towards the higher index."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: knn ties to the higher index"


def knn(points, queries, k):
    _ref.knn(points, queries, k)                                       # the reference's validation
    points, queries = np.asarray(points, float), np.asarray(queries, float)
    d = np.sqrt(np.sum((queries[:, None] - points[None]) ** 2, axis=-1))       # (M, N)
    n = points.shape[0]
    order = np.lexsort((-np.arange(n)[None].repeat(len(queries), 0), d), axis=1)[:, :k]
    return np.take_along_axis(d, order, 1), order.astype(np.int64)
