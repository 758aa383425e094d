"""Scene-flow data sets in FlowNet3D's processed formats, with frame-2 normals for the point-to-plane loss.

Two on-disk formats, one `.npz` per frame pair (what users of FlowNet3D have on disk):

* **FlyingThings3D** (FlowNet3D's ``data_processed_maxcut_35_20k_2k_8192``): ``points1``, ``points2``,
  ``color1``, ``color2``, ``flow`` (each ``(8192, 3)`` float) and ``valid_mask1`` (``(8192,)`` bool,
  True = the point is inside frame 2's view and not occluded there). Each frame is in its own camera's
  coordinates (x right, y up, z forward = depth, metres), so camera motion shows up as flow of the
  static background; frame 2 is sampled independently of frame 1 (no point-to-point correspondence).
* **KITTI** (FlowNet3D's ``kitti_rm_ground``): ``pos1``, ``pos2``, ``gt`` (``(N_i, 3)``), ground removed,
  no colours, every point valid. `fast.data.prepare_kitti` writes this format from the KITTI raw data.

What a sample is (`FlyingThings3D.__getitem__`, `KITTI.__getitem__`), a dict of tensors:

===========  ==============  ======================================================================
key          shape, dtype    meaning
===========  ==============  ======================================================================
``pc1``      (N, 3) float32  frame-1 points, centred on their mean (FlowNet3D's ``pc1 - mean(pc1)``)
``pc2``      (N, 3) float32  frame-2 points, shifted by the same offset
``feat1``    (N, 3) float32  frame-1 colours in [0, 1] times `color_scale` (KITTI: zeros)
``feat2``    (N, 3) float32  frame-2 colours, likewise
``flow``     (N, 3) float32  ground-truth flow of each frame-1 point (not shifted: it is a difference)
``mask``     (N,) bool       ``valid_mask1`` (KITTI: all True)
``normals2`` (N, 3) float32  unit normals of the sampled frame-2 points, facing frame 2's camera
``offset``   (3,) float32    the subtracted mean: ``pc + offset`` is back in camera coordinates
``index``    int             the sample's index in the data set
===========  ==============  ======================================================================

Decisions (where FlowNet3D's code is ambiguous or buggy):

* **Colours.** The processed FT3D colours are already in [0, 1] (the preprocessing divides by 255),
  but FlowNet3D's loader divides them by 255 *again*, so its ``rgb`` model sees colours in
  [0, 0.004]: practically an ``xyz`` model with tiny extra inputs. Here the stored [0, 1] values are
  used as they are (``color_scale=1.0``); pass ``color_scale=1/255`` to feed a network exactly what
  FlowNet3D's was trained on (e.g. converted TF weights).
* **Sampling.** As FlowNet3D: `npoints` of the points of each frame, without replacement and
  independently per frame. Training (``train=True``): a fresh random subset per epoch, drawn from
  ``numpy.random.default_rng((seed, epoch, index))``, so a run is reproducible and resumable, and the
  same in every DataLoader worker; the trainer calls `set_epoch` at the start of each epoch (as with
  `torch.utils.data.DistributedSampler`). Testing: FlowNet3D's fixed first `npoints` points (the
  processed files store the points in random pixel order, so this is a fixed random subset).
  KITTI: a fixed random subset per ``(seed, index)`` (FlowNet3D draws a new one at every call, which
  makes its evaluation irreproducible).
* **Centring.** Both clouds minus the mean of the *sampled* frame-1 points, as FlowNet3D's training
  and evaluation scripts do; the mean is returned as ``offset``.
* **Normals** (FlowNet3D++: "we pre-compute per-point surface normals"; used only by the loss, never
  as an input feature): `fast.estimate_normals`'s PCA over ``normals_k`` nearest neighbours (found
  with a k-d tree, `full_cloud_normals`) on the *full* frame-2 cloud of the file, in camera coordinates
  before centring, each normal flipped to
  face the camera at the origin; then gathered at the sampled indices. Estimating on the full cloud
  (8192 points) rather than on the 2048 sampled ones gives the normals of the surface, not of a
  sparser sampling that changes every epoch. They are computed once per file and cached on disk as
  ``<cache_dir>/<blake2b of the file's bytes>-k<k>.npy`` (default cache_dir:
  ``$XDG_CACHE_HOME/flownet3dpp/normals``, i.e. ``~/.cache/flownet3dpp/normals``): the key is the file
  *content*, so a changed file never reuses stale normals and copies of a file share one entry.
* **Bad files** (`load_pair`): a missing key, a wrong shape or dtype, a truncated or otherwise
  unreadable file, fewer points than asked for, or no usable point (``valid_mask1`` all False: no
  ground truth to train or evaluate on) raises ``ValueError`` naming the file. Non-finite
  rows (FlowNet3D's FT3D data hold one sample with NaNs) are dropped with a `UserWarning` naming the
  file and how many rows went, if they are at most `max_bad_fraction` (default 1 %) of a frame;
  more than that is a ``ValueError`` (the file is broken, not noisy). ``check_files=True`` loads
  every file at construction and leaves out, with one warning listing them, those that fail.

``python -m fast.data ROOT`` validates every file under ROOT and precomputes the normals cache (about
20 ms a FlyingThings3D file), listing the bad files; exit status 1 if there are any.
"""
from __future__ import annotations

