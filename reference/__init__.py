"""FlowNet3D++ reference implementation: readable NumPy/SciPy, float64, one paper equation per function.

The ground truth the fast path (`fast/`) and any port (`pytest conformance/`) are checked against.
Imports neither torch nor `fast`. Semantics: SPEC.md (and `conformance/PROTOCOL.md`).
"""
# --- foundation: neighbours, normals, losses, metrics
from .neighbours import ball_query, farthest_point_sample, interpolate_three_nn, knn
from .normals import estimate_normals
from .losses import (
    combined_loss, combined_loss_grad, cosine_loss, cosine_loss_grad, l2_loss, l2_loss_grad,
    point_to_plane_loss, point_to_plane_loss_grad, squared_l2_loss, squared_l2_loss_grad,
)
from .metrics import scene_flow_metrics

# --- model (issue 3): add `from .flownet3d import ...` below this line
from .flownet3d_config import FlowNet3DConfig, parameter_shapes
from .flownet3d import (
    batch_norm, conv1x1, feature_propagation, flow_embedding, flow_head, flownet3d_forward, set_abstraction,
    set_upconv, shared_mlp,
)

# --- reconstruction core (issue 4): add imports below this line
from .camera import check_depth, check_intrinsics, check_pose, depth_to_points, project_to_depth
from .icp import point_to_plane_icp
from .tsdf import (
    empty_volume, extract_mesh, integrate_tsdf, mesh_error, raycast, sdf_gradient, trilinear_derivative,
    trilinear_sample,
)
from .refine import band_mask, fuse, refine_energy, refine_energy_grad, refine_field, warp_volume
from .baselines import (
    data_energy, data_energy_grad, killing_energy, killing_energy_grad, killing_fusion, level_set_energy,
    level_set_energy_grad, sobolev_fusion, sobolev_kernel, solver_band,
)

__version__ = "0.1.0"
