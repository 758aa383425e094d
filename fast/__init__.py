"""FlowNet3D++ fast path: vectorised PyTorch, batched `(B, N, 3)`, CPU and CUDA, float32 and float64.

Same names and meanings as `reference/`; checked against it by the tests. Does not call `reference`.
"""
# --- foundation: neighbours, normals, losses, metrics
from .neighbours import ball_query, farthest_point_sample, interpolate_three_nn, knn
from .normals import estimate_normals
from .losses import combined_loss, cosine_loss, l2_loss, point_to_plane_loss, squared_l2_loss
from .metrics import scene_flow_metrics

# --- the network
from .flownet3d import FlowNet3D, FlowNet3DConfig, flownet3d_forward
from .inference import load_model, predict_flow
from .checkpoint import model_from_weights, save_weights

# --- dynamic reconstruction
from .camera import check_depth, check_intrinsics, check_pose, depth_to_points, project_to_depth
from .icp import point_to_plane_icp
from .tsdf import (
    empty_volume, extract_mesh, integrate_tsdf, mesh_error, raycast, sdf_gradient, trilinear_derivative,
    trilinear_sample,
)
from .refine import band_mask, fuse, refine_energy, refine_energy_grad, refine_field, warp_volume
from .baselines import (
    data_energy, data_energy_grad, killing_energy, killing_energy_grad, killing_fusion, level_set_energy,
    level_set_energy_grad, smoothness_energy, smoothness_energy_grad, sobolev_fusion, sobolev_kernel, solver_band,
)
# --- depth-frame files (fast.data.io)
from .data.io import read_depth, read_intrinsics, read_mask, read_pose, write_depth

__version__ = "0.1.0"