import hashlib
import io
import os
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch.utils.data import Dataset

from .._checks import as_int, as_positive
from .._cli import ArgumentParser
from .._files import WriteError, write_atomic

FT3D_KEYS = ("points1", "points2", "color1", "color2", "flow", "valid_mask1")
KITTI_KEYS = ("pos1", "pos2", "gt")


# ----------------------------------------------------------------------------------------------
# One file


def load_pair(path, npoints: int | None = None, max_bad_fraction: float = 0.01) -> dict:
    """Read one frame pair of either processed format into NumPy, validated.

    The format is detected by the keys (FT3D: ``points1 ...``; KITTI: ``pos1, pos2, gt``). Returns a
    dict with ``format`` ("ft3d" or "kitti"), ``pc1`` (N1, 3), ``pc2`` (N2, 3), ``feat1`` (N1, 3),
    ``feat2`` (N2, 3), ``flow`` (N1, 3) as float64, ``mask`` (N1,) bool, and ``sha`` (the hex blake2b
    digest of the file's bytes, the normals cache key). KITTI's features are zeros and its mask all
    True. Raises ``ValueError`` naming the file for an unreadable file, a missing key, a wrong shape
    or dtype, too many non-finite rows, fewer than `npoints` points in a frame, or no valid point.
    """
    path = Path(path)
    if npoints is not None:
        npoints = as_int(npoints, "npoints", low=1)
    max_bad_fraction = as_positive(max_bad_fraction, "max_bad_fraction", allow_zero=True)
    raw, arrays = _read_npz(path)
    fmt, (pc1, pc2, feat1, feat2, flow), mask = _pair_arrays(path, arrays)
    pc1, pc2, feat1, feat2, flow, mask = _drop_non_finite(path, max_bad_fraction, pc1, pc2, feat1, feat2, flow, mask)
    for n, frame in ((pc1.shape[0], 1), (pc2.shape[0], 2)):
        if n == 0 or (npoints is not None and n < npoints):
            raise ValueError(f"{path}: frame {frame} has {n} valid points, fewer than npoints={npoints or 1}")
    if not mask.any():  # no ground truth anywhere: every loss and metric of the pair is undefined
        raise ValueError(f"{path}: no usable point: valid_mask1 marks none of frame 1's {mask.size} points valid")
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    return {
        "format": fmt, "pc1": f64(pc1), "pc2": f64(pc2), "feat1": f64(feat1), "feat2": f64(feat2),
        "flow": f64(flow), "mask": np.ascontiguousarray(mask), "sha": hashlib.blake2b(raw, digest_size=20).hexdigest(),
    }


