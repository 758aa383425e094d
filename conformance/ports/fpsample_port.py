"""fpsample as a port: `fpsample.fps_sampling`, vanilla farthest point sampling.

Translation (fpsample's README and docstring, https://github.com/leonardodalinky/fpsample):
``fps_sampling(pc, n_samples, start_idx=0)`` returns the selected indices; the protocol starts at
index 0 (FlowNet3D's CUDA kernel), so ``start_idx=0`` is passed (fpsample's default, ``None``, picks a
random start). The order among equally far points is fpsample's.
"""
from __future__ import annotations

from importlib.metadata import version

import fpsample
import numpy as np

__version__ = f"fpsample {version('fpsample')}"


def farthest_point_sample(points, npoint):
    return np.asarray(fpsample.fps_sampling(np.ascontiguousarray(points), int(npoint), start_idx=0))
