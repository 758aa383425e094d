"""SciPy as a port: `scipy.spatial.cKDTree` (kNN, ball query) and `scipy.ndimage.map_coordinates`
(trilinear sampling, volume warping).

Translations (and the documentation they follow):
- `knn(points, queries, k)`: ``cKDTree(points).query(queries, k=k)``, which returns ``(d, i)``
  sorted by distance, the distances Euclidean (p=2, eps=0: exact search)
  (https://docs.scipy.org/doc/scipy/reference/generated/scipy.spatial.cKDTree.query.html). For
  ``k=1`` SciPy drops the last axis; the adapter reshapes to ``(M, k)``. The order among
  equidistant points is SciPy's.
- `ball_query(points, centers, radius, nsample)`: ``cKDTree(points).query_ball_point(centers, radius,
  return_sorted=True)``, "all points within distance r", the indices sorted
  (https://docs.scipy.org/doc/scipy/reference/generated/scipy.spatial.cKDTree.query_ball_point.html).
  The adapter lays the list out as the protocol's fixed ``(M, nsample)`` array: the first
  ``nsample`` of SciPy's list, the rest padded with the first; an empty list is filled with SciPy's
  own nearest point (``query(center, k=1)``). The radius is passed as given (SciPy's own test
  decides whether a point at the radius is inside).
- `trilinear_sample(volume, coords_vox)`: ``map_coordinates(volume, coords_vox.T, order=1,
  mode="nearest")`` per channel; ``order=1`` is linear interpolation along each axis, and
  ``mode="nearest"`` extends the border value outwards
  (https://docs.scipy.org/doc/scipy/reference/generated/scipy.ndimage.map_coordinates.html).
  Voxel coordinates are array indices in both (index base 0, voxel centres at integers).
- `warp_volume(phi, v)`: ``phi(x + v(x))`` is ``map_coordinates(phi, grid + v, order=1,
  mode="nearest")`` with ``grid`` the index of every voxel (the coordinates moved by the field, in
  voxels, ``v[..., a]`` along axis ``a``).
"""
from __future__ import annotations

import numpy as np
import scipy
from scipy import ndimage
from scipy.spatial import cKDTree

__version__ = f"scipy {scipy.__version__}"


def knn(points, queries, k):
    q = np.asarray(queries)
    dist, idx = cKDTree(points).query(q, k=k)
    return np.asarray(dist).reshape(len(q), k), np.asarray(idx).reshape(len(q), k)


def ball_query(points, centers, radius, nsample):
    tree = cKDTree(points)
    lists = tree.query_ball_point(centers, radius, return_sorted=True)
    out = np.empty((len(centers), nsample), dtype=np.int64)
    for m, inside in enumerate(lists):
        if len(inside) == 0:
            _, nearest = tree.query(centers[m], k=1)
            out[m] = nearest
        else:
            take = inside[:nsample]
            out[m, : len(take)] = take
            out[m, len(take):] = take[0]
    return out


def trilinear_sample(volume, coords_vox):
    vol = np.asarray(volume)
    coords = np.asarray(coords_vox).T
    if vol.ndim == 3:
        return ndimage.map_coordinates(vol, coords, order=1, mode="nearest")
    return np.stack([ndimage.map_coordinates(vol[..., c], coords, order=1, mode="nearest")
                     for c in range(vol.shape[3])], axis=-1)


def warp_volume(phi, v):
    phi = np.asarray(phi)
    grid = np.stack(np.meshgrid(*(np.arange(n) for n in phi.shape), indexing="ij"), axis=0)
    coords = grid + np.moveaxis(np.asarray(v), -1, 0)
    return ndimage.map_coordinates(phi, coords, order=1, mode="nearest")
