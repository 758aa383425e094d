"""The one tolerance table: how close a port's answer must come to the reference's, per function.

A value passes when ``|got - want| <= atol + rtol * |want|`` (NumPy's `allclose` rule), element by
element. Indices (FPS, ball query, kNN's ``idx``) and counts are always compared exactly: the golden
and live inputs are built so that every comparison they decide is exact in float32 as well (PROTOCOL.md,
"Inputs the suite uses"), so a port that computes in float32 owes the same indices as the reference.

The numbers allow a float32 port (about 6e-8 relative per operation) a few hundred roundings of
slack on the sizes the suite uses, and no more: a port that is right in float32 passes, one with a
different formula does not (the self-test's broken ports miss these by orders of magnitude).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Tol:
    rtol: float
    atol: float

    def __str__(self) -> str:
        if self.rtol == 0 and self.atol == 0:
            return "exact"
        return f"rtol {self.rtol:g}, atol {self.atol:g}"

    def bound(self, want):
        """The largest allowed ``|got - want|`` for each reference value."""
        return self.atol + self.rtol * abs(want)


EXACT = Tol(0.0, 0.0)
LOSS = Tol(1e-5, 1e-6)       # a mean of a few hundred float32 terms
GRAD = Tol(1e-4, 1e-6)       # per-point gradients of size ~1/N; the cosine gradient divides by |v|^2

TOLERANCE: dict[str, Tol] = {
    # neighbours: indices exact; distances and interpolated features to float32 rounding
    "farthest_point_sample": EXACT,
    "ball_query": EXACT,
    "knn": Tol(1e-6, 1e-6),                  # distances; idx exact
    "interpolate_three_nn": Tol(1e-5, 1e-5),
    "estimate_normals": Tol(0.0, 1e-4),      # per component (unit length, direction, orientation)
    # losses and their gradients with respect to pred
    "l2_loss": LOSS,
    "squared_l2_loss": LOSS,
    "cosine_loss": LOSS,
    "point_to_plane_loss": LOSS,
    "combined_loss": LOSS,
    "l2_loss_grad": GRAD,
    "squared_l2_loss_grad": GRAD,
    "cosine_loss_grad": GRAD,
    "point_to_plane_loss_grad": GRAD,
    "combined_loss_grad": GRAD,
    # metrics: epe and cos(ade) to rounding; acc05 / acc10 / outliers exact up to the points that
    # lie within THRESHOLD_SLACK of a threshold (none in the golden cases); counts exact
    "scene_flow_metrics": Tol(1e-5, 1e-6),
    # the FlowNet3D forward: ~20 layers of float32 matrix products (fast measures ~1e-6 relative)
    "flownet3d_forward": Tol(1e-4, 1e-5),
    # reconstruction (volumes of ~10^3 voxels, metres): measured float32 errors are 10-100x smaller;
    # integration, z-buffer and ray casting compare the elements their input determines
    # (compare.stable_elements), marching cubes its vertex set (compare.compare_mesh)
    "depth_to_points": Tol(1e-5, 1e-6),
    "project_to_depth": Tol(1e-5, 1e-6),
    "integrate_tsdf": Tol(1e-5, 1e-5),       # TSDF values eta / mu: metres divided by ~6 cm
    "raycast": Tol(1e-5, 2e-5),              # points (metres) and unit normals
    "trilinear_sample": Tol(1e-5, 1e-5),
    "sdf_gradient": Tol(1e-5, 1e-6),
    "extract_mesh": Tol(1e-5, 1e-6),
    "mesh_error": Tol(1e-4, 1e-7),
    "point_to_plane_icp": Tol(1e-4, 1e-5),   # the converged 4x4 transform
    "refine_field": Tol(1e-4, 1e-5),         # 30 steps of gradient descent
    "warp_volume": Tol(1e-5, 1e-5),
    "fuse": Tol(1e-5, 1e-6),
    "killing_fusion": Tol(1e-4, 1e-5),
    "sobolev_fusion": Tol(1e-4, 1e-5),
}

#: an error or relative error this close to an accuracy / outlier threshold may fall on either side
#: of it in float32; such points may be counted either way (the live cases can draw them)
THRESHOLD_SLACK = 1e-5


def tolerance(name: str) -> Tol:
    try:
        return TOLERANCE[name]
    except KeyError:
        raise KeyError(f"no tolerance for {name!r}: add it to conformance/tolerances.py") from None
