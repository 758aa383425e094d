r"""Depth-frame folders: the input of `python -m fast.reconstruct` (README, "Depth-frame folders").

Two layouts are read, found automatically:

* **folder** (what `fast.data.sequences` writes; DeepDeform's layout)::

      DATA/depth/NNNNNN.png    16-bit depth in millimetres, 0 = no measurement   (required)
      DATA/mask/NNNNNN.png     object mask, 8 or 16 bit, nonzero = object         (optional)
      DATA/color/NNNNNN.jpg|png colour image                                      (optional)
      DATA/flow/NNNNNN.npz     ``flow`` (H, W, 3) metres, live -> canonical        (optional; the oracle)
      DATA/<intrinsics file>   see below                                          (required)
      DATA/gt_mesh.ply         canonical ground-truth surface, metres             (optional)

* **KillingFusion** (the Snoopy/Duck release): ``<name>_depth_NNNNNN.png``,
  ``<name>_omask_NNNNNN.png`` and ``<name>_calib.txt`` side by side in one folder.
* **7-Scenes** (Microsoft's release): ``frame-NNNNNN.depth.png``, and where
  present ``frame-NNNNNN.color.png|jpg`` and ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world, `DepthFrames.pose`),
  with ``camera-intrinsics.txt``, side by side in one folder. Depth 65535 means no measurement.
* **TUM RGB-D** (a ``rgbd_dataset_freiburg*`` folder): ``depth.txt`` lists ``timestamp depth/<timestamp>.png``
  (``#`` comments); frame ``i`` is its ``i``-th entry. Depth is 5000 per metre (TUM's scale). The
  intrinsics are a file as below where the folder has one, else TUM's published calibration of the
  camera the folder name says (``freiburg1``, ``2`` or ``3``), else TUM's default (525, 525, 319.5,
  239.5) with a warning.

Frame ids are the numbers in the file names (``NNNNNN``; any number of digits), not positions: gaps
are allowed (DeepDeform's sample holds frames 300 and 600). The intrinsics file is the first of
``calib.txt``, ``*_calib.txt``, ``intrinsics.txt``, ``camera-intrinsics.txt`` and may be

* InfiniTAM's calibration (KillingFusion): lines ``width height``, ``fx fy``, ``cx cy`` for the
  colour camera, then the same three for the depth camera (the depth block is used when present);
* a 3x3 or 4x4 matrix whose top-left 3x3 is K (DeepDeform's ``intrinsics.txt``, 7-Scenes').

Every depth image must be 16-bit and have the calibration's size, each mask (if the layout has
masks) and flow file its depth frame's size; a missing or mismatched frame is a `ValueError` that
names the file. Depth is converted to metres (``value / depth_scale``: 1000 per metre by default,
5000 for TUM RGB-D; ``depth_scale`` to change, ``--depth-scale`` on the command line).
"""
from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from .._files import reading
from . import io

INTRINSICS_FILES = ("calib.txt", "*_calib.txt", "intrinsics.txt", "camera-intrinsics.txt")
DEPTH_SCALES = {"tum": 5000.0}          # depth units per metre where a layout's differs from 1000 (mm)
#: TUM RGB-D's published colour-camera calibrations (fx, fy, cx, cy); its depth is registered to colour
TUM_INTRINSICS = {"freiburg1": (517.3, 516.5, 318.6, 255.3), "freiburg2": (520.9, 521.0, 325.1, 249.7),
                  "freiburg3": (535.4, 539.2, 320.1, 247.6), None: (525.0, 525.0, 319.5, 239.5)}
COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
_ID = re.compile(r"(\d+)$")


# ----------------------------------------------------------------------------------------------
# single files


