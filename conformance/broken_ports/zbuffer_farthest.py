"""Broken: the z-buffer keeps the farthest point of a pixel instead of the nearest."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: project_to_depth keeps the largest depth"


def project_to_depth(points_world, K, cam_to_world, height, width):
    _ref.project_to_depth(points_world, K, cam_to_world, height, width)   # the reference's validation
    p = np.asarray(points_world, float)
    T = np.asarray(cam_to_world, float)
    cam = (p - T[:3, 3]) @ T[:3, :3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = cam @ np.asarray(K, float).T
        col, row = np.floor(uvw[:, 0] / z + 0.5), np.floor(uvw[:, 1] / z + 0.5)
    hit = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    depth = np.zeros((height, width))
    np.maximum.at(depth, (row[hit].astype(np.int64), col[hit].astype(np.int64)), z[hit])
    return depth
