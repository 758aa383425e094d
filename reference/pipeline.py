r"""The scene-flow integrator: FlowNet3D++'s per-frame dynamic-reconstruction pipeline (paper Sec. 3.2).

Per live frame :math:`n`, with the canonical volume :math:`(\phi_{global}, W_{global})` in world
coordinates (world = the camera of the first frame):

1. ``rigid_alignment``: point-to-plane ICP (Eq. 1) of the live cloud :math:`\mathcal X_l^n` (camera
   coordinates) against the cloud :math:`\mathcal X_g^n` ray-cast from the canonical model at the
   previous pose; the result :math:`T^n` (camera-to-world) absorbs the object's rigid motion.
2. scene flow :math:`v` live -> canonical, from a *flow source* (below), in world coordinates.
3. ``warp_points`` (Eq. 5) and ``synthetic_depth``: :math:`\mathcal X_g^{n\prime} = \{x + v(x)\}`,
   z-buffered into a depth map :math:`\tilde D^n` at the compensated pose :math:`T^n`.
4. ``live_volume``: :math:`\tilde D^n` integrated into an empty volume, giving :math:`\phi_n`.
5. ``refine``: Eq. 6-8, a fixed number of gradient steps (30 for benchmarking) from :math:`v = 0`
   (the point-level flow is already in :math:`\phi_n`).
6. ``fuse_live``: :math:`\phi_n(x + v(x))` (and its weight) averaged into the canonical volume.

Flow sources (``process_frame``'s ``flow_fn``): a callable ``flow_fn(live_world, canonical_world,
cam_to_world) -> (N, 3)`` flow in world coordinates. ``oracle_flow`` wraps ground-truth canonical
positions; ``flownet_flow`` runs FlowNet3D (the NumPy ``flownet3d_forward``) with the per-axis
rescaling of the paper (Sec. 4.2: clouds resized into the FlyingThings3D range, flow scaled back).
``flow_fn=None`` is the baseline: no point warp, and step 5 is KillingFusion or SobolevFusion run to
its stopping rule instead of the plain refinement.

Decisions where the paper is silent:

* The volume is placed so that its centre is the centre of the first frame's (masked) cloud's
  bounding box (``volume_origin``).
* The FlyingThings3D frame: the network was trained on clouds in a camera frame with x right, y up,
  z forward, centred on frame 1's mean (FlowNet3D's preprocessing, `fast.data`). So both clouds are
  taken into the compensated camera's frame, centred on the sampled live points' mean, y flipped
  (our cameras are OpenCV's: y down) and multiplied per axis by ``scale``; the predicted flow is
  divided by it and taken back. The automatic scale (``flyingthings_scale``) is isotropic,
  ``AUTO_EXTENT / extent`` with ``extent`` the larger of the live cloud's x and y spans (1st to 99th
  percentile): an object then spans ``AUTO_EXTENT`` = 8 m, the size of the larger FlyingThings3D
  objects (the built-in synthetic set draws 0.4-3 m primitives), and a 1-3 cm deformation of a
  30 cm object becomes a 0.3-0.8 m flow, inside the training range (0.1-1 m). For the paper's
  Snoopy (about 0.3 m across) this gives about 27, close to the paper's hand-set (25, 25, 30).
* The model sees ``npoints`` points of each cloud, drawn uniformly without replacement (with
  replacement when a cloud has fewer); the flow of every live point is the three-NN interpolation
  (inverse squared distance, docs/SPECIFICATION.md, Neighbours) of the sampled points' flows.
* The live weight is warped with the TSDF (trilinearly), so a voxel fed from the edge of the live
  observation counts partially; fusion is Curless and Levoy's weighted average.
"""
from __future__ import annotations

import time

import numpy as np

from ._checks import as_float_array, as_int, as_positive
from .baselines import killing_fusion, sobolev_fusion
from .camera import check_depth, check_intrinsics, depth_to_points, project_to_depth
from .flownet3d import flownet3d_forward
from .icp import point_to_plane_icp
from .neighbours import interpolate_three_nn
from .refine import band_mask, fuse, refine_energy, refine_field, warp_volume
from .tsdf import integrate_tsdf, raycast

from .pipeline_config import AUTO_EXTENT, BASELINES, OPENCV_TO_FLYINGTHINGS, PipelineConfig  # noqa: F401 (re-exported)


# --- set-up ----------------------------------------------------------------------------------------

