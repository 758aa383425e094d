"""Depth-frame I/O: 16-bit PNG depth in millimetres, masks, camera intrinsics and pose files.

Readers return NumPy arrays (I/O is not computation; wrap them with `torch.from_numpy`). Depth comes
out in metres as float64 with 0 for "no measurement", the convention every function here expects.
PNGs are decoded with pypng, which keeps all 16 bits of every channel.
"""
from __future__ import annotations

import numpy as np
import png
import torch
from PIL import Image

from .._checks import as_positive
from .._files import FileError, reading, write_atomic
from ..camera import check_depth, check_intrinsics, check_pose


def read_png(path, what: str = "PNG file", bitdepth: int | None = None) -> np.ndarray:
    """Every pixel of a PNG, all bits kept (pypng; Pillow cuts 16-bit RGB to 8 bits): `(H, W)` or
    `(H, W, planes)`, uint16 above 8 bits a channel, else uint8. A missing, truncated or foreign file
    is a `fast._files.FileError` naming it as `what`; so is one of another `bitdepth` when given."""
    with reading(path, what), open(path, "rb") as f:   # pypng's Reader(filename=) never closes its file
        width, height, rows, info = png.Reader(file=f).asDirect()
        planes = info["planes"]
        dtype = np.uint16 if info["bitdepth"] > 8 else np.uint8
        image = np.vstack([np.asarray(row, dtype=dtype) for row in rows]).reshape(height, width, planes)
    if bitdepth is not None and info["bitdepth"] != bitdepth:
        raise FileError(path, f"{path}: expected a {bitdepth}-bit PNG, got bit depth {info['bitdepth']}")
    return image[..., 0] if planes == 1 else image


def read_depth(path, depth_scale=1000.0, invalid=(65535,), max_depth=None) -> np.ndarray:
    """A 16-bit depth PNG as `(H, W)` float64 metres: raw / `depth_scale`; 0 and `invalid` raw values
    (65535 marks missing depth in 7-Scenes) become 0, and so do depths beyond `max_depth` metres.
    `depth_scale` (raw units per metre) and `max_depth` must be finite and > 0."""
    depth_scale = as_positive(depth_scale, "depth_scale")
    if max_depth is not None:
        max_depth = as_positive(max_depth, "max_depth")
    raw = read_png(path, "depth file")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ValueError(f"depth file {path} is not a single-channel 16-bit PNG (dtype {raw.dtype}, shape {raw.shape})")
    depth = raw.astype(np.float64) / depth_scale
    depth[np.isin(raw, np.asarray(invalid, dtype=np.int64))] = 0.0
    if max_depth is not None:
        depth[depth > max_depth] = 0.0
    return depth


def write_depth(path, depth, depth_scale=1000.0) -> None:
    """Write `(H, W)` metres as a 16-bit PNG of round(depth * depth_scale), atomically. A depth the
    16 bits cannot hold is an error: beyond 65535 / depth_scale, or > 0 but rounding to 0 (below
    half a raw unit, 0.5 mm at the default scale), which would read back as "no measurement"."""
    depth_scale = as_positive(depth_scale, "depth_scale")
    depth = check_depth(torch.as_tensor(np.asarray(depth, dtype=np.float64))).numpy()
    raw = np.round(depth * depth_scale)
    if raw.max() > 65535:
        raise ValueError(f"depth up to {depth.max():.4g} m does not fit 16 bits at depth_scale {depth_scale}")
    lost = (depth > 0) & (raw == 0)
    if lost.any():
        r, c = (int(i) for i in np.argwhere(lost)[0])
        raise ValueError(f"depth {depth[r, c]:.4g} m at pixel ({r}, {c}) is below the 16-bit resolution of "
                         f"{1 / depth_scale:.4g} m at depth_scale {depth_scale} (it would be stored as 0, "
                         f"no measurement)")
    height, width = raw.shape
    write_atomic(path, lambda f: png.Writer(width, height, greyscale=True, bitdepth=16).write(
        f, raw.astype(np.uint16).tolist()))


def read_mask(path) -> np.ndarray:
    """A mask PNG (e.g. 0 / 255) as an `(H, W)` bool array, True where the first channel is nonzero."""
    image = read_png(path, "mask file")
    return (image if image.ndim == 2 else image[..., 0]) > 0


def write_mask(path, mask) -> None:
    """Write an `(H, W)` bool mask as an 8-bit PNG, 255 = object, atomically."""
    m = np.asarray(mask)
    if m.dtype != bool or m.ndim != 2:
        raise ValueError(f"mask must be an (H, W) bool array, got dtype {m.dtype}, shape {m.shape}")
    write_atomic(path, lambda f: Image.fromarray(m.astype(np.uint8) * 255).save(f, format="PNG"))


def read_intrinsics(path) -> np.ndarray:
    """The 3x3 `K` from an intrinsics file, recognised by its numbers:

    - a 3x3 matrix (7-Scenes `camera-intrinsics.txt`) or a 4x4 one whose top-left is K (DeepDeform);
    - InfiniTAM's calibration (`snoopy_calib.txt`): blocks of "width height", "fx fy", "cx cy" for the
      colour then the depth camera; the depth camera's block is used.
    """
    return read_calibration(path)[0]


def read_calibration(path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """`(K, (width, height) or None)`: `read_intrinsics`'s K and the image size of the same camera
    where the file states one (an InfiniTAM calibration's "width height" line; a matrix has none)."""
    with reading(path, "intrinsics file") as p:
        lines = [line.split() for line in p.read_text().splitlines() if line.strip()]
    try:
        rows = [[float(x) for x in line] for line in lines]
    except ValueError:
        raise ValueError(f"path {path}: not a 3x3 / 4x4 matrix or an InfiniTAM calibration file") from None
    size = None
    if len(rows) in (3, 4) and all(len(r) == len(rows) for r in rows):
        K = np.asarray(rows)[:3, :3]
    elif len(rows) >= 3 and all(len(r) == 2 for r in rows[:3]):
        block = rows[3:6] if len(rows) >= 6 and all(len(r) == 2 for r in rows[3:6]) else rows[:3]
        (w, h), (fx, fy), (cx, cy) = block
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        size = (int(w), int(h))
    else:
        raise ValueError(f"path {path}: not a 3x3 / 4x4 matrix or an InfiniTAM calibration file")
    return check_intrinsics(torch.from_numpy(K), name=f"intrinsics in {path}").numpy(), size


def read_pose(path) -> np.ndarray:
    """A 4x4 camera-to-world pose from a text file (7-Scenes `frame-*.pose.txt`), validated as rigid."""
    with reading(path, "pose file"):
        T = np.loadtxt(str(path), dtype=np.float64)
    return check_pose(torch.from_numpy(np.atleast_2d(T)), name=f"pose in {path}").numpy()
