"""The functions of the port protocol (docs/SPECIFICATION.md and PROTOCOL.md), by group.

A port exposes any subset of these names at its top level. `GRADIENTS` are the losses' gradients
with respect to ``pred`` (``*_grad``): a NumPy port writes them by hand, a differentiable one
derives them with its autodiff in its adapter (as `conformance.adapters.fast_numpy` does).
"""
from __future__ import annotations

NEIGHBOURS = ("farthest_point_sample", "ball_query", "knn", "interpolate_three_nn", "estimate_normals")
LOSSES = ("l2_loss", "squared_l2_loss", "cosine_loss", "point_to_plane_loss", "combined_loss")
GRADIENTS = tuple(f"{name}_grad" for name in LOSSES)
METRICS = ("scene_flow_metrics",)
MODEL = ("flownet3d_forward",)
RECONSTRUCTION = ("depth_to_points", "project_to_depth", "integrate_tsdf", "raycast", "trilinear_sample",
                  "sdf_gradient", "extract_mesh", "mesh_error", "point_to_plane_icp", "refine_field", "warp_volume",
                  "fuse", "killing_fusion", "sobolev_fusion")

FUNCTIONS = NEIGHBOURS + LOSSES + GRADIENTS + METRICS + MODEL + RECONSTRUCTION
