"""The reconstruction pipeline's numbers: one table both `reference.pipeline` and `fast.pipeline` read.

Torch-free and free of computation, and its import pulls NumPy alone (no SciPy, scikit-image or
trimesh): `fast` reads it without loading the reference's solvers (README, "Layout").
The decisions behind the numbers are in `reference.pipeline`'s docstring.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ._checks import as_int, as_positive

AUTO_EXTENT = 8.0                                   # metres an object spans after automatic scaling
OPENCV_TO_FLYINGTHINGS = np.diag([1.0, -1.0, 1.0])  # y down (OpenCV) -> y up (FlyingThings3D, fast.data.synthetic)
BASELINES = ("killing", "sobolev")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Every number of the pipeline; defaults are the paper's (Sec. 4.2.1) unless noted.

    A plain table (no computation) read by both `reference.pipeline` and `fast.pipeline`.
    """
    volume: int = 256                   # voxels per side (paper: 256^3)
    voxel_size: float = 0.003           # metres (paper: 3 mm for Snoopy / Duck, 5 mm for VolumeDeform)
    trunc_voxels: float = 4.0           # truncation in voxels (paper: 4)
    max_weight: float = float("inf")    # weight cap of the canonical volume (InfiniTAM uses 100)
    refine_iterations: int = 30         # Eq. 7 steps per frame (paper: 30 for benchmarking)
    refine_step: float = 0.1            # alpha of Eq. 7 (paper: 0.1)
    icp_iterations: int = 20
    icp_max_distance: float = 0.05      # metres; matches farther apart are rejected
    npoints: int = 2048                 # points per cloud the network sees (FlowNet3D: 2048)
    scale: tuple | None = None          # (sx, sy, sz) into the FlyingThings3D range; None = automatic
    baseline: str = "killing"           # flow source "none": "killing" or "sobolev"
    baseline_iterations: int = 100      # cap of the baseline's iterations (it stops earlier: largest update < 0.01 voxel)
    baseline_step: float = 0.1          # the baseline's gradient step (the papers' 0.1, voxel units)
    seed: int = 0                       # the point sampling for the network

    def __post_init__(self):
        as_int(self.volume, "volume", low=2)
        as_positive(self.voxel_size, "voxel_size")
        as_positive(self.trunc_voxels, "trunc_voxels")
        if not self.max_weight >= 1:
            raise ValueError(f"max_weight must be >= 1, got {self.max_weight}")
        as_int(self.refine_iterations, "refine_iterations", low=0)
        as_positive(self.refine_step, "refine_step")
        as_int(self.icp_iterations, "icp_iterations", low=1)
        as_positive(self.icp_max_distance, "icp_max_distance")
        as_int(self.npoints, "npoints", low=1)
        if self.scale is not None:
            if len(self.scale) != 3:
                raise ValueError(f"scale must be three factors (sx, sy, sz), got {self.scale!r}")
            for s in self.scale:
                as_positive(s, "scale")
        if self.baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {self.baseline!r}")
        as_int(self.baseline_iterations, "baseline_iterations", low=1)
        as_positive(self.baseline_step, "baseline_step")
        as_int(self.seed, "seed", low=0)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.volume,) * 3
