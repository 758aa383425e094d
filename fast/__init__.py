"""FlowNet3D++ fast path: vectorised PyTorch, batched `(B, N, 3)`, CPU and CUDA, float32 and float64.

Same names and meanings as `reference/`; checked against it by the tests. Does not call `reference`.
"""
# --- foundation: neighbours, normals, losses, metrics
from .neighbours import ball_query, farthest_point_sample, interpolate_three_nn, knn
from .normals import estimate_normals
from .losses import combined_loss, cosine_loss, l2_loss, point_to_plane_loss, squared_l2_loss
from .metrics import scene_flow_metrics

# --- model (issue 3): add imports below this line
from .model import FlowNet3D, FlowNet3DConfig, flownet3d_forward

# --- reconstruction core (issue 4): add imports below this line

__version__ = "0.1.0"
