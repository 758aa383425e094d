"""Broken: farthest point sampling from a random first point (as some ports do), not from index 0."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: FPS starts at a random index"


def farthest_point_sample(points, npoint):
    _ref.farthest_point_sample(points, npoint)                         # the reference's validation
    points = np.asarray(points)
    start = int(np.random.default_rng().integers(len(points))) if len(points) > 1 else 0
    order = np.roll(np.arange(len(points)), -start)                  # the start becomes index 0
    return order[_ref.farthest_point_sample(points[order], npoint)]