def volume_origin(points, volume: int, voxel_size: float) -> np.ndarray:
    r"""World position of voxel (0, 0, 0) that centres the volume on the bounding box of `points`.

    .. math:: \mathbf o = \tfrac12(\min_i \mathbf x_i + \max_i \mathbf x_i) - \tfrac12 (n - 1)\, s
    """
    points = as_float_array(points, "points", shape=(None, 3))
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return centre - 0.5 * (as_int(volume, "volume", low=2) - 1) * as_positive(voxel_size, "voxel_size")


def downsample(depth, K, factor: int) -> tuple[np.ndarray, np.ndarray]:
    r"""Every `factor`-th pixel of `depth` and the matching intrinsics: pixel (u, v) of the result is
    pixel (factor u, factor v) of the input, so :math:`f' = f / s`, :math:`c' = c / s`."""
    depth = check_depth(depth)
    K = check_intrinsics(K)
    factor = as_int(factor, "factor", low=1)
    K2 = K.copy()
    K2[:2] /= factor
    return depth[::factor, ::factor], K2


# --- step 1: rigid alignment (Eq. 1) ---------------------------------------------------------------

def rigid_alignment(live_cam, canonical_points, canonical_normals, init, config: PipelineConfig):
    r"""Camera-to-world pose of the live frame: Eq. 1 between the live cloud and the ray-cast model.

    .. math:: T^n = \arg\min_T \sum_i \big(\mathbf n_{j(i)}^\top (T \mathbf x_i - \mathbf y_{j(i)})\big)^2

    with :math:`\mathbf x_i` the live points (camera coordinates) and :math:`(\mathbf y_j, \mathbf n_j)` the
    canonical surface ray-cast at the previous pose `init`. Returns `(T, info)` (`point_to_plane_icp`).
    """
    return point_to_plane_icp(live_cam, canonical_points, canonical_normals, init=init,
                              iterations=config.icp_iterations, max_distance=config.icp_max_distance,
                              return_info=True)


# --- step 2: scene flow sources --------------------------------------------------------------------

def oracle_flow(canonical_targets):
    """A flow source from ground truth: each live point's canonical position `(N, 3)`, world coordinates."""
    targets = as_float_array(canonical_targets, "canonical_targets", shape=(None, 3))

    def flow_fn(live_world, canonical_world, cam_to_world):
        if len(live_world) != len(targets):
            raise ValueError(f"canonical_targets has {len(targets)} rows but the live cloud {len(live_world)}")
        return targets - live_world
    return flow_fn


def flyingthings_scale(live_cam) -> np.ndarray:
    r"""The automatic per-axis scale (module docstring): :math:`s_x = s_y = s_z = 8\,\mathrm m / \max(\Delta x, \Delta y)`,
    :math:`\Delta` the 1st-99th percentile span of the live cloud in camera coordinates."""
    live_cam = as_float_array(live_cam, "live_cam", shape=(None, 3))
    lo, hi = np.percentile(live_cam[:, :2], [1, 99], axis=0)
    extent = max(float(np.max(hi - lo)), 1e-6)
    return np.full(3, AUTO_EXTENT / extent)


def sample_indices(n: int, npoints: int, rng: np.random.Generator) -> np.ndarray:
    """`npoints` indices into `n` points, uniform without replacement (with replacement if `n < npoints`)."""
    return rng.choice(n, npoints, replace=n < npoints)


def flownet_flow(params, config: PipelineConfig, frame: int = 0, model_config=None):
    r"""A flow source running FlowNet3D (`flownet3d_forward`, eval mode) in the FlyingThings3D frame.

    With :math:`R, \mathbf t` the compensated pose, :math:`F` = diag(1, -1, 1), :math:`S` = diag(scale) and
    :math:`\mathbf c` the mean of the sampled live points in the camera frame:

    .. math:: \mathbf q = S F (R^\top(\mathbf x - \mathbf t) - \mathbf c), \qquad
              \mathbf v_{world} = R\, F S^{-1} \mathbf v_{net}(\mathbf q_{live}, \mathbf q_{canonical})

    on `npoints` sampled points of each cloud; the flow of every live point is the three-NN
    interpolation of the sampled ones. `frame` seeds the sampling (with `config.seed`). `params` and
    `model_config` as `reference.flownet3d_config.read_weights_npz` returns them; the model must be the `xyz` variant
    (the input is depth only).
    """
    if model_config is not None and model_config.in_channels != 0:
        raise ValueError(f"model_config: the pipeline is depth-only and needs the 'xyz' variant, got '{model_config.features}'")
    def flow_fn(live_world, canonical_world, cam_to_world):
        rng = np.random.default_rng([config.seed, frame])
        R, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        live_cam = (live_world - t) @ R                              # R^T (x - t)
        can_cam = (canonical_world - t) @ R
        i1 = sample_indices(len(live_cam), config.npoints, rng)
        i2 = sample_indices(len(can_cam), config.npoints, rng)
        s = flyingthings_scale(live_cam) if config.scale is None else np.asarray(config.scale, dtype=np.float64)
        c = live_cam[i1].mean(axis=0)
        to_net = OPENCV_TO_FLYINGTHINGS * s                          # S F (diagonal)
        v_net = flownet3d_forward(params, (live_cam[i1] - c) @ to_net, (can_cam[i2] - c) @ to_net,
                                  config=model_config)
        v_world = (v_net / np.diag(to_net)) @ R.T                    # R F S^{-1} v
        return interpolate_three_nn(live_world[i1], v_world, live_world)
    return flow_fn


