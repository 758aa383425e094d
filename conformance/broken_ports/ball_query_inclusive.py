"""Broken: the ball query counts a point exactly at the radius as inside (<= instead of <)."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: ball_query with d2 <= r*r"


def ball_query(points, centers, radius, nsample):
    _ref.ball_query(points, centers, radius, nsample)                  # the reference's validation
    # a hair more radius turns the kernel's strict comparison into <= on the suite's exact grids
    return _ref.ball_query(points, centers, float(np.nextafter(radius, np.inf)), nsample)