def parse_frame_range(spec: str | None) -> tuple[int | None, int | None, int]:
    """``"a:b"`` or ``"a:b:s"`` (either end may be empty) as `(a, b, step)`: ids a <= id <= b, inclusive."""
    if spec is None:
        return None, None, 1
    parts = spec.split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"frames must be 'a:b' or 'a:b:step' (frame ids, both inclusive), got {spec!r}")
    try:
        a = int(parts[0]) if parts[0] else None
        b = int(parts[1]) if parts[1] else None
        step = int(parts[2]) if len(parts) == 3 and parts[2] else 1
    except ValueError:
        raise ValueError(f"frames must hold integers, got {spec!r}") from None
    if step < 1 or (a is not None and b is not None and b < a) or (a is not None and a < 0):
        raise ValueError(f"frames {spec!r}: need 0 <= a <= b and step >= 1")
    return a, b, step


# ----------------------------------------------------------------------------------------------
# a sequence


def _ids(files, suffixes, what: str) -> dict[int, Path]:
    """`{frame id: file}` of the `files` with one of `suffixes`: the id is the number ending the
    name. A name that ends in no number, or an id held by two files (``51`` and ``000051``), is a
    `ValueError` naming them (which file is frame 51 cannot be guessed)."""
    out = {}
    for f in files:
        if f.suffix.lower() not in suffixes:
            continue
        m = _ID.search(f.stem)
        if m is None:
            raise ValueError(f"{what} file {f} has no frame number at the end of its name (expected e.g. "
                             f"000051{f.suffix}); move it out of the folder")
        i = int(m.group(1))
        if i in out:
            raise ValueError(f"frame id {i} appears twice: {out[i]} and {f.name}")
        out[i] = f
    return out


@dataclass
class DepthFrames:
    """A depth-frame folder, opened and checked (module docstring); frames are read on demand."""
    root: Path
    layout: str                         # "folder", "killingfusion", "7scenes" or "tum"
    K: np.ndarray                       # (3, 3)
    width: int
    height: int
    ids: list[int]                      # the selected frame ids, ascending
    depth_files: dict[int, Path]
    mask_files: dict[int, Path] | None
    color_files: dict[int, Path] | None
    flow_files: dict[int, Path] | None
    gt_mesh_file: Path | None
    depth_scale: float = 1000.0
    intrinsics_file: Path | None = field(default=None)
    pose_files: dict[int, Path] | None = field(default=None)

    @property
    def has_poses(self) -> bool:
        return self.pose_files is not None

    def pose(self, i: int) -> np.ndarray | None:
        """Frame `i`'s 4x4 camera-to-world pose where the layout has one (7-Scenes), else None."""
        if self.pose_files is None or i not in self.pose_files:
            return None
        return io.read_pose(self.pose_files[i])

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def has_masks(self) -> bool:
        return self.mask_files is not None

    @property
    def has_flow(self) -> bool:
        return self.flow_files is not None

    def depth(self, i: int) -> np.ndarray:
        """Frame `i`'s depth, `(H, W)` float64 metres (0 = none)."""
        d = io.read_depth(self._file(self.depth_files, i, "depth"), depth_scale=self.depth_scale)
        self._check_size(d.shape, self.depth_files[i])
        if self.layout == "7scenes":                     # 65535: 7-Scenes' "no measurement"
            d[d >= 65535 / self.depth_scale] = 0.0
        return d

    def mask(self, i: int) -> np.ndarray | None:
        if self.mask_files is None:
            return None
        m = io.read_mask(self._file(self.mask_files, i, "mask"))
        self._check_size(m.shape, self.mask_files[i])
        return m

    def masked_depth(self, i: int) -> np.ndarray:
        """Depth with the pixels outside the object mask set to 0 (the depth itself without a mask)."""
        d = self.depth(i)
        m = self.mask(i)
        return d if m is None else np.where(m, d, 0.0)

    def flow(self, i: int) -> np.ndarray | None:
        """Ground-truth flow live -> canonical of frame `i`, `(H, W, 3)` float64 metres, or None."""
        if self.flow_files is None:
            return None
        path = self._file(self.flow_files, i, "flow")
        # np.load(f) of a file opened here: np.load(path) leaves its file open when the zip is bad
        with reading(path, "flow file"), open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            if "flow" not in z:
                raise ValueError(f"flow file {path} has no array 'flow' (has {sorted(z.files)})")
            f = np.asarray(z["flow"], dtype=np.float64)
        if f.shape != (self.height, self.width, 3):
            raise ValueError(f"flow file {path} has shape {f.shape}, need {(self.height, self.width, 3)}")
        if not np.all(np.isfinite(f)):
            raise ValueError(f"flow file {path} holds NaN or inf")
        return f

    def color(self, i: int) -> np.ndarray | None:
        if self.color_files is None or i not in self.color_files:
            return None
        with reading(self.color_files[i], "colour file"), Image.open(self.color_files[i]) as im:
            return np.array(im.convert("RGB"))

    def gt_mesh(self) -> tuple[np.ndarray, np.ndarray] | None:
        """`(verts, faces)` of the canonical ground truth, or None."""
        if self.gt_mesh_file is None:
            return None
        import trimesh

        with reading(self.gt_mesh_file, "ground-truth mesh"):
            mesh = trimesh.load(self.gt_mesh_file, force="mesh", process=False)
            verts, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
        if len(faces) == 0:
            raise ValueError(f"ground-truth mesh {self.gt_mesh_file} has no faces (truncated or empty?)")
        if not np.all(np.isfinite(verts)) or faces.min() < 0 or faces.max() >= len(verts):
            raise ValueError(f"ground-truth mesh {self.gt_mesh_file} holds non-finite vertices or faces "
                             f"indexing no vertex (truncated?)")
        return verts, faces

    def _file(self, files, i, what) -> Path:
        if i not in files:
            raise ValueError(f"{self.root}: frame {i} has no {what} file")
        return files[i]

    def _check_size(self, shape, path) -> None:
        if tuple(shape[:2]) != (self.height, self.width):
            raise ValueError(f"{path} is {shape[1]}x{shape[0]} but the calibration says {self.width}x{self.height}")


