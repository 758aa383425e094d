"""point-cloud-utils as a port: kNN, normals and point-to-mesh distances.

Translations (https://fwilliams.info/point-cloud-utils/ and the functions' docstrings):
- `knn(points, queries, k)`: ``pcu.k_nearest_neighbors(query_points, dataset_points, k)`` takes the
  queries first (argument order swapped) and returns ``(dists, corrs)``, Euclidean distances
  (``squared_distances=False``, the default), nearest first. ``num_threads=0`` (serial) only keeps
  the run from taking every core; it changes no result. The order among equidistant points is pcu's.
- `estimate_normals(points, k, viewpoint)`: ``pcu.estimate_point_cloud_normals_knn(points,
  num_neighbors=k, view_directions=...)``; pcu orients normals by per-point "unit direction to the
  sensor", so the protocol's viewpoint becomes ``(viewpoint - x) / |viewpoint - x|`` (0 where a
  point sits on the viewpoint). pcu drops points whose normal is more than ``drop_angle_threshold``
  from the view direction; the protocol drops none, so the threshold is pi (no angle exceeds it).
  pcu returns ``(idx, normals)``, the normals of the points ``idx``; the adapter places each at its
  point's row (a point pcu dropped would stay NaN).
- `mesh_error(verts, faces, gt_verts, gt_faces)`: ``pcu.closest_points_on_mesh(p, v, f)`` returns
  ``(d, face_idx, barycentric)``, "shortest distances" from the points to the mesh; the adapter
  reduces them with NumPy to the protocol's ``mean``, ``median``, ``rmse`` (reconstructed vertices to
  the ground-truth surface) and ``symmetric_mean`` (the average of both directions' means).
"""
from __future__ import annotations

from importlib.metadata import version

import numpy as np
import point_cloud_utils as pcu

__version__ = f"point-cloud-utils {version('point-cloud-utils')}"


def knn(points, queries, k):
    dist, idx = pcu.k_nearest_neighbors(np.ascontiguousarray(queries), np.ascontiguousarray(points), int(k),
                                        num_threads=0)
    q = len(queries)
    return np.asarray(dist).reshape(q, k), np.asarray(idx).reshape(q, k)


def estimate_normals(points, k=16, viewpoint=(0.0, 0.0, 0.0)):
    x = np.ascontiguousarray(points, dtype=np.float64)
    to_view = np.asarray(viewpoint, dtype=np.float64) - x
    length = np.linalg.norm(to_view, axis=1, keepdims=True)
    view = np.divide(to_view, length, out=np.zeros_like(to_view), where=length > 0)
    idx, normals = pcu.estimate_point_cloud_normals_knn(x, int(k), view_directions=view, drop_angle_threshold=np.pi,
                                                        num_threads=0)
    out = np.full_like(x, np.nan)
    out[np.asarray(idx).reshape(-1)] = np.asarray(normals)
    return out


def mesh_error(verts, faces, gt_verts, gt_faces):
    v, f = np.ascontiguousarray(verts, dtype=np.float64), np.ascontiguousarray(faces)
    gv, gf = np.ascontiguousarray(gt_verts, dtype=np.float64), np.ascontiguousarray(gt_faces)
    d_rec = np.asarray(pcu.closest_points_on_mesh(v, gv, gf)[0])
    d_gt = np.asarray(pcu.closest_points_on_mesh(gv, v, f)[0])
    return {"mean": float(np.mean(d_rec)), "median": float(np.median(d_rec)),
            "rmse": float(np.sqrt(np.mean(d_rec ** 2))), "symmetric_mean": float(0.5 * (np.mean(d_rec) + np.mean(d_gt)))}
