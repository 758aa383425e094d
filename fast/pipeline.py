r"""The scene-flow integrator in torch: FlowNet3D++'s per-frame pipeline (paper Sec. 3.2), CPU or CUDA.

Same steps, names and decisions as `reference.pipeline` (its docstring is the contract: rigid ICP
against the ray-cast model, flow live -> canonical, Eq. 5 warp, synthetic depth at the compensated
pose, live volume, Eq. 6-8 refinement, fusion), on `fast`'s core. Volumes are `(X, Y, Z)` tensors in
the reconstruction's dtype and device; clouds `(N, 3)`; poses 4x4 in the same dtype. The numbers
live in `PipelineConfig`, a plain table `reference.pipeline_config` defines and both sides read
(the README, "Layout": a table is written once where the reference reads it without torch).

Flow sources: `oracle_flow(targets)`, `flownet_flow(model, config, frame)` (a trained `FlowNet3D`,
through `fast.predict_flow` with the per-axis scale) or None (the KillingFusion /
SobolevFusion baseline). Every step is timed (`time_*` in the returned figures); on CUDA the clock
synchronises first, so the times are the GPU's.

Work in proportion to the surface (`Reconstruction(sparse=True)`, the default). The step functions
above take and return whole volumes; `Reconstruction` composes them so that a frame touches only the
blocks (BLOCK^3 voxels, `fast.tsdf.Blocks`) where something happens, with the same result bit for bit
(`sparse=False` runs the step functions on whole volumes; tests/test_pipeline.py compares the two):

* it tracks the canonical volume's `active_blocks` (those holding anything but TSDF 1 at a weight
  within the cap), updated after each fusion for the blocks fusion wrote;
* ray casting marches only where those blocks are (`fast.tsdf._raycast`);
* the live volume is integrated in place into a buffer kept between frames, whose boxes from the
  previous frame are first reset to unobserved (`fast.tsdf._integrate` reports the boxes it works on);
* the band is searched only in the live integration's per-voxel boxes and the active blocks, and
  the refinement (`fast.refine._descend_band`) or the baseline (`fast.baselines._killing_band`, the
  observed-only volumes read through a sampler instead of being built) runs on it; the field exists
  only there;
* fusion writes into the canonical volume, in place, the voxels of the live boxes and the active
  blocks (`fast.refine._fuse_region`): elsewhere it would change nothing.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from reference.pipeline_config import AUTO_EXTENT, PipelineConfig  # the shared table (no computation)

from ._checks import as_int, as_points
from .baselines import in_union_band, killing_fusion, killing_fusion_band, sobolev_fusion, sobolev_fusion_band
from .camera import check_depth, check_intrinsics, points_of_depth, project_to_depth, zbuffer
from .icp import point_to_plane_icp
from .inference import predict_flow
from .neighbours import interpolate_three_nn
from .refine import (band_energy, band_mask, descend_band, fuse, fuse_region, in_band, refine_energy, refine_field,
                     warp_volume)
from .tsdf import (BEHIND, FULL, Blocks, active_blocks, active_voxels, empty_volume, integrate_tsdf, integrate_unchecked,
                   integration_args, raycast, raycast_unchecked)

__all__ = ["PipelineConfig", "Reconstruction", "volume_origin", "downsample", "rigid_alignment", "oracle_flow",
           "flyingthings_scale", "sample_indices", "flownet_flow", "warp_points", "synthetic_depth", "live_volume",
           "refine", "observed_only", "fuse_live", "STEPS"]

STEPS = ("raycast", "icp", "flow", "live_volume", "refine", "fuse")   # the timed steps, in order
_FLIP_Y = (1.0, -1.0, 1.0)                                            # OpenCV y down -> FlyingThings3D y up


def volume_origin(points, volume: int, voxel_size: float) -> torch.Tensor:
    """Voxel (0, 0, 0)'s world position centring the volume on the bounding box of `points` `(N, 3)`."""
    points = as_points(points, "points")
    centre = 0.5 * (points.min(dim=0).values + points.max(dim=0).values)           # (3,)
    return centre - 0.5 * (as_int(volume, "volume", low=2) - 1) * float(voxel_size)


