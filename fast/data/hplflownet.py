r"""HPLFlowNet's FlyingThings3D and KITTI layout: one folder per pair holding ``pc1.npy`` and ``pc2.npy``.

HPLFlowNet (Gu et al., CVPR 2019) released its preprocessed data this way, and PointPWC-Net, FLOT,
and most later methods read it: ``FlyingThings3D_subset_processed_35m/{train,val}/<pair>/`` and
``KITTI_processed_occ_final/<pair>/``, each ``pc1.npy`` / ``pc2.npy`` an ``(N, 3)`` float32 array
whose rows *correspond*: ``pc2[i]`` is where ``pc1[i]`` moved, so the flow is ``pc2 - pc1``, and
points occluded in frame 2 were removed in the preprocessing (every remaining point is valid).
`HPLFlowNet` reads both as `fast.data.FlyingThings3D` reads FlowNet3D's files (the same sample
dict), with HPLFlowNet's conventions (its ``datasets/flyingthings3d_subset.py``, ``kitti.py`` and
``transforms.ProcessData``):

* **FlyingThings3D subset** (a root with ``train/`` or ``val/``): x and z are negated on loading
  (HPLFlowNet's "multiply -1 only for subset datasets"), which brings its camera frame to
  FlowNet3D's orientation (z forward). ``split`` ``train`` reads ``train/``, ``test`` reads ``val/``.
* **KITTI** (any other root): no negation; the ground is removed as HPLFlowNet does it, points with
  ``y < -1.4`` in *both* frames (its ``kitti.py``).
* **Depth cut** (both): only points with ``z < 35`` in both frames (HPLFlowNet's ``DEPTH_THRESHOLD``).
* **Sampling**: ``npoints`` indices for frame 1 and, *independently*, ``npoints`` for frame 2 from the
  points under the cut (so the two clouds no longer correspond, as in FlowNet3D's data); without
  replacement when there are enough points, else with. Training draws anew every epoch
  (``set_epoch``), evaluation one fixed draw per pair (seeded by ``seed`` and the pair index).
  Features are zeros (the data has no colours) and every point of frame 1 is valid.
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from .._checks import as_int, as_positive
from .._files import reading
from .datasets import cached_normals, default_cache_dir

DEPTH_THRESHOLD = 35.0          # HPLFlowNet's depth cut (metres, strict <, both frames)
GROUND_Y = -1.4                 # HPLFlowNet's KITTI ground: y < -1.4 in both frames


def pair_folders(root) -> list[Path]:
    """Folders under ``root`` holding a ``pc1.npy`` (sorted)."""
    return sorted(p.parent for p in Path(root).rglob("pc1.npy"))


def is_hpl_folder(root) -> bool:
    """Whether ``root`` is laid out as HPLFlowNet's data (a ``pc1.npy`` somewhere below it)."""
    root = Path(root)
    return root.is_dir() and next(root.rglob("pc1.npy"), None) is not None


def hpl_variant(root) -> str:
    """``"ft3d"`` for the FlyingThings3D subset (a ``train/`` or ``val/`` folder), else ``"kitti"``."""
    root = Path(root)
    return "ft3d" if (root / "train").is_dir() or (root / "val").is_dir() else "kitti"


def load_hpl_pair(folder, variant: str, depth_threshold: float = DEPTH_THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """``(pc1, pc2)`` of one pair folder after HPLFlowNet's conventions (module docstring), float64,
    rows corresponding; a missing or malformed file is a `ValueError` naming it."""
    folder = Path(folder)
    arrays = []
    for name in ("pc1.npy", "pc2.npy"):
        with reading(folder / name, "HPLFlowNet point file") as p:
            a = np.load(p, allow_pickle=False)
        if a.ndim != 2 or a.shape[1] < 3 or not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"{folder / name}: must be an (N, 3) float array, got {a.dtype} {a.shape}")
        arrays.append(np.asarray(a[:, :3], dtype=np.float64))
    pc1, pc2 = arrays
    if pc1.shape != pc2.shape:
        raise ValueError(f"{folder}: pc1.npy {pc1.shape} and pc2.npy {pc2.shape} must have corresponding rows")
    if variant == "ft3d":
        pc1, pc2 = pc1 * [-1.0, 1.0, -1.0], pc2 * [-1.0, 1.0, -1.0]
    keep = (pc1[:, 2] < depth_threshold) & (pc2[:, 2] < depth_threshold) & np.isfinite(pc1).all(1) & np.isfinite(pc2).all(1)
    if variant == "kitti":
        keep &= ~((pc1[:, 1] < GROUND_Y) & (pc2[:, 1] < GROUND_Y))
    if not keep.any():
        raise ValueError(f"{folder}: no usable point: none of its {len(pc1)} is finite and nearer than "
                         f"{depth_threshold} m in both frames" + (" and off the ground" if variant == "kitti" else ""))
    return pc1[keep], pc2[keep]


