"""Broken: PCA normals never flipped towards the viewpoint."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: estimate_normals not oriented"


def estimate_normals(points, k=16, viewpoint=(0.0, 0.0, 0.0)):
    n = _ref.estimate_normals(points, k, viewpoint)
    return n * np.where(n[:, 2:3] < 0, -1.0, 1.0)                     # orientation by sign of z instead
