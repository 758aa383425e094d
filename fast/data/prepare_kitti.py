"""KITTI Scene Flow 2015 (raw ground truth) to FlowNet3D's processed KITTI `.npz` (``pos1``, ``pos2``, ``gt``).

``python -m fast.data.prepare_kitti RAW OUT`` reads, for every frame ``XXXXXX`` of ``RAW`` (the ``training/``
folder of the KITTI Scene Flow 2015 download, or a folder laid out like it):

* ``disp_occ_0/XXXXXX_10.png``: frame-1 disparity, uint16 / 256 px, 0 = no ground truth;
* ``disp_occ_1/XXXXXX_10.png``: the disparity *at frame 2* of the surface point seen in each frame-1
  pixel (so it is indexed by frame-1 pixels), same encoding;
* ``flow_occ/XXXXXX_10.png``: optical flow frame 1 -> 2, a 16-bit RGB PNG, ``u, v = (R or G - 2**15) / 64``
  px, B = 1 where valid. Pillow (and imageio through it) silently cuts 16-bit RGB to 8 bits, so the
  PNGs are decoded with pypng, which keeps all 16 bits (`fast.data.io.read_png`);
* ``calib_cam/XXXXXX.txt`` or ``calib_cam_to_cam/XXXXXX.txt``: ``P_rect_02`` (left colour camera:
  focal length `f`, principal point `cx, cy`) and ``P_rect_03``; the stereo baseline is
  ``b = (P_rect_02[0, 3] - P_rect_03[0, 3]) / f`` (0.5327 m for frame 000002);

and writes ``OUT/XXXXXX.npz``. The steps (`scene_flow_from_kitti`), all in the rectified left camera:

1. Pixels with a valid frame-1 disparity, a valid frame-2 disparity and valid flow (all three > 0 /
   flagged) are kept; every other pixel has no ground truth.
2. Frame 1: depth ``z1 = f b / d1``, ``x1 = (u - cx) z1 / f``, ``y1 = (v - cy) z1 / f``.
3. Frame 2, the same surface point: pixel ``(u + flow_u, v + flow_v)`` with disparity ``d2`` from
   ``disp_occ_1``, back-projected likewise. ``gt = p2 - p1``. The camera's own motion is part of it,
   as in FlyingThings3D's processed data.
4. Points with depth ``>= max_depth`` (35 m, FlowNet3D's cut) in either frame are dropped.
5. Axes: KITTI's camera has y pointing *down*; FlowNet3D's FlyingThings3D data has y *up* (its
   preprocessing reads bottom-up PFM rows), and a model trained there expects that. So y is negated:
   x right, y up, z forward, metres. The camera is at about 1.65 m above the road, the road at
   y ~ -1.65.
6. Ground removal (``ground=``):
   ``"height"`` (default): drop points with ``y < -1.4 m`` in both frames, the criterion FlowNet3D
   and its successors (HPLFlowNet, FLOT, PointPWC-Net) use for KITTI, so results compare.
   ``"ransac"``: fit the road plane by RANSAC to the frame-1 points lower than 1 m below the camera
   (plane within 30 degrees of horizontal, inlier band 0.1 m, then a least-squares refit on the
   inliers) and drop points less than ``ground_margin`` (0.3 m) above it or below it: follows a
   sloped road or a pitched camera where a fixed height cuts kerbs or leaves road.
   ``"none"``: keep everything.
7. ``pos2 = pos1 + gt``: KITTI's ground truth has no frame-2 depth at frame-2 pixels (``disp_occ_1``
   is indexed by frame-1 pixels), so the only frame-2 cloud with ground truth behind it is the
   frame-1 points moved by their flow. This is what the later KITTI evaluations use; FlowNet3D never
   published its step. The rows of ``pos2`` correspond to those of ``pos1``; `fast.data.KITTI`
   samples the two frames independently, so a network cannot exploit that.

Arrays are float64 (N, 3); points keep the image's row-major pixel order.

Frames. Every frame with ground truth is converted (KITTI Scene Flow 2015's 200 training frames).
``--mapping FILE`` keeps only the frames with a non-empty line in FILE, the KITTI devkit's
``mapping/train_mapping.txt`` (HPLFlowNet ships the same list as ``KITTI_mapping.txt``): the 142
frames HPLFlowNet and its successors evaluate on. FlowNet3D's 150 cannot be reproduced: it never
published which frames it kept.

Conventions (``--convention``; docs/SPECIFICATION.md, "Deviations from the originals"):

* ``flownet3d`` (default): the steps above, FlowNet3D's ``.npz``. The baseline is each frame's own
  calibration, camera 2's frame, only y negated.
* ``hplflownet``: HPLFlowNet's ``KITTI_processed_occ_final`` layout and point sets, as its
  ``data_preprocess/process_kitti.py`` and ``kitti_utils.py`` compute them: per frame a folder
  ``OUT/XXXXXX/`` with ``pc1.npy`` and ``pc2.npy`` (float32, rows corresponding), the nominal
  baseline 0.54 m, depth ``f 0.54 / (d + 1e-5)``, the full ``P_rect_02`` back-projection (so the
  reference camera's frame: ``x = (u (z + P[2,3]) - (P[0,2] z + P[0,3])) / f``, likewise y), **x and
  y** negated (a rotation of the camera frame by 180 degrees about z, where ours mirrors x), every
  pixel with valid disparities and flow, and neither depth cut nor ground removal: HPLFlowNet's loader
  does those (``z < 35`` in both frames, ground ``y < -1.4`` in both), and so does
  `fast.data.HPLFlowNet` when it reads the folder. ``--max-depth`` and ``--ground`` do not apply.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from .._checks import as_int, as_positive
from .._cli import USER_ERRORS, ArgumentParser
from .._files import output_folder, reading, write_atomic, write_npz
from .io import read_png

MAX_DEPTH = 35.0
GROUND_Y = -1.4                # FlowNet3D's ground threshold (y up, metres)
CALIB_DIRS = ("calib_cam", "calib_cam_to_cam")
CONVENTIONS = ("flownet3d", "hplflownet")
HPL_BASELINE = 0.54            # HPLFlowNet's nominal KITTI stereo baseline (kitti_utils.disp_2_depth), metres


# ----------------------------------------------------------------------------------------------
# Readers


def read_disparity(path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI disparity PNG: (disparity (H, W) float64 pixels, valid (H, W) bool), value / 256, 0 = none."""
    raw = read_png(path, "PNG", bitdepth=16)
    if raw.ndim != 2:
        raise ValueError(f"{path}: a disparity map must be single-channel, got shape {raw.shape}")
    valid = raw > 0
    return raw.astype(np.float64) / 256.0, valid