class HPLFlowNet(Dataset):
    """HPLFlowNet-layout pairs (module docstring) as a torch Dataset with `fast.data.FlyingThings3D`'s samples.

    root: the data folder; variant: ``"ft3d"``, ``"kitti"`` or ``"auto"`` (`hpl_variant`); split:
    ``"train"`` or ``"test"`` (the FlyingThings3D subset's ``train/`` or ``val/``; KITTI has one).
    """

    def __init__(self, root, npoints: int = 8192, train: bool = False, seed: int = 0, variant: str = "auto",
                 normals_k: int = 16, cache_dir=None, depth_threshold: float = DEPTH_THRESHOLD):
        root = Path(root)
        if not root.is_dir():
            raise ValueError(f"data folder {root} does not exist")
        self.variant = hpl_variant(root) if variant == "auto" else variant
        if self.variant not in ("ft3d", "kitti"):
            raise ValueError(f"variant must be 'ft3d', 'kitti' or 'auto', got {variant!r}")
        self.npoints = as_int(npoints, "npoints", low=1)
        self.seed = as_int(seed, "seed", low=0)
        self.normals_k = as_int(normals_k, "normals_k", low=3)
        self.depth_threshold = as_positive(depth_threshold, "depth_threshold")
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir() / "normals"
        self.train = bool(train)
        self.epoch = 0
        base = root
        if self.variant == "ft3d":
            base = root / ("train" if self.train else "val")
            if not base.is_dir():
                raise ValueError(f"{root}: HPLFlowNet's FlyingThings3D layout has no {base.name}/ folder")
        self.folders = pair_folders(base)
        if not self.folders:
            raise ValueError(f"{base}: no pair folder with pc1.npy / pc2.npy")

    def check(self) -> None:
        """Read every pair once: the first bad one is a `ValueError` naming it."""
        for f in self.folders:
            load_hpl_pair(f, self.variant, self.depth_threshold)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = as_int(epoch, "epoch", low=0)

    def __len__(self) -> int:
        return len(self.folders)

    def __getitem__(self, index: int) -> dict:
        index = as_int(index, "index", low=-len(self), high=len(self) - 1) % len(self)
        pc1, pc2 = load_hpl_pair(self.folders[index], self.variant, self.depth_threshold)
        n = pc1.shape[0]
        rng = np.random.default_rng((self.seed, self.epoch, index) if self.train else (self.seed, index))
        if n < self.npoints:
            warnings.warn(f"{self.folders[index]}: {n} points under the cut, fewer than npoints={self.npoints}; "
                          f"drawn with replacement", stacklevel=2)
        i1 = rng.choice(n, self.npoints, replace=n < self.npoints)
        i2 = rng.choice(n, self.npoints, replace=n < self.npoints)
        flow = pc2 - pc1                                                              # corresponding rows
        q1, q2 = pc1[i1], pc2[i2]
        offset = q1.mean(axis=0)
        key = hashlib.blake2b(np.ascontiguousarray(pc2).tobytes(), digest_size=20).hexdigest()  # content
        normals = cached_normals(pc2, key, self.normals_k, self.cache_dir)
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))    # noqa: E731
        zeros = torch.zeros(self.npoints, 3)
        return {"pc1": t(q1 - offset), "pc2": t(q2 - offset), "feat1": zeros, "feat2": zeros.clone(),
                "flow": t(flow[i1]), "mask": torch.ones(self.npoints, dtype=torch.bool),
                "normals2": t(normals[i2]), "offset": t(offset), "index": index}

    def __repr__(self) -> str:
        return f"HPLFlowNet({self.variant}, {len(self)} pairs, npoints={self.npoints}, seed={self.seed})"