def _read_npz(path: Path) -> tuple[bytes, dict[str, np.ndarray]]:
    """The file's bytes and every array in it, decompressed (so corruption shows here), or a `ValueError`."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the file ({exc})") from None
    try:
        npz = np.load(io.BytesIO(raw), allow_pickle=False)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({type(exc).__name__}: {exc})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an .npz archive (a single .npy array?)")
    try:
        with npz:
            return raw, {key: npz[key] for key in npz.files}
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, KeyError) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({type(exc).__name__}: {exc})") from None


def _pair_arrays(path: Path, arrays: dict) -> tuple[str, tuple, np.ndarray]:
    """`(format, (pc1, pc2, feat1, feat2, flow), mask)` of a file's arrays, the format told by its keys,
    every shape and dtype checked (KITTI: zero features, every point valid)."""
    if all(k in arrays for k in FT3D_KEYS):
        fmt = "ft3d"
        pc1, pc2, flow = arrays["points1"], arrays["points2"], arrays["flow"]
        feat1, feat2, mask = arrays["color1"], arrays["color2"], arrays["valid_mask1"]
    elif all(k in arrays for k in KITTI_KEYS):
        fmt = "kitti"
        pc1, pc2, flow = arrays["pos1"], arrays["pos2"], arrays["gt"]
        feat1, feat2 = np.zeros_like(pc1, dtype=np.float64), np.zeros_like(pc2, dtype=np.float64)
        mask = np.ones(pc1.shape[:1], dtype=bool)
    else:
        have = sorted(arrays)
        miss_ft3d = [k for k in FT3D_KEYS if k not in arrays]
        miss_kitti = [k for k in KITTI_KEYS if k not in arrays]
        raise ValueError(
            f"{path}: neither FlyingThings3D format (missing {miss_ft3d}) nor KITTI format "
            f"(missing {miss_kitti}); the file has keys {have}"
        )
    names = {"ft3d": ("points1", "points2", "color1", "color2", "flow", "valid_mask1"),
             "kitti": ("pos1", "pos2", "-", "-", "gt", "-")}[fmt]
    for arr, name in zip((pc1, pc2, feat1, feat2, flow), names):
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"{path}: {name} must have shape (N, 3), got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{path}: {name} must be floating point, got dtype {arr.dtype}")
    if mask.ndim != 1:
        raise ValueError(f"{path}: valid_mask1 must have shape (N,), got {mask.shape}")
    if mask.dtype != bool:
        if not (np.issubdtype(mask.dtype, np.integer) and np.isin(mask, (0, 1)).all()):
            raise ValueError(f"{path}: valid_mask1 must be bool (or 0/1), got dtype {mask.dtype}")
        mask = mask.astype(bool)
    for arr, name in ((feat1, names[2]), (flow, names[4]), (mask, names[5])):
        if arr.shape[0] != pc1.shape[0]:
            raise ValueError(f"{path}: {name} has {arr.shape[0]} rows but {names[0]} has {pc1.shape[0]}")
    if feat2.shape[0] != pc2.shape[0]:
        raise ValueError(f"{path}: {names[3]} has {feat2.shape[0]} rows but {names[1]} has {pc2.shape[0]}")
    return fmt, (pc1, pc2, feat1, feat2, flow), mask


def _drop_non_finite(path: Path, max_bad_fraction: float, pc1, pc2, feat1, feat2, flow, mask):
    """The arrays without their non-finite rows: a few dropped with a warning, more than
    `max_bad_fraction` of a frame a `ValueError` (the file is broken, not noisy)."""
    keep1 = np.isfinite(pc1).all(1) & np.isfinite(feat1).all(1) & np.isfinite(flow).all(1)
    keep2 = np.isfinite(pc2).all(1) & np.isfinite(feat2).all(1)
    for keep, frame in ((keep1, 1), (keep2, 2)):
        bad = int((~keep).sum())
        if bad == 0:
            continue
        if bad > max_bad_fraction * keep.size:
            raise ValueError(
                f"{path}: {bad} of {keep.size} rows of frame {frame} are non-finite (NaN or inf), more than "
                f"max_bad_fraction={max_bad_fraction:g}; the file is broken (leave it out, e.g. check_files=True)"
            )
        warnings.warn(f"{path}: dropped {bad} non-finite row(s) of frame {frame} out of {keep.size}", stacklevel=3)
    if not keep1.all():
        pc1, feat1, flow, mask = pc1[keep1], feat1[keep1], flow[keep1], mask[keep1]
    if not keep2.all():
        pc2, feat2 = pc2[keep2], feat2[keep2]
    return pc1, pc2, feat1, feat2, flow, mask


# ----------------------------------------------------------------------------------------------
# Normals cache


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/flownet3dpp`` (``~/.cache/flownet3dpp`` when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "flownet3dpp"


def full_cloud_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    r"""`fast.estimate_normals`'s estimator in NumPy float64 with SciPy's k-d tree, for whole files.

    For each point, its `k` nearest neighbours (the point included) with mean :math:`\bar p`; the
    normal is the eigenvector of the smallest eigenvalue of
    :math:`\sum_j (p_j - \bar p)(p_j - \bar p)^\top`, flipped to face the camera at the origin. The
    same estimator as `fast.estimate_normals` (the tests check they agree); this one runs once per
    file, outside any training graph, on the full frame-2 cloud (8192 FlyingThings3D points, 40-90k
    for KITTI) while a DataLoader worker reads the file, with no torch in the way.
    Returns (N, 3) float32 unit vectors.
    """
    k = min(k, points.shape[0])
    _, idx = cKDTree(points).query(points, k)                        # (N, k) ascending distance
    nbrs = points[idx.reshape(points.shape[0], k)]                   # (N, k, 3)
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)                # (N, k, 3)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))  # ascending eigenvalues
    normals = vecs[:, :, 0]                                          # (N, 3) unit, smallest eigenvalue
    normals[np.einsum("ni,ni->n", normals, -points) < 0] *= -1.0     # face the camera at the origin
    return normals.astype(np.float32)


def cached_normals(points: np.ndarray, key: str, k: int, cache_dir) -> np.ndarray:
    """`full_cloud_normals(points, k)` from `cache_dir`, or computed and stored there.

    `key` identifies the cloud (the file's content hash). The cache file is written atomically
    (temporary file + rename), so concurrent DataLoader workers never read a partial entry. A cache
    entry of the wrong shape or with non-unit rows is recomputed, not trusted.
    """
    cache_dir = Path(cache_dir)
    entry = cache_dir / f"{key}-k{k}.npy"
    if entry.exists():
        try:
            normals = np.load(entry, allow_pickle=False)
            if normals.shape == points.shape and np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3):
                return normals
        except (OSError, ValueError, EOFError):
            pass  # unreadable entry: recompute and overwrite
    normals = full_cloud_normals(points, k)
    cache_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(entry, lambda f: np.save(f, normals))
    return normals


# ----------------------------------------------------------------------------------------------
# Data sets


def _list_files(root, split: str | None) -> list[Path]:
    """The `.npz` files of `root` (a folder or a list of files), sorted, for `split` (see FlyingThings3D)."""
    if isinstance(root, (str, os.PathLike)):
        root = Path(root)
        if not root.is_dir():
            raise ValueError(f"root: {root} is not a folder (pass a folder or a list of .npz files)")
        files = sorted(root.glob("*.npz"))
        if split is not None and split != "all":
            if (root / split).is_dir():  # out_dir/train, out_dir/test (fast.data.synthetic's layout)
                files = sorted((root / split).glob("*.npz"))
            elif any(f.name.upper().startswith(("TRAIN", "TEST")) for f in files):  # FlowNet3D's TRAIN_*/TEST_*
                files = [f for f in files if f.name.upper().startswith(split.upper())]
    else:
        files = [Path(f) for f in root]
    if not files:
        raise ValueError(f"root: no .npz files in {root}" + (f" for split {split!r}" if split else ""))
    return files


class _PairDataset(Dataset):
    """Shared machinery: file list, validation, sampling, centring, normals."""

    fmt: str

    def __init__(self, root, npoints, seed, normals_k, cache_dir, color_scale, check_files, split):
        self.npoints = as_int(npoints, "npoints", low=1)
        self.seed = as_int(seed, "seed", low=0)
        self.normals_k = as_int(normals_k, "normals_k", low=3)
        self.color_scale = as_positive(color_scale, "color_scale", allow_zero=True)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir() / "normals"
        self.files = _list_files(root, split)
        self.epoch = 0
        if check_files:
            good, bad = [], []
            for f in self.files:
                try:
                    self._load(f)
                    good.append(f)
                except ValueError as exc:
                    bad.append(str(exc))
            if bad:
                warnings.warn(f"left out {len(bad)} bad file(s):\n  " + "\n  ".join(bad), stacklevel=3)
            if not good:
                raise ValueError(f"root: every file of {root} failed validation")
            self.files = good

    def check(self) -> None:
        """Read every file once (as `__getitem__` will): the first bad one is a `ValueError` naming
        it and counting the others, so a broken file is found before training, not when first drawn."""
        bad = []
        for f in self.files:
            try:
                self._load(f)
            except ValueError as exc:
                bad.append(str(exc))
        if bad:
            more = f" (and {len(bad) - 1} more bad file(s))" if len(bad) > 1 else ""
            raise ValueError(bad[0] + more)

    def _min_points(self) -> int:
        """The fewest points a frame may have (each subclass's sampling draws `npoints` from it)."""
        return self.npoints

    def _load(self, path) -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("always")  # name every bad file, not only the first one
            data = load_pair(path, npoints=self._min_points())
        if data["format"] != self.fmt:
            raise ValueError(f"{path}: a {data['format']} file in a {type(self).__name__} data set")
        return data

    def set_epoch(self, epoch: int) -> None:
        """Draw training subsets for `epoch` (call at the start of every epoch)."""
        self.epoch = as_int(epoch, "epoch", low=0)

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> dict:
        index = as_int(index, "index", low=-len(self), high=len(self) - 1) % len(self)
        path = self.files[index]
        d = self._load(path)
        normals = cached_normals(d["pc2"], d["sha"], self.normals_k, self.cache_dir)  # (N2, 3), full cloud
        i1, i2 = self._indices(index, d["pc1"].shape[0], d["pc2"].shape[0])
        pc1, pc2 = d["pc1"][i1], d["pc2"][i2]                                         # (N, 3) each
        offset = pc1.mean(axis=0)                                                     # (3,)
        pc1, pc2, flow, normals2 = self._augment(index, pc1 - offset, pc2 - offset, d["flow"][i1], normals[i2])
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))    # noqa: E731
        return {
            "pc1": t(pc1), "pc2": t(pc2),
            "feat1": t(d["feat1"][i1] * self.color_scale), "feat2": t(d["feat2"][i2] * self.color_scale),
            "flow": t(flow), "mask": torch.from_numpy(d["mask"][i1].copy()),
            "normals2": t(normals2), "offset": t(offset), "index": index,
        }

    def _augment(self, index, pc1, pc2, flow, normals2):
        """Training augmentation, as scene-flow training scripts do: one rotation about the vertical
        (y) axis through frame 1's centroid by an angle uniform in +-`augment_rotation` degrees, then
        one scale factor log-uniform in [1 / (1 + a), 1 + a], `a` = `augment_scale`, on both frames
        and the flow (normals rotate, do not scale), then frame 2 alone shifted by a vector uniform in
        ``[-s, s]^3``, `s` = `augment_shift2`, which the flow gains too (HPLFlowNet's training
        augmentation: 10 degrees, 0.95-1.05, a 0.3 m shift of frame 2). Drawn from ``(seed, epoch,
        index)`` on a stream of its own, so the points drawn are the same with and without it.
        Identity when all three are 0."""
        rot, a = getattr(self, "augment_rotation", 0.0), getattr(self, "augment_scale", 0.0)
        shift = getattr(self, "augment_shift2", 0.0)
        if not (rot or a or shift):
            return pc1, pc2, flow, normals2
        rng = np.random.default_rng((self.seed, self.epoch, index, 1))
        theta = np.radians(rng.uniform(-rot, rot))
        c, s = np.cos(theta), np.sin(theta)
        r = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])                   # about y
        k = float(np.exp(rng.uniform(-np.log1p(a), np.log1p(a))))
        d = rng.uniform(-shift, shift, 3)                                              # frame 2's shift
        return (pc1 @ r.T) * k, (pc2 @ r.T) * k + d, (flow @ r.T) * k + d, normals2 @ r.T

    def __repr__(self) -> str:
        return f"{type(self).__name__}({len(self)} files, npoints={self.npoints}, seed={self.seed})"


