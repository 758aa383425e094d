"""Broken: the ball query returns the points inside the ball nearest first, not in index order."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: ball_query ordered by distance"


def ball_query(points, centers, radius, nsample):
    _ref.ball_query(points, centers, radius, nsample)                  # the reference's validation
    points, centers = np.asarray(points, float), np.asarray(centers, float)
    out = np.empty((len(centers), nsample), dtype=np.int64)
    for m, c in enumerate(centers):
        d2 = np.sum((points - c) ** 2, axis=1)
        inside = np.flatnonzero(d2 < radius * radius)
        inside = inside[np.argsort(d2[inside], kind="stable")][:nsample]
        out[m] = inside[0] if inside.size else int(np.argmin(d2))
        out[m, : inside.size] = inside
    return out