def read_flow(path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI flow PNG: (flow (H, W, 2) float64 pixels (u, v), valid (H, W) bool); ``(value - 2**15) / 64``."""
    raw = read_png(path, "PNG", bitdepth=16)
    if raw.ndim != 3 or raw.shape[2] != 3:
        raise ValueError(f"{path}: a flow map must be 16-bit RGB, got shape {raw.shape}")
    flow = (raw[..., :2].astype(np.float64) - 2.0 ** 15) / 64.0
    return flow, raw[..., 2] > 0


def read_kitti_calibration(path) -> dict:
    """``P_rect_02`` / ``P_rect_03`` of a KITTI calibration file: ``{"f", "cx", "cy", "baseline"}`` (px, px, px, m)."""
    path = Path(path)
    with reading(path, "calibration file"):
        text = path.read_text()
    mats = {}
    for line in text.splitlines():
        key, _, values = line.partition(":")
        if key.strip() in ("P_rect_02", "P_rect_03"):
            try:
                mats[key.strip()] = np.array(values.split(), dtype=np.float64).reshape(3, 4)
            except ValueError:
                raise ValueError(f"{path}: {key.strip()} must hold 12 numbers, got {values.strip()!r}") from None
    missing = [k for k in ("P_rect_02", "P_rect_03") if k not in mats]
    if missing:
        raise ValueError(f"{path}: missing {missing} (need the rectified projections of cameras 2 and 3)")
    p2, p3 = mats["P_rect_02"], mats["P_rect_03"]
    f = p2[0, 0]
    baseline = (p2[0, 3] - p3[0, 3]) / f
    if not (np.isfinite(f) and f > 0 and np.isfinite(baseline) and baseline > 0):
        raise ValueError(f"{path}: focal length {f} and baseline {baseline} must be positive")
    return {"f": float(f), "cx": float(p2[0, 2]), "cy": float(p2[1, 2]), "baseline": float(baseline),
            "P_rect_02": p2}


# ----------------------------------------------------------------------------------------------
# Geometry


def _back_project(u, v, disp, calib) -> np.ndarray:
    """Pixels (u right, v down) with disparity to points (x right, y UP, z forward), (N, 3)."""
    z = calib["f"] * calib["baseline"] / disp
    return np.stack([(u - calib["cx"]) * z / calib["f"], -(v - calib["cy"]) * z / calib["f"], z], axis=1)


def fit_ground_plane(points: np.ndarray, seed: int = 0, iterations: int = 200, band: float = 0.1,
                     max_tilt_deg: float = 30.0) -> tuple[np.ndarray, float]:
    """RANSAC road plane ``n . x = c`` (unit `n` with ``n_y > 0``, y up) through the points (N, 3).

    Planes tilted more than `max_tilt_deg` from horizontal are rejected; the best one (most points
    within `band`) is refit by least squares to its inliers within `band / 2`, then `band / 4` of the
    refit plane (so the feet of objects standing on the road do not tilt it). Raises ValueError with fewer than
    3 points or no acceptable plane.
    """
    if points.shape[0] < 3:
        raise ValueError(f"points: need at least 3 low points to fit the ground plane, got {points.shape[0]}")
    rng = np.random.default_rng(seed)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = points[rng.choice(points.shape[0], 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm * np.sign(n[1] or 1.0)
        if n[1] < cos_tilt:
            continue
        count = int((np.abs(points @ n - n @ a) < band).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None:
        raise ValueError("points: no plane within the tilt limit; is this a road scene?")
    n, c = best
    for tight in (band / 2, band / 4):   # least-squares refits on ever closer inliers: objects standing on
        inliers = points[np.abs(points @ n - c) < tight]   # the road (their foot is in the band) lose weight
        if inliers.shape[0] < 3:
            break
        centre = inliers.mean(axis=0)
        n = np.linalg.eigh(np.cov((inliers - centre).T))[1][:, 0]  # normal: the smallest eigenvector
        n = n * np.sign(n[1] or 1.0)
        c = float(n @ centre)
    return n, float(c)


def scene_flow_from_kitti(disp1, disp1_valid, disp2, disp2_valid, flow, flow_valid, calib,
                          max_depth: float = MAX_DEPTH, ground: str = "height", ground_y: float = GROUND_Y,
                          ground_margin: float = 0.3, seed: int = 0) -> dict:
    """One KITTI frame's ground truth as FlowNet3D's arrays ``{"pos1", "pos2", "gt"}`` (module docstring).

    disp1, disp2: (H, W) disparities in pixels (disp2 indexed by frame-1 pixels) with their valid
    masks; flow: (H, W, 2) pixels with its mask; calib: `read_kitti_calibration`'s dict.
    """
    max_depth = as_positive(max_depth, "max_depth")
    ground_margin = as_positive(ground_margin, "ground_margin", allow_zero=True)
    if not np.isfinite(ground_y):
        raise ValueError(f"ground_y must be finite, got {ground_y}")
    if ground not in ("height", "ransac", "none"):
        raise ValueError(f"ground must be 'height', 'ransac' or 'none', got {ground!r}")
    disp1, disp2, flow = np.asarray(disp1, np.float64), np.asarray(disp2, np.float64), np.asarray(flow, np.float64)
    h, w = disp1.shape
    for arr, name in ((disp1_valid, "disp1_valid"), (disp2, "disp2"), (disp2_valid, "disp2_valid"),
                      (flow_valid, "flow_valid")):
        if np.shape(arr) != (h, w):
            raise ValueError(f"{name} has shape {np.shape(arr)} but disp1 has {(h, w)}; they must match")
    if flow.shape != (h, w, 2):
        raise ValueError(f"flow must have shape {(h, w, 2)}, got {flow.shape}")
    ok = np.asarray(disp1_valid) & np.asarray(disp2_valid) & np.asarray(flow_valid) & (disp1 > 0) & (disp2 > 0)
    v, u = np.nonzero(ok)                                            # row-major pixel order
    uf, vf = u.astype(np.float64), v.astype(np.float64)
    pos1 = _back_project(uf, vf, disp1[v, u], calib)                 # (N, 3)
    moved = _back_project(uf + flow[v, u, 0], vf + flow[v, u, 1], disp2[v, u], calib)
    keep = (pos1[:, 2] < max_depth) & (moved[:, 2] < max_depth)
    if ground == "height":
        keep &= ~((pos1[:, 1] < ground_y) & (moved[:, 1] < ground_y))
    elif ground == "ransac":
        low = pos1[keep & (pos1[:, 1] < -1.0)]
        n, c = fit_ground_plane(low, seed=seed)
        keep &= pos1 @ n - c >= ground_margin                       # strictly above the road band
    pos1 = pos1[keep]
    gt = moved[keep] - pos1
    return {"pos1": pos1, "pos2": pos1 + gt, "gt": gt}     # pos2 = pos1 + gt exactly, as FlowNet3D's files


def hplflownet_points(disp1, disp1_valid, disp2, disp2_valid, flow, flow_valid, P_rect_02) -> dict:
    """One frame as HPLFlowNet's ``{"pc1", "pc2"}`` (module docstring, ``hplflownet``), float32 (N, 3).

    The arithmetic is in float32, in HPLFlowNet's order: disparity ``png / 256``, depth
    ``f * 0.54 / (d + 1e-5)``, then ``x = (u (z + P[2,3]) - (P[0,2] z + P[0,3])) / f`` and
    ``y = (v (z + P[2,3]) - (P[1,2] z + P[1,3])) / f``, both negated; frame 2 at pixel
    ``(u + flow_u, v + flow_v)`` with depth from ``disp2``. Kept: the pixels where both disparities
    and the flow are valid, in row-major order.
    """
    P = np.asarray(P_rect_02, dtype=np.float32).reshape(3, 4)
    f = P[0, 0]
    h, w = np.shape(disp1)
    ok = np.asarray(disp1_valid) & np.asarray(disp2_valid) & np.asarray(flow_valid)
    v, u = np.nonzero(ok)                                            # row-major pixel order
    fb = np.float32(float(f) * HPL_BASELINE)                         # the scalar f * BASELINE

    def depth(disp):
        return fb / (np.asarray(disp, np.float32)[v, u] + np.float32(1e-5))

    def xyz(px, py, z):
        x = (px * (z + P[2, 3]) - (P[0, 2] * z + P[0, 3])) / f
        y = (py * (z + P[2, 3]) - (P[1, 2] * z + P[1, 3])) / f
        return np.stack([-x, -y, z], axis=1).astype(np.float32)

    flow = np.asarray(flow, np.float32)
    pc1 = xyz(u.astype(np.float32), v.astype(np.float32), depth(disp1))
    pc2 = xyz(u.astype(np.float32) + flow[v, u, 0], v.astype(np.float32) + flow[v, u, 1], depth(disp2))
    return {"pc1": pc1, "pc2": pc2}


def read_mapping(path) -> set[str]:
    """Frames (``"000000"`` ...) with a non-empty line in a KITTI ``train_mapping.txt`` / HPLFlowNet
    ``KITTI_mapping.txt`` (line i = training frame i; empty = no raw recording)."""
    path = Path(path)
    with reading(path, "KITTI mapping file"):
        lines = path.read_text().splitlines()
    return {f"{i:06d}" for i, line in enumerate(lines) if line.strip()}


# ----------------------------------------------------------------------------------------------
# Folders


def _calib_path(raw: Path, frame: str) -> Path:
    for d in CALIB_DIRS:
        p = raw / d / f"{frame}.txt"
        if p.exists():
            return p
    raise ValueError(f"{raw}: no calibration for frame {frame} (looked in {', '.join(CALIB_DIRS)})")


def prepare(raw, out, max_depth: float = MAX_DEPTH, ground: str = "height", ground_y: float = GROUND_Y,
            ground_margin: float = 0.3, min_points: int = 1, overwrite: bool = False,
            convention: str = "flownet3d", mapping=None) -> list[Path]:
    """Convert every ``raw/disp_occ_0/*_10.png`` frame (with `mapping`, those it lists); returns the
    paths written: ``out/XXXXXX.npz`` (``convention="flownet3d"``) or ``out/XXXXXX/`` folders holding
    ``pc1.npy`` and ``pc2.npy`` (``"hplflownet"``, module docstring).

    A frame with fewer than `min_points` points left raises ValueError naming it. `out` is written
    whole (`fast._files.output_folder`): absent or empty, or `overwrite`, which replaces it once
    every frame is converted; a failure leaves it as it was.
    """
    raw, out = Path(raw), Path(out)
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    min_points = as_int(min_points, "min_points", low=1)
    max_depth = as_positive(max_depth, "max_depth")  # the options first: before any folder is looked at
    ground_margin = as_positive(ground_margin, "ground_margin", allow_zero=True)
    if not np.isfinite(ground_y):
        raise ValueError(f"ground_y must be finite, got {ground_y}")
    if ground not in ("height", "ransac", "none"):
        raise ValueError(f"ground must be 'height', 'ransac' or 'none', got {ground!r}")
    if not raw.is_dir():
        raise ValueError(f"raw {raw} is not a folder")
    frames = sorted(p.name[:-len("_10.png")] for p in (raw / "disp_occ_0").glob("*_10.png"))
    if not frames:
        raise ValueError(f"raw: no disp_occ_0/*_10.png in {raw} (pass KITTI Scene Flow 2015's training/ folder)")
    if mapping is not None:
        listed = read_mapping(mapping)
        frames = [frame for frame in frames if frame in listed]
        if not frames:
            raise ValueError(f"mapping: {mapping} lists none of the frames in {raw / 'disp_occ_0'}")
    with output_folder(out, overwrite, "out") as tmp:
        for frame in frames:
            if convention == "hplflownet":
                _convert_hpl(raw, frame, tmp / frame, min_points)
            else:
                _convert(raw, frame, tmp / f"{frame}.npz", max_depth, ground, ground_y, ground_margin, min_points)
    return [out / (frame if convention == "hplflownet" else f"{frame}.npz") for frame in frames]


def _convert_hpl(raw: Path, frame: str, folder: Path, min_points) -> None:
    """One frame of `prepare` in HPLFlowNet's convention, written to `folder`/pc1.npy, pc2.npy."""
    d1, v1 = read_disparity(raw / "disp_occ_0" / f"{frame}_10.png")
    d2, v2 = read_disparity(raw / "disp_occ_1" / f"{frame}_10.png")
    fl, vf = read_flow(raw / "flow_occ" / f"{frame}_10.png")
    calib = read_kitti_calibration(_calib_path(raw, frame))
    if np.shape(d2) != np.shape(d1) or np.shape(fl)[:2] != np.shape(d1):
        raise ValueError(f"{raw} frame {frame}: disparity and flow maps must have one shape, got "
                         f"{np.shape(d1)}, {np.shape(d2)}, {np.shape(fl)[:2]}")
    arrays = hplflownet_points(d1, v1, d2, v2, fl, vf, calib["P_rect_02"])
    if arrays["pc1"].shape[0] < min_points:
        raise ValueError(f"{raw} frame {frame}: {arrays['pc1'].shape[0]} points left, fewer than {min_points}")
    folder.mkdir()
    for name in ("pc1", "pc2"):
        write_atomic(folder / f"{name}.npy", lambda f, a=arrays[name]: np.save(f, a, allow_pickle=False))


def _convert(raw: Path, frame: str, path: Path, max_depth, ground, ground_y, ground_margin, min_points) -> None:
    """One frame of `prepare`, written to `path`."""
    d1, v1 = read_disparity(raw / "disp_occ_0" / f"{frame}_10.png")
    d2, v2 = read_disparity(raw / "disp_occ_1" / f"{frame}_10.png")
    fl, vf = read_flow(raw / "flow_occ" / f"{frame}_10.png")
    calib = read_kitti_calibration(_calib_path(raw, frame))
    try:
        arrays = scene_flow_from_kitti(d1, v1, d2, v2, fl, vf, calib, max_depth=max_depth, ground=ground,
                                       ground_y=ground_y, ground_margin=ground_margin)
    except ValueError as exc:
        raise ValueError(f"{raw} frame {frame}: {exc}") from None
    if arrays["pos1"].shape[0] < min_points:
        raise ValueError(f"{raw} frame {frame}: {arrays['pos1'].shape[0]} points left, fewer than {min_points}")
    write_npz(path, arrays)


def main(argv=None) -> int:
    parser = ArgumentParser(
        prog="python -m fast.data.prepare_kitti",
        description="KITTI Scene Flow 2015 ground truth -> FlowNet3D's KITTI .npz (pos1, pos2, gt); "
                    "preprocessing documented in fast/data/prepare_kitti.py.")
    parser.add_argument("raw", type=Path, help="KITTI Scene Flow 2015 training/ folder (disp_occ_0, disp_occ_1, "
                                               "flow_occ, calib_cam or calib_cam_to_cam)")
    parser.add_argument("out", type=Path, help="output folder for XXXXXX.npz: absent or empty, or --overwrite")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT (once every frame is converted)")
    parser.add_argument("--max-depth", type=float, default=MAX_DEPTH, help="drop points this deep or deeper "
                                                                           "(metres, default 35)")
    parser.add_argument("--ground", choices=("height", "ransac", "none"), default="height",
                        help="ground removal: height threshold (FlowNet3D's, default), RANSAC plane, or none")
    parser.add_argument("--ground-y", type=float, default=GROUND_Y, help="height threshold, y up (default -1.4 m)")
    parser.add_argument("--ground-margin", type=float, default=0.3, help="RANSAC: drop points closer than "
                                                                         "this above the plane (default 0.3 m)")
    parser.add_argument("--min-points", type=int, default=1, help="fail on a frame with fewer points left")
    parser.add_argument("--convention", choices=CONVENTIONS, default="flownet3d",
                        help="flownet3d (default): FlowNet3D's .npz, each frame's calibrated baseline, y negated, "
                             "depth cut and ground removed; hplflownet: HPLFlowNet's XXXXXX/pc1.npy, pc2.npy point "
                             "sets (baseline 0.54 m, x and y negated, no cut: its loader and fast.data.HPLFlowNet "
                             "cut at 35 m and drop the ground)")
    parser.add_argument("--mapping", type=Path, default=None,
                        help="convert only the frames with a non-empty line in this file (the KITTI devkit's "
                             "train_mapping.txt = HPLFlowNet's KITTI_mapping.txt: its 142 frames); default all")
    args = parser.parse_args(argv)
    try:
        written = prepare(args.raw, args.out, args.max_depth, args.ground, args.ground_y, args.ground_margin,
                          args.min_points, overwrite=args.overwrite, convention=args.convention,
                          mapping=args.mapping)
    except USER_ERRORS as exc:
        parser.error(str(exc))
    for path in written:
        if args.convention == "hplflownet":
            print(f"{path}: {np.load(path / 'pc1.npy').shape[0]} points")
        else:
            with np.load(path) as npz:
                print(f"{path}: {npz['pos1'].shape[0]} points")
    return 0


if __name__ == "__main__":
    sys.exit(main())