class FlyingThings3D(_PairDataset):
    """FlowNet3D's processed FlyingThings3D `.npz` files (or `fast.data.synthetic`'s) as a torch Dataset.

    root: a folder or a list of `.npz` files. A folder with `train/` and `test/` subfolders
    (`fast.data.synthetic`'s layout) gives the one of `split`; a folder of FlowNet3D's ``TRAIN_*.npz`` and
    ``TEST_*.npz`` the files with that prefix; any other folder all its `.npz` files. `split` defaults
    to "train" when `train` else "test" ("all" takes every file of the folder itself).
    npoints: points per frame (2048 in FlowNet3D). train: random subsets per epoch (see `set_epoch`),
    else the fixed first `npoints`. normals_k: neighbours for the frame-2 normals. cache_dir: where
    the normals are cached. color_scale: factor on the stored [0, 1] colours (1/255 = FlowNet3D's
    loader). check_files: validate every file now and leave out the bad ones. augment_rotation
    (degrees), augment_scale, augment_shift2 (metres): training augmentation (`_augment`), none by
    default, as FlowNet3D. Samples: module docs.
    """

    fmt = "ft3d"

    def __init__(self, root, npoints: int = 2048, train: bool = True, seed: int = 0, normals_k: int = 16,
                 cache_dir=None, color_scale: float = 1.0, check_files: bool = False, split: str | None = None,
                 augment_rotation: float = 0.0, augment_scale: float = 0.0, augment_shift2: float = 0.0):
        if split not in (None, "train", "test", "all"):
            raise ValueError(f"split must be 'train', 'test', 'all' or None, got {split!r}")
        self.train = bool(train)
        self.augment_rotation = as_positive(augment_rotation, "augment_rotation", allow_zero=True)
        self.augment_scale = as_positive(augment_scale, "augment_scale", allow_zero=True)
        self.augment_shift2 = as_positive(augment_shift2, "augment_shift2", allow_zero=True)
        if (self.augment_rotation or self.augment_scale or self.augment_shift2) and not self.train:
            raise ValueError("augment_rotation / augment_scale / augment_shift2: augmentation is for training "
                             "sets (train=True)")
        super().__init__(root, npoints, seed, normals_k, cache_dir, color_scale, check_files,
                         split or ("train" if self.train else "test"))

    def _indices(self, index, n1, n2):
        if not self.train:
            return np.arange(self.npoints), np.arange(self.npoints)   # FlowNet3D's test subset
        rng = np.random.default_rng((self.seed, self.epoch, index))
        return rng.choice(n1, self.npoints, replace=False), rng.choice(n2, self.npoints, replace=False)


