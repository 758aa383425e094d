"""trimesh as a port: `trimesh.proximity.closest_point` for `mesh_error`.

Translation (https://trimesh.org/trimesh.proximity.html#trimesh.proximity.closest_point):
``closest_point(mesh, points)`` returns ``(closest, distance, triangle_id)``, the exact Euclidean
distance from each point to the mesh surface. The meshes are built with ``Trimesh(vertices, faces,
process=False)`` (trimesh would otherwise merge vertices and drop faces). trimesh gives distances;
the protocol's `mesh_error` returns their summary (PROTOCOL.md): ``mean``, ``median``, ``rmse`` of the
distances from the reconstructed vertices to the ground-truth surface, and ``symmetric_mean``, the
average of the two directions' means. The adapter reduces with NumPy.
"""
from __future__ import annotations

import numpy as np
import trimesh

__version__ = f"trimesh {trimesh.__version__}"


def mesh_error(verts, faces, gt_verts, gt_faces):
    rec = trimesh.Trimesh(np.asarray(verts), np.asarray(faces), process=False)
    gt = trimesh.Trimesh(np.asarray(gt_verts), np.asarray(gt_faces), process=False)
    _, d_rec, _ = trimesh.proximity.closest_point(gt, np.asarray(verts))
    _, d_gt, _ = trimesh.proximity.closest_point(rec, np.asarray(gt_verts))
    return {"mean": float(np.mean(d_rec)), "median": float(np.median(d_rec)),
            "rmse": float(np.sqrt(np.mean(d_rec ** 2))), "symmetric_mean": float(0.5 * (np.mean(d_rec) + np.mean(d_gt)))}
