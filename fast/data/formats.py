"""Which loader reads a scene-flow data folder: FlowNet3D's FlyingThings3D or KITTI `.npz` files, or HPLFlowNet's
layout (`detect_format`, `open_dataset`; used by ``python -m fast.evaluate``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .datasets import KITTI, FlyingThings3D
from .hplflownet import HPLFlowNet, is_hpl_folder

FORMATS = ("ft3d", "kitti", "hpl")  # FlowNet3D's FlyingThings3D / KITTI .npz; HPLFlowNet's pc1.npy/pc2.npy folders


def detect_format(root) -> str:
    """`"hpl"` for HPLFlowNet's layout (folders of `pc1.npy`, `pc2.npy`: `fast.data.hplflownet`), else
    `"ft3d"` or `"kitti"` from the keys of the first `.npz` under `root` (FT3D: `points1`, KITTI: `pos1`)."""
    root = Path(root)
    if is_hpl_folder(root):
        return "hpl"
    first = next(iter(sorted(root.rglob("*.npz"))), None)
    if first is None:
        raise ValueError(f"data folder {root} holds no .npz file (FlowNet3D's format) and no pc1.npy (HPLFlowNet's)")
    try:
        with np.load(first) as f:
            keys = set(f.files)
    except Exception as e:
        raise ValueError(f"data file {first} cannot be read as .npz: {e}") from e
    if "points1" in keys:
        return "ft3d"
    if "pos1" in keys:
        return "kitti"
    raise ValueError(f"data file {first} is neither FlyingThings3D (points1, points2, ...) nor KITTI "
                     f"(pos1, pos2, gt) .npz: keys {sorted(keys)}")


def open_dataset(root, fmt: str = "auto", npoints: int = 2048, seed: int = 0, train: bool = False):
    """The `fast.data` Dataset of a FlowNet3D data folder (FT3D: its `train/` or `test/` split), or of
    an HPLFlowNet-layout folder (`fast.data.hplflownet.HPLFlowNet`: FT3D subset's `train/` or `val/`, or KITTI)."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"data folder {root} does not exist")
    if fmt not in ("auto", *FORMATS):
        raise ValueError(f"format must be 'auto' or one of {FORMATS}, got {fmt!r}")
    if fmt == "auto":
        fmt = detect_format(root)
    if fmt == "hpl":
        return HPLFlowNet(root, npoints=npoints, train=train, seed=seed)
    if fmt == "kitti":
        return KITTI(root, npoints=npoints, seed=seed)
    return FlyingThings3D(root, npoints=npoints, train=train, seed=seed)