def find_intrinsics(root: Path) -> Path:
    for pattern in INTRINSICS_FILES:
        found = sorted(root.glob(pattern))
        if found:
            return found[0]
    raise ValueError(f"{root} has no intrinsics file (looked for {', '.join(INTRINSICS_FILES)})")


def _tum_depth_list(root: Path) -> dict[int, Path]:
    """TUM RGB-D's ``depth.txt``: frame i (its i-th entry) -> the depth PNG it names."""
    out = {}
    with reading(root / "depth.txt", "TUM depth list") as p:
        lines = p.read_text().splitlines()
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise ValueError(f"{root / 'depth.txt'} line {n}: want 'timestamp filename', got {line!r}")
        out[len(out)] = root / parts[1]
    return out


def tum_intrinsics(root: Path) -> np.ndarray:
    """TUM RGB-D's calibration of the camera ``root``'s name says (module docstring), 3x3."""
    camera = next((c for c in TUM_INTRINSICS if c and c in root.resolve().name), None)
    if camera is None:
        warnings.warn(f"{root}: no intrinsics file and no freiburg1/2/3 in the folder name; using TUM's default "
                      f"calibration {TUM_INTRINSICS[None]}", stacklevel=3)
    fx, fy, cx, cy = TUM_INTRINSICS[camera]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def open_frames(root, frames: str | tuple | None = None, depth_scale: float | None = None) -> DepthFrames:
    """Open and check the depth-frame folder `root`; `frames` selects ids (``"a:b[:step]"``, inclusive);
    `depth_scale` depth units per metre (None: the layout's, 1000 or TUM's 5000)."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"data folder {root} does not exist")
    poses = None
    if (root / "depth.txt").is_file():
        layout = "tum"
        depth = _tum_depth_list(root)
        mask, color, flow = None, None, None
    elif sorted(root.glob("frame-*.depth.png")):
        layout = "7scenes"
        pattern = re.compile(r"frame-(\d+)\.(depth|color|pose)\.(png|jpg|jpeg|txt)$")
        found = {"depth": {}, "color": {}, "pose": {}}
        for f in sorted(root.iterdir()):
            m = pattern.match(f.name)
            if m:
                found[m.group(2)][int(m.group(1))] = f
        depth, mask, flow = found["depth"], None, None
        color = found["color"] or None
        poses = found["pose"] or None
    elif (root / "depth").is_dir():
        layout = "folder"
        depth = _ids(sorted((root / "depth").iterdir()), (".png",), "depth")
        mask = _ids(sorted((root / "mask").iterdir()), (".png",), "mask") if (root / "mask").is_dir() else None
        color = (_ids(sorted((root / "color").iterdir()), COLOR_SUFFIXES, "colour")
                 if (root / "color").is_dir() else None)
        flow = _ids(sorted((root / "flow").iterdir()), (".npz",), "flow") if (root / "flow").is_dir() else None
    else:
        kf = sorted(root.glob("*_depth_*.png"))
        if not kf:
            raise ValueError(f"{root} is no depth-frame folder: it has no depth/ folder (DeepDeform's layout), no "
                             f"KillingFusion '<name>_depth_NNNNNN.png', no 7-Scenes 'frame-NNNNNN.depth.png' "
                             f"and no TUM RGB-D 'depth.txt'")
        layout = "killingfusion"
        prefixes = sorted({f.name.split("_depth_")[0] for f in kf})
        if len(prefixes) > 1:
            raise ValueError(f"{root} holds the depth frames of several KillingFusion sequences "
                             f"({', '.join(prefixes)}); give a folder with one")
        prefix = prefixes[0]
        depth = _ids(kf, (".png",), "depth")  # the same rules as depth/: a number ends each name, once
        masks = sorted(root.glob(f"{prefix}_omask_*.png")) or sorted(root.glob(f"{prefix}_mask_*.png"))
        mask = _ids(masks, (".png",), "mask") if masks else None
        color, flow = None, None
    if not depth:
        raise ValueError(f"{root}: no depth frames found")
    a, b, step = frames if isinstance(frames, tuple) else parse_frame_range(frames)
    ids = [i for i in sorted(depth) if (a is None or i >= a) and (b is None or i <= b)][::step]
    if not ids:
        raise ValueError(f"{root}: no depth frame has an id in {frames!r} (ids {min(depth)}..{max(depth)})")
    for name, files in (("mask", mask), ("flow", flow)):
        if files is not None:
            missing = [i for i in ids if i not in files]
            if missing:
                raise ValueError(f"{root}: the layout has {name} files but frames {missing[:5]} have none; "
                                 f"every depth frame needs one (or remove the {name} folder)")
    if poses is not None and any(i not in poses for i in ids):
        raise ValueError(f"{root}: frames {[i for i in ids if i not in poses][:5]} have no pose file")
    if layout == "tum" and not any(sorted(root.glob(p)) for p in INTRINSICS_FILES):
        calib, K, size = None, tum_intrinsics(root), None
    else:
        calib = find_intrinsics(root)
        K, size = io.read_calibration(calib)  # the size where the file states it (InfiniTAM's depth block)
    with reading(depth[ids[0]], "depth file"), Image.open(depth[ids[0]]) as im:
        w, h = im.size
    if size is not None and size != (w, h):
        raise ValueError(f"{depth[ids[0]]} is {w}x{h} but {calib.name} says {size[0]}x{size[1]}")
    gt = root / "gt_mesh.ply"
    return DepthFrames(root=root, layout=layout, K=K, width=w, height=h, ids=ids, depth_files=depth,
                       mask_files=mask, color_files=color, flow_files=flow,
                       gt_mesh_file=gt if gt.is_file() else None,
                       depth_scale=float(DEPTH_SCALES.get(layout, 1000.0) if depth_scale is None else depth_scale),
                       intrinsics_file=calib, pose_files=poses)
