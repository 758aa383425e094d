"""Broken: marching cubes with each observed cube's mask at its lower corner (scikit-image reads the upper)."""
import numpy as np
import skimage.measure

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: extract_mesh marks each observed cube at its lower corner"


def extract_mesh(tsdf, weight, origin, voxel_size):
    _ref.extract_mesh(tsdf, weight, origin, voxel_size)                  # the reference's validation
    tsdf, observed = np.asarray(tsdf, float), np.asarray(weight) > 0
    nx, ny, nz = observed.shape
    cube = np.zeros_like(observed)                                       # scikit-image meshes the cube
    cube[:-1, :-1, :-1] = np.logical_and.reduce([                        # below each True voxel, not above
        observed[a:nx - 1 + a, b:ny - 1 + b, c:nz - 1 + c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    try:
        verts, faces, _, _ = skimage.measure.marching_cubes(tsdf, level=0.0, mask=cube, method="lewiner")
    except (ValueError, RuntimeError):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.asarray(origin, float) + verts * float(voxel_size), faces.astype(np.int64)