def downsample(depth, K, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Every `factor`-th pixel and the matching intrinsics (f / s, c / s)."""
    depth = check_depth(depth)
    K = check_intrinsics(K).clone()
    factor = as_int(factor, "factor", low=1)
    K[:2] /= factor
    return depth[::factor, ::factor], K


def rigid_alignment(live_cam, canonical_points, canonical_normals, init, config: PipelineConfig):
    """Eq. 1: the live frame's camera-to-world pose by point-to-plane ICP against the ray-cast model."""
    return point_to_plane_icp(live_cam, canonical_points, canonical_normals, init=init,
                              iterations=config.icp_iterations, max_distance=config.icp_max_distance,
                              return_info=True)


def oracle_flow(canonical_targets):
    """A flow source from ground truth: each live point's canonical position `(N, 3)`, world coordinates."""
    targets = as_points(canonical_targets, "canonical_targets")

    def flow_fn(live_world, canonical_world, cam_to_world):
        if live_world.shape[0] != targets.shape[0]:
            raise ValueError(f"canonical_targets has {targets.shape[0]} rows but the live cloud {live_world.shape[0]}")
        return targets.to(live_world) - live_world                                  # (N, 3)
    return flow_fn


def flyingthings_scale(live_cam) -> torch.Tensor:
    """The automatic isotropic scale `AUTO_EXTENT / max(x span, y span)` (1st-99th percentile), `(3,)`."""
    live_cam = as_points(live_cam, "live_cam")
    q = torch.quantile(live_cam[:, :2], torch.tensor([0.01, 0.99], dtype=live_cam.dtype, device=live_cam.device),
                       dim=0)                                                       # (2, 2)
    extent = float((q[1] - q[0]).max().clamp(min=1e-6))
    return torch.full((3,), AUTO_EXTENT / extent, dtype=live_cam.dtype, device=live_cam.device)


def sample_indices(n: int, npoints: int, rng: np.random.Generator) -> torch.Tensor:
    """`npoints` indices into `n` points, uniform without replacement (with replacement if `n < npoints`);
    drawn by NumPy's generator so the reference draws the same ones from the same seed."""
    return torch.from_numpy(rng.choice(n, npoints, replace=n < npoints))


def flownet_flow(model: torch.nn.Module, config: PipelineConfig, frame: int = 0):
    r"""A flow source running a trained FlowNet3D in the FlyingThings3D frame (see reference.flownet_flow):
    :math:`\mathbf q = S F (R^\top(\mathbf x - \mathbf t) - \mathbf c)`, :math:`\mathbf v = R F S^{-1} \mathbf v_{net}`."""
    if getattr(getattr(model, "config", None), "in_channels", 0) != 0:
        raise ValueError(f"model: the pipeline is depth-only and needs the 'xyz' variant, got '{model.config.features}'")
    model.eval()

    def flow_fn(live_world, canonical_world, cam_to_world):
        rng = np.random.default_rng([config.seed, frame])
        R, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        live_cam = (live_world - t) @ R                                             # (N, 3) = R^T (x - t)
        can_cam = (canonical_world - t) @ R                                         # (M, 3)
        i1 = sample_indices(live_cam.shape[0], config.npoints, rng).to(live_cam.device)
        i2 = sample_indices(can_cam.shape[0], config.npoints, rng).to(live_cam.device)
        s = flyingthings_scale(live_cam) if config.scale is None else torch.tensor(config.scale, dtype=live_cam.dtype)
        flip = torch.tensor(_FLIP_Y, dtype=live_cam.dtype, device=live_cam.device)  # (3,)
        c = live_cam[i1].mean(dim=0)                                                # (3,)
        p = next(model.parameters())
        q1 = ((live_cam[i1] - c) * flip).to(p)                                      # (npoints, 3), y up
        q2 = ((can_cam[i2] - c) * flip).to(p)
        with torch.no_grad():
            v = predict_flow(model, q1[None], q2[None], scale=[float(x) for x in s],
                             npoints=config.npoints)[0]                             # (npoints, 3), / S
        v_world = (v.to(live_cam) * flip) @ R.T                                     # R F S^-1 v_net
        return interpolate_three_nn(live_world[i1], v_world, live_world)            # (N, 3)
    return flow_fn


def warp_points(points, flow) -> torch.Tensor:
    """Eq. 5: x + v(x)."""
    points, flow = as_points(points, "points"), as_points(flow, "flow")
    if points.shape != flow.shape:
        raise ValueError(f"flow has shape {tuple(flow.shape)} but points has {tuple(points.shape)}")
    return points + flow


def synthetic_depth(warped, K, cam_to_world, height, width) -> torch.Tensor:
    """The warped cloud z-buffered at the compensated pose, `(H, W)`."""
    return project_to_depth(warped, K, cam_to_world, height, width)


def live_volume(depth, K, cam_to_world, origin, config: PipelineConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """phi_n: `depth` integrated into an empty volume of `depth`'s dtype and device."""
    tsdf, weight = empty_volume(config.shape, dtype=depth.dtype, device=depth.device)  # (X, Y, Z) each
    return integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, config.voxel_size, config.trunc_voxels)


def refine(phi_n, w_n, phi_g, w_g, config: PipelineConfig, baseline: str | None = None):
    """Eq. 6-8 for `config.refine_iterations` steps from v = 0 (`baseline` None) or the KillingFusion /
    SobolevFusion solver to its stopping rule; returns `(v (X, Y, Z, 3), info)` (see reference.refine)."""
    zero = torch.zeros(phi_n.shape + (3,), dtype=phi_n.dtype, device=phi_n.device)  # (X, Y, Z, 3)
    band = band_mask(phi_n, phi_g, w_n, w_g)                                        # (X, Y, Z) bool
    before = float(refine_energy(phi_n, phi_g, zero, band))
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
    return v, {"energy_before": before, "energy_after": float(refine_energy(phi_n, phi_g, v, band)),
               "refine_iterations": iterations, "band_voxels": int(band.sum())}


def observed_only(phi_n, w_n, phi_g, w_g) -> tuple[torch.Tensor, torch.Tensor]:
    """The volumes as the baselines see them: where only one is observed, the other takes its value
    (see reference.observed_only: the observation edge is otherwise a TSDF jump of 2). Elementwise:
    volumes `(X, Y, Z)`, or the values of some voxels of each (`Reconstruction`'s band)."""
    live = observed_live(phi_n, w_n, phi_g)
    return live, torch.where(w_g > 0, phi_g, live)


def observed_live(phi_n, w_n, phi_g) -> torch.Tensor:
    """The live half of `observed_only`: phi_n where it is observed, phi_g elsewhere."""
    return torch.where(w_n > 0, phi_n, phi_g)


def fuse_live(phi_g, w_g, phi_n, w_n, v, max_weight=float("inf")) -> tuple[torch.Tensor, torch.Tensor]:
    """Step 6: phi_n(x + v) and W_n(x + v) averaged into the canonical volume (Curless and Levoy).

    The average is clamped to [-1, 1]: a weighted mean of values in [-1, 1] can round past 1 by an ulp."""
    phi, w = fuse(phi_g, w_g, warp_volume(phi_n, v), warp_volume(w_n, v), max_weight)
    return phi.clamp(-1.0, 1.0), w


class Reconstruction:
    """The canonical model and the camera pose, updated frame by frame (`first_frame`, then `process_frame`).

    `sparse=True` (default): each frame works on the blocks where something happens (module
    docstring) and updates `tsdf` and `weight` in place; `sparse=False`: the step functions on whole
    volumes, each frame returning new ones. Both give the same volumes, pose and figures."""

    def __init__(self, K, height: int, width: int, config: PipelineConfig | None = None,
                 dtype=torch.float32, device=None, sparse: bool = True):
        self.config = PipelineConfig() if config is None else config
        self.dtype, self.device = dtype, torch.device(device) if device is not None else torch.device("cpu")
        self.K = check_intrinsics(torch.as_tensor(np.asarray(K, dtype=np.float64))).to(self.device, dtype)
        self.height, self.width = as_int(height, "height", low=1), as_int(width, "width", low=1)
        if not isinstance(sparse, bool):
            raise ValueError(f"sparse must be True or False, got {sparse!r}")
        self.sparse = sparse
        self.origin = None
        self.tsdf = self.weight = None
        self.pose = torch.eye(4, dtype=dtype, device=self.device)
        self._blocks = self._active = self._live = None                  # the sparse path's state
        self._live_boxes = []

    def first_frame(self, depth) -> dict:
        """Place the volume on frame 0's cloud and integrate it at the identity pose (world = this camera)."""
        depth = self._depth(depth)                                                  # checked here, once
        points = points_of_depth(depth, self.K, self.pose)                          # (N, 3)
        if points.shape[0] == 0:
            raise ValueError("depth of the first frame has no valid pixel")
        self.origin = volume_origin(points, self.config.volume, self.config.voxel_size)
        self.tsdf, self.weight = live_volume(depth, self.K, self.pose, self.origin, self.config)
        if self.sparse:
            self._blocks = Blocks(self.config.shape, self.device)
            self._active = active_blocks(self.tsdf, self.weight, self.config.max_weight)
        return {"points": int(points.shape[0])}

    def process_frame(self, depth, flow_fn=None) -> dict:
        """Steps 1-6 for one live frame; returns per-step figures and times (s), as reference.process_frame."""
        if self.tsdf is None:
            raise ValueError("process_frame before first_frame: the canonical volume is empty")
        cfg, times = self.config, {}
        depth = self._depth(depth)                     # checked here, once: what follows is made from checked inputs
        clock = _Clock(self.device)
        live_cam = points_of_depth(depth, self.K, torch.eye(4, dtype=self.dtype, device=self.device))  # (N, 3)
        if self.sparse:
            points, normals = raycast_unchecked(self.tsdf, self.weight, self.K, self.pose, self.height, self.width,
                                       self.origin, cfg.voxel_size, self._active)  # (H, W, 3) each
        else:
            points, normals = raycast(self.tsdf, self.weight, self.K, self.pose, self.height, self.width,
                                      self.origin, cfg.voxel_size)
        hit = torch.isfinite(points[..., 0])
        canonical, canonical_normals = points[hit], normals[hit]                    # (M, 3) each
        times["raycast"] = clock.lap()
        if canonical.shape[0] == 0:
            raise ValueError("the canonical model ray-casts to nothing at the current pose (object left the volume?)")
        self.pose, icp = rigid_alignment(live_cam, canonical, canonical_normals, self.pose, cfg)
        live_world = live_cam @ self.pose[:3, :3].T + self.pose[:3, 3]              # (N, 3)
        times["icp"] = clock.lap()
        flow = torch.zeros_like(live_world) if flow_fn is None else flow_fn(live_world, canonical, self.pose)
        times["flow"] = clock.lap()
        warped = warp_points(live_world, flow)                                      # checks the flow source's output
        depth_n = zbuffer(warped, self.K, self.pose, self.height, self.width)       # synthetic_depth, unchecked
        baseline = cfg.baseline if flow_fn is None else None
        if self.sparse:
            boxes = self._live_volume(depth_n)
            times["live_volume"] = clock.lap()
            moving, v_moving, info = self._refine(boxes, baseline)
            times["refine"] = clock.lap()
            self._fuse(boxes, moving, v_moving)
            times["fuse"] = clock.lap()
        else:
            phi_n, w_n = live_volume(depth_n, self.K, self.pose, self.origin, cfg)
            times["live_volume"] = clock.lap()
            v, info = refine(phi_n, w_n, self.tsdf, self.weight, cfg, baseline=baseline)
            times["refine"] = clock.lap()
            self.tsdf, self.weight = fuse_live(self.tsdf, self.weight, phi_n, w_n, v, cfg.max_weight)
            times["fuse"] = clock.lap()
        return {"icp_rmse": icp["rmse"], "icp_fitness": icp["fitness"], "icp_iterations": icp["iterations"],
                "live_points": int(live_cam.shape[0]), "canonical_points": int(canonical.shape[0]),
                "flow_mean": float(flow.norm(dim=1).mean()), **info,
                **{f"time_{k}": t for k, t in times.items()}}

    # -- the sparse path (module docstring) -----------------------------------------------------------
    def _live_volume(self, depth_n):
        """`live_volume` into the kept buffer: last frame's boxes reset, then integrated in place; returns
        the boxes this integration worked on (every live voxel with weight > 0 lies in one)."""
        cfg = self.config
        if self._live is None:
            self._live = empty_volume(cfg.shape, dtype=self.dtype, device=self.device)
        F, W = self._live
        self._blocks.reset(F, W, self._live_boxes)
        args = integration_args(F, depth_n, self.K, self.pose, self.origin, cfg.voxel_size, cfg.trunc_voxels,
                                float("inf"))                                       # integrate_tsdf's, unchecked
        self._live_boxes = integrate_unchecked(F, W, *args)
        return self._live_boxes

    def _refine(self, boxes, baseline):
        """`refine` on the band alone: `(moving voxels (M,), their field (M, 3), info)`, the field 0
        elsewhere. The intersection band (Eq. 6-8 and the reported energies) lies in the live
        volume's per-voxel boxes and the active blocks; the baselines' union band in the union of the
        two (outside, the live volume is unobserved or d = 1 exactly, and the canonical is TSDF 1)."""
        cfg = self.config
        phi_n, w_n = self._live
        phi_g, w_g = self.tsdf, self.weight
        Fn, Wn, G, Wg = (t.view(-1) for t in (phi_n, w_n, phi_g, w_g))
        per_voxel = self._blocks.of_boxes(boxes, kinds=(FULL, BEHIND))
        V = torch.unique(self._blocks.voxels(per_voxel & self._active))       # sorted, as band_mask's nonzero
        band = V[in_band(Fn[V], G[V], Wn[V], Wg[V])]                          # band_mask(phi_n, phi_g, w_n, w_g)
        _, Y, Z = phi_n.shape
        coords = torch.stack([band // (Y * Z), (band // Z) % Y, band % Z])    # (3, M)
        x = coords.to(self.dtype)
        target = G[band]
        zero = torch.zeros((band.numel(), 3), dtype=self.dtype, device=self.device)
        before = float(band_energy(phi_n, target, x.T, zero))
        if baseline is None:
            vb = descend_band(phi_n, target, x, zero.T.clone(), cfg.refine_iterations,
                              cfg.refine_step * cfg.trunc_voxels ** 2)   # refine_field's rate
            flat, values, iterations = band, vb.T, cfg.refine_iterations
            at_band = values
        else:                                                                 # observed_only, read through a sampler
            V = torch.unique(self._blocks.voxels(per_voxel | self._active))
            flat = V[in_union_band(*observed_only(Fn[V], Wn[V], G[V], Wg[V]))]  # solver_band(observed_only(...))

            def sample(index):
                return observed_live(Fn[index], Wn[index], G[index])

            _, canonical = observed_only(Fn[flat], Wn[flat], G[flat], Wg[flat])
            solve = {"killing": killing_fusion_band, "sobolev": sobolev_fusion_band}[baseline]
            values, out = solve(phi_n.shape, flat, sample, canonical,
                                iterations=cfg.baseline_iterations, step=cfg.baseline_step,
                                trunc_voxels=cfg.trunc_voxels)
            iterations = out["iterations"]
            at_band = values[torch.searchsorted(flat, band)] if band.numel() else zero
        after = float(band_energy(phi_n, target, x.T, at_band))
        keep = (values != 0).any(dim=1)                                       # warp_volume's moving voxels
        return flat[keep], values[keep], {"energy_before": before, "energy_after": after,
                                          "refine_iterations": iterations, "band_voxels": int(band.numel())}

    def _fuse(self, boxes, moving, v_moving):
        """`fuse_live` in place on the voxels it can change, then the active blocks updated there."""
        region_blocks = self._blocks.of_boxes(boxes) | self._active
        region = self._blocks.voxels(region_blocks)                           # (B, BLOCK^3)
        phi_n, w_n = self._live
        fuse_region(self.tsdf, self.weight, phi_n, w_n, region, moving, v_moving, self.config.max_weight)
        G, Wg = self.tsdf.view(-1)[region], self.weight.view(-1)[region]
        self._active[region_blocks] = active_voxels(G, Wg, self.config.max_weight).any(dim=1).cpu()

    def _depth(self, depth) -> torch.Tensor:
        if isinstance(depth, np.ndarray):
            depth = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float64))
        depth = check_depth(depth).to(self.device, self.dtype)
        if tuple(depth.shape) != (self.height, self.width):
            raise ValueError(f"depth has shape {tuple(depth.shape)} but the camera is {self.height}x{self.width}")
        return depth


class _Clock:
    """Seconds since the last lap; synchronises CUDA first so GPU work is counted where it runs."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.t = self._now()

    def _now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    def lap(self) -> float:
        now = self._now()
        dt, self.t = now - self.t, now
        return dt