class KITTI(_PairDataset):
    """FlowNet3D's processed KITTI `.npz` files (``pos1``, ``pos2``, ``gt``; `fast.data.prepare_kitti`'s output).

    Features are zeros and every point is valid (FlowNet3D's KITTI evaluation). Each sample is a
    fixed random subset of `npoints` per frame, drawn from ``default_rng((seed, index))``. A file with
    fewer points than `npoints` in a frame is a ``ValueError`` naming it, unless
    ``pad_with_replacement=True``: then, as FlowNet3D's KITTI loader, every point once plus random
    repeats (repeated points weigh more in the metrics: report it when you use it).
    """

    fmt = "kitti"

    def __init__(self, root, npoints: int = 2048, seed: int = 0, normals_k: int = 16, cache_dir=None,
                 pad_with_replacement: bool = False, check_files: bool = False):
        self.pad_with_replacement = bool(pad_with_replacement)
        super().__init__(root, npoints, seed, normals_k, cache_dir, 1.0, check_files, None)

    def _min_points(self):
        return 1 if self.pad_with_replacement else self.npoints

    def _indices(self, index, n1, n2):
        rng = np.random.default_rng((self.seed, index))

        def pick(n):
            if n >= self.npoints:
                return rng.choice(n, self.npoints, replace=False)
            return np.concatenate([np.arange(n), rng.choice(n, self.npoints - n, replace=True)])

        return pick(n1), pick(n2)



