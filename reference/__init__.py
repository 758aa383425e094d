"""FlowNet3D++ reference implementation: readable NumPy/SciPy, float64, one paper equation per function.

The ground truth the fast path (`fast/`) and any port (`pytest conformance/`) are checked against.
Imports neither torch nor `fast`. Semantics: docs/SPECIFICATION.md (the part a port is held to:
`conformance/PROTOCOL.md`).

The names below are loaded lazily (PEP 562): `reference.knn` imports `reference.neighbours` on first
use, so importing one submodule runs only what that submodule needs. In particular the plain tables
`reference.flownet3d_config` and `reference.pipeline_config`, which `fast` reads, pull NumPy alone,
not SciPy, scikit-image or trimesh (README, "Layout").
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    # --- foundation: neighbours, normals, losses, metrics
    "neighbours": ("ball_query", "farthest_point_sample", "interpolate_three_nn", "knn"),
    "normals": ("estimate_normals",),
    "losses": ("combined_loss", "combined_loss_grad", "cosine_loss", "cosine_loss_grad", "l2_loss", "l2_loss_grad",
               "point_to_plane_loss", "point_to_plane_loss_grad", "squared_l2_loss", "squared_l2_loss_grad"),
    "metrics": ("scene_flow_metrics",),
    # --- the network
    "flownet3d_config": ("FlowNet3DConfig", "parameter_shapes"),
    "flownet3d": ("batch_norm", "conv1x1", "feature_propagation", "flow_embedding", "flow_head", "flownet3d_forward",
                  "set_abstraction", "set_upconv", "shared_mlp"),
    # --- dynamic reconstruction
    "camera": ("check_depth", "check_intrinsics", "check_pose", "depth_to_points", "project_to_depth"),
    "icp": ("point_to_plane_icp",),
    "tsdf": ("empty_volume", "extract_mesh", "integrate_tsdf", "mesh_error", "raycast", "sdf_gradient",
             "trilinear_derivative", "trilinear_sample"),
    "refine": ("band_mask", "fuse", "refine_energy", "refine_energy_grad", "refine_field", "warp_volume"),
    "baselines": ("data_energy", "data_energy_grad", "killing_energy", "killing_energy_grad", "killing_fusion",
                  "level_set_energy", "level_set_energy_grad", "smoothness_energy", "smoothness_energy_grad",
                  "sobolev_fusion", "sobolev_kernel", "solver_band"),
    "pipeline_config": ("PipelineConfig",),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)
__version__ = "0.1.0"


def __getattr__(name: str):
    """`reference.<name>`: the function from its module, imported on first use (PEP 562)."""
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'reference' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value                           # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