# --- steps 3-4: the synthetic live volume -----------------------------------------------------------

def warp_points(points, flow) -> np.ndarray:
    r"""Paper Eq. 5: :math:`\mathcal X_g^{n\prime} = \{\mathbf x + v(\mathbf x) \mid \mathbf x \in \mathcal X_l^n\}`."""
    return as_float_array(points, "points", shape=(None, 3)) + as_float_array(flow, "flow", shape=(None, 3))


def synthetic_depth(warped, K, cam_to_world, height, width) -> np.ndarray:
    r"""The synthetic depth map :math:`\tilde D^n`: the warped cloud z-buffered at the compensated pose."""
    return project_to_depth(warped, K, cam_to_world, height, width)


def live_volume(depth, K, cam_to_world, origin, config: PipelineConfig) -> tuple[np.ndarray, np.ndarray]:
    r""":math:`\phi_n`: `depth` integrated into an empty volume (TSDF 1, weight 0)."""
    empty = (np.ones(config.shape), np.zeros(config.shape))
    return integrate_tsdf(*empty, depth, K, cam_to_world, origin, config.voxel_size, config.trunc_voxels)


# --- steps 5-6: refinement and fusion ---------------------------------------------------------------

def refine(phi_n, w_n, phi_g, w_g, config: PipelineConfig, baseline: str | None = None):
    r"""The voxel field :math:`v` with :math:`\phi_n(\mathbf x + \mathbf v) \approx \phi_{global}(\mathbf x)`.

    `baseline` None: Eq. 6-8, `config.refine_iterations` steps from :math:`v = 0`. `"killing"` /
    `"sobolev"`: that solver to its stopping rule (at most `config.baseline_iterations`). Returns
    `(v, info)` with the Eq. 6 energy over the band before and after, and the iterations run.
    """
    zero = np.zeros(phi_n.shape + (3,))
    band = band_mask(phi_n, phi_g, w_n, w_g)
    before = refine_energy(phi_n, phi_g, zero, band)
    if baseline is None:
        v = refine_field(phi_n, phi_g, zero, config.refine_iterations, config.refine_step, w_n, w_g,
                         trunc_voxels=config.trunc_voxels)
        iterations = config.refine_iterations
    else:
        solver = {"killing": killing_fusion, "sobolev": sobolev_fusion}[baseline]
        live, canonical = observed_only(phi_n, w_n, phi_g, w_g)
        v, out = solver(live, canonical, iterations=config.baseline_iterations, step=config.baseline_step,
                        trunc_voxels=config.trunc_voxels,
                        return_info=True)
        iterations = out["iterations"]
    return v, {"energy_before": before, "energy_after": refine_energy(phi_n, phi_g, v, band),
               "refine_iterations": iterations, "band_voxels": int(band.sum())}


def observed_only(phi_n, w_n, phi_g, w_g) -> tuple[np.ndarray, np.ndarray]:
    r"""The two volumes as the variational baselines see them: where only one is observed, the other
    takes its value.

    .. math:: \phi_n' = \begin{cases}\phi_n & W_n > 0 \\ \phi_g & \text{else}\end{cases}, \qquad
              \phi_g' = \begin{cases}\phi_g & W_g > 0 \\ \phi_n' & \text{else}\end{cases}

    KillingFusion and SobolevFusion sum their energies over every voxel; an unobserved voxel holds
    TSDF 1, so the edge of an observation (e.g. just behind the truncation band) is a jump of 2 whose
    gradient drives the data and level-set terms to updates of several voxels per step. Filled this
    way, a voxel observed in one volume only has no residual and the jump appears only where neither
    volume saw anything.
    """
    live = np.where(w_n > 0, phi_n, phi_g)
    return live, np.where(w_g > 0, phi_g, live)


