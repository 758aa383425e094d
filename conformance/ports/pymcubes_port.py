"""PyMCubes as a port: `mcubes.marching_cubes` for `extract_mesh`.

Translations (PyMCubes' README, https://github.com/pmneila/PyMCubes#usage):
- ``mcubes.marching_cubes(volume, isovalue)`` returns ``(vertices, triangles)``, the vertices in
  array-index coordinates (voxel centres at integers, the volume's axes in order), so the adapter
  maps them to world units as ``origin + vertices * voxel_size`` (the protocol's voxel-centre origin).
- PyMCubes has no mask: it meshes every cube of the volume. The protocol's unobserved voxels
  (weight 0) hold TSDF 1 by convention and are passed as they are; the weights have no PyMCubes
  counterpart and are not used.
- Faces are PyMCubes' triangles as they come (their winding is PyMCubes').
"""
from __future__ import annotations

from importlib.metadata import version

import mcubes
import numpy as np

__version__ = f"PyMCubes {version('pymcubes')}"


def extract_mesh(tsdf, weight, origin, voxel_size):
    verts, faces = mcubes.marching_cubes(np.ascontiguousarray(tsdf, dtype=np.float64), 0.0)
    return np.asarray(origin) + np.asarray(verts) * float(voxel_size), np.asarray(faces).astype(np.int64)