def main(argv=None, progress: bool | None = None) -> int:
    """``python -m fast.data ROOT``: validate every `.npz` under ROOT and precompute the normals cache,
    with a tqdm bar on stderr (`progress`: None = when stderr is a terminal, as tqdm decides)."""
    parser = ArgumentParser(
        prog="python -m fast.data",
        description="Check a folder of FlowNet3D .npz files (FlyingThings3D or KITTI) and precompute the frame-2 "
                    "normals the point-to-plane loss needs, so training does not pay for them in its first epoch.")
    parser.add_argument("root", type=Path, help="folder searched recursively for .npz files")
    parser.add_argument("--normals-k", type=int, default=16, help="neighbours per normal (default 16)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="normals cache (default $XDG_CACHE_HOME/flownet3dpp/normals, ~/.cache/flownet3dpp/normals "
                             "where XDG_CACHE_HOME is unset)")
    parser.add_argument("--npoints", type=int, default=None, help="also fail files with fewer points a frame")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    progress = False if args.no_progress else progress
    try:  # the options first: a bad one is the user's mistake, not every file's
        k = as_int(args.normals_k, "--normals-k", low=3)
        if args.npoints is not None:
            as_int(args.npoints, "--npoints", low=1)
        if not args.root.is_dir():
            raise ValueError(f"root {args.root} is not a folder")
        if args.cache_dir is not None and args.cache_dir.exists() and not args.cache_dir.is_dir():
            raise ValueError(f"--cache-dir {args.cache_dir} is a file, not a folder")
    except ValueError as exc:
        parser.error(str(exc))
    files = sorted(args.root.rglob("*.npz"))
    if not files:
        parser.error(f"no .npz files under {args.root}")
    cache = args.cache_dir or default_cache_dir() / "normals"
    bad, counts = [], {"ft3d": 0, "kitti": 0}
    from tqdm import tqdm  # FlowNet3D's ~22k files take about an hour: say how far it got

    for f in tqdm(files, desc="check files, cache normals", unit="file", disable=None if progress is None else not progress,
                  dynamic_ncols=True):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("always")
                d = load_pair(f, npoints=args.npoints)
            counts[d["format"]] += 1
        except ValueError as exc:
            bad.append(str(exc))
            continue
        try:
            cached_normals(d["pc2"], d["sha"], k, cache)
        except WriteError as exc:  # the cache, not the file, is at fault
            parser.error(str(exc))
    print(f"{len(files) - len(bad)} good files ({counts['ft3d']} FlyingThings3D, {counts['kitti']} KITTI), "
          f"{len(bad)} bad; normals (k={k}) cached in {cache}")
    for message in bad:
        print(f"  bad: {message}")
    return 1 if bad else 0
