"""scikit-image as a port: `skimage.measure.marching_cubes` for `extract_mesh`.

Translations (https://scikit-image.org/docs/stable/api/skimage.measure.html#skimage.measure.marching_cubes):
- ``marching_cubes(tsdf, level=0.0, spacing=(s, s, s), mask=cubes, method="lewiner",
  gradient_direction="descent")``. ``spacing`` is the voxel size, so the vertices come out in world
  units relative to voxel (0, 0, 0), whose centre is the protocol's ``origin`` (voxel centres at
  integer indices in both): the adapter adds ``origin``.
- The protocol meshes the cubes whose 8 voxels are observed (weight > 0); scikit-image's ``mask``
  ("the marching cube algorithm will be computed only on True elements") is looked up at each
  cube's *upper* corner: the cube spanning voxels ``(i..i+1, j..j+1, k..k+1)`` is meshed when
  ``mask[i+1, j+1, k+1]`` is True (scikit-image 0.26: a 3x3x3 volume whose mask is True only at
  ``(0, 0, 0)`` meshes nothing, only at ``(1, 1, 1)`` meshes the cube at the origin). So the adapter
  sets ``mask[i+1, j+1, k+1]`` for each cube whose 8 corners are observed.
- ``gradient_direction="descent"`` (scikit-image's default) is the documented switch of the face
  winding: the faces' right-hand normals point down the gradient towards lower values as seen from
  the object's inside, i.e. towards positive TSDF (outwards) for a TSDF that is negative inside.
- scikit-image raises ("Surface level must be within volume data range", or "No surface found")
  where there is nothing to mesh; the protocol returns an empty mesh there, so the adapter
  returns ``(0, 3)`` vertices and faces for exactly those two errors.
"""
from __future__ import annotations

import numpy as np
import skimage
import skimage.measure

__version__ = f"scikit-image {skimage.__version__}"

_NO_SURFACE = ("Surface level must be within volume data range", "No surface found")


def observed_cubes_mask(weight: np.ndarray) -> np.ndarray:
    """scikit-image's mask: True at the upper corner (i+1, j+1, k+1) of each cube whose 8 voxels have
    weight > 0."""
    observed = np.asarray(weight) > 0
    mask = np.zeros_like(observed)
    nx, ny, nz = observed.shape
    mask[1:, 1:, 1:] = np.logical_and.reduce([observed[a:nx - 1 + a, b:ny - 1 + b, c:nz - 1 + c]
                                              for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    return mask


def extract_mesh(tsdf, weight, origin, voxel_size):
    s = float(voxel_size)
    try:
        verts, faces, _, _ = skimage.measure.marching_cubes(np.asarray(tsdf), level=0.0, spacing=(s, s, s),
                                                            mask=observed_cubes_mask(weight), method="lewiner",
                                                            gradient_direction="descent")
    except (ValueError, RuntimeError) as exc:
        if any(text in str(exc) for text in _NO_SURFACE):
            return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
        raise
    return np.asarray(origin) + verts, faces