def fuse_live(phi_g, w_g, phi_n, w_n, v, max_weight=np.inf) -> tuple[np.ndarray, np.ndarray]:
    r"""Step 6: :math:`\phi_{global} \leftarrow \frac{W_g \phi_g + W_n' \phi_n'}{W_g + W_n'}` with
    :math:`\phi_n' = \phi_n(\mathbf x + \mathbf v)`, :math:`W_n' = W_n(\mathbf x + \mathbf v)`.

    The average is clipped to [-1, 1]: a weighted mean of values in [-1, 1] can round past 1 by an ulp.
    """
    phi, w = fuse(phi_g, w_g, warp_volume(phi_n, v), warp_volume(w_n, v), max_weight)
    return np.clip(phi, -1.0, 1.0), w


# --- the sequence ------------------------------------------------------------------------------------

class Reconstruction:
    """The canonical model and the camera pose, updated frame by frame (`first_frame`, then `process_frame`)."""

    def __init__(self, K, height: int, width: int, config: PipelineConfig | None = None):
        self.config = PipelineConfig() if config is None else config
        self.K = check_intrinsics(K)
        self.height, self.width = as_int(height, "height", low=1), as_int(width, "width", low=1)
        self.origin = None
        self.tsdf = self.weight = None
        self.pose = np.eye(4)

    def first_frame(self, depth) -> dict:
        """Place the volume on frame 0's cloud and integrate it at the identity pose (world = this camera)."""
        depth = self._depth(depth)
        points = depth_to_points(depth, self.K, np.eye(4))
        if len(points) == 0:
            raise ValueError("depth of the first frame has no valid pixel")
        self.origin = volume_origin(points, self.config.volume, self.config.voxel_size)
        self.tsdf, self.weight = live_volume(depth, self.K, self.pose, self.origin, self.config)
        return {"points": len(points)}

    def process_frame(self, depth, flow_fn=None) -> dict:
        """Steps 1-6 for one live frame (module docstring); returns per-step figures and times (s)."""
        if self.tsdf is None:
            raise ValueError("process_frame before first_frame: the canonical volume is empty")
        cfg, times = self.config, {}
        depth = self._depth(depth)
        tic = time.perf_counter()
        live_cam = depth_to_points(depth, self.K, np.eye(4))
        points, normals = raycast(self.tsdf, self.weight, self.K, self.pose, self.height, self.width,
                                  self.origin, cfg.voxel_size)
        hit = np.isfinite(points[..., 0])
        canonical, canonical_normals = points[hit], normals[hit]
        times["raycast"] = time.perf_counter() - tic
        tic = time.perf_counter()
        self.pose, icp = rigid_alignment(live_cam, canonical, canonical_normals, self.pose, cfg)
        live_world = live_cam @ self.pose[:3, :3].T + self.pose[:3, 3]
        times["icp"] = time.perf_counter() - tic
        tic = time.perf_counter()
        flow = np.zeros_like(live_world) if flow_fn is None else flow_fn(live_world, canonical, self.pose)
        times["flow"] = time.perf_counter() - tic
        tic = time.perf_counter()
        depth_n = synthetic_depth(warp_points(live_world, flow), self.K, self.pose, self.height, self.width)
        phi_n, w_n = live_volume(depth_n, self.K, self.pose, self.origin, cfg)
        times["live_volume"] = time.perf_counter() - tic
        tic = time.perf_counter()
        v, info = refine(phi_n, w_n, self.tsdf, self.weight, cfg, baseline=cfg.baseline if flow_fn is None else None)
        times["refine"] = time.perf_counter() - tic
        tic = time.perf_counter()
        self.tsdf, self.weight = fuse_live(self.tsdf, self.weight, phi_n, w_n, v, cfg.max_weight)
        times["fuse"] = time.perf_counter() - tic
        return {"icp_rmse": icp["rmse"], "icp_fitness": icp["fitness"], "icp_iterations": icp["iterations"],
                "live_points": len(live_cam), "canonical_points": len(canonical),
                "flow_mean": float(np.linalg.norm(flow, axis=1).mean()), **info,
                **{f"time_{k}": t for k, t in times.items()}}

    def _depth(self, depth) -> np.ndarray:
        depth = check_depth(depth)
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth has shape {depth.shape} but the camera is {self.height}x{self.width}")
        return depth
