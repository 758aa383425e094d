r"""FlyingThings3D (raw PFM ground truth) to FlowNet3D's processed FlyingThings3D ``.npz``.

``python -m fast.data.prepare_ft3d RAW OUT`` reads the FlyingThings3D release (Mayer et al., CVPR
2016) as it unpacks, for each scene ``SPLIT/ABC/NNNN`` (SPLIT ``TRAIN`` or ``TEST``) and camera
``left`` / ``right``, frames ``v`` = 6..14 paired with ``v + 1``:

* ``disparity/SPLIT/ABC/NNNN/CAM/VVVV.pfm`` (frames v and v + 1);
* ``disparity_change/SPLIT/ABC/NNNN/into_future/CAM/VVVV.pfm``;
* ``optical_flow/SPLIT/ABC/NNNN/into_future/CAM/OpticalFlowIntoFuture_VVVV_L.pfm`` (``_R`` for right);
* ``frames_finalpass/SPLIT/ABC/NNNN/CAM/VVVV.png`` (frames v and v + 1; ``--pass clean`` reads
  ``frames_cleanpass``);

and writes ``OUT/SPLIT_ABC_NNNN_CAM_VVVV-0.npz`` with FlowNet3D's keys (``points1``, ``points2``,
``color1``, ``color2``, ``flow``, ``valid_mask1``), the names and layout of FlowNet3D's released
``data_processed_maxcut_35_20k_2k_8192`` (`fast.data.FlyingThings3D` reads them, ``TRAIN_*`` and
``TEST_*``). FlowNet3D's procedure (its ``data_preprocessing``), step by step (`gen_datapoint`):

1. Rows as a PFM stores them, bottom row first (FlowNet3D reads PFMs without flipping), so the row
   index ``y`` grows upwards and the clouds come out with y up. ``f = 1050`` px, the image centre
   ``(w / 2, h / 2)`` as the principal point, baseline 1: depth ``z = f / disparity``.
2. Frame 1: the pixels with ``z < 35`` (``max_depth``); 8192 of them drawn without replacement by
   NumPy's legacy generator seeded with 0 (``np.random.seed(0)`` for every pair, as FlowNet3D);
   ``x = (x_px - w/2) z / f``, ``y = (y_px - h/2) z / f``; colour from the PNG's row ``h - 1 - y``,
   divided by 255.
3. Where each point is at frame 2: pixel ``(x_px + u, y_px - v)`` for optical flow ``(u, v)`` (v
   points down the image), depth ``f / (disparity + disparity_change)``, back-projected likewise;
   ``flow`` = that minus the frame-1 point. The camera's own motion is part of it.
4. Frame 2: 8192 pixels with ``z < 35`` of frame 2's own disparity, drawn independently (the same
   generator, next draws), back-projected, with their colours: ``points2`` does not correspond row
   by row to ``points1``.
5. ``valid_mask1``: the moved point projects inside the image (``0 < y' < h``, ``0 < x' < w``) and is
   not occluded there: frame 2's depth at ``(y', x')``, bilinearly interpolated as FlowNet3D does
   (clamped at the last row / column), is not more than 0.5 in front of the point's own depth. On
   the last row or column those weights vanish and the depth reads 0, so a point landing there
   counts as occluded: FlowNet3D's quirk, kept so the files are FlowNet3D's.

A pair with fewer than 8192 pixels under the cut, or a disparity that is not positive and finite
(FlowNet3D's script turns the division warning into an error and loses that pair), is skipped and
reported. FlowNet3D processed 2223 random TRAIN and 223 random TEST scenes; ``--train-scenes`` /
``--test-scenes`` pick as many from the sorted scene list with a seeded draw (default: all).
Arrays are float64 as FlowNet3D wrote them (``--float32`` halves the files).
"""
from __future__ import annotations

import random
import re
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from .._checks import as_int, as_positive
from .._cli import USER_ERRORS, ArgumentParser
from .._files import output_folder, reading, write_npz

FOCAL = 1050.0              # FlyingThings3D's focal length in pixels (baseline 1)
MAX_DEPTH = 35.0            # FlowNet3D's depth cut
NPOINTS = 8192              # points per frame in FlowNet3D's files
FRAMES = range(6, 15)       # FlowNet3D's frames v (paired with v + 1)
OCCLUSION_SLACK = 0.5       # FlowNet3D's occlusion test: (frame-2 depth - moved depth) > -0.5


# ----------------------------------------------------------------------------------------------
# PFM files


def read_pfm(path) -> np.ndarray:
    """A PFM image as float32, ``(H, W)`` (``Pf``) or ``(H, W, 3)`` (``PF``), rows as stored: the
    *bottom* row first (FlowNet3D's convention; ``np.flipud`` gives the image top-down)."""
    with reading(path, "PFM file") as p, open(p, "rb") as f:
        header = f.readline().strip()
        if header not in (b"PF", b"Pf"):
            raise ValueError(f"header {header[:10]!r} is not PF or Pf")
        dims = f.readline()
        while dims.startswith(b"#"):
            dims = f.readline()
        w, h = (int(x) for x in dims.split())
        scale = float(f.readline().strip())
        channels = 3 if header == b"PF" else 1
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
        if data.size != w * h * channels:
            raise ValueError(f"{data.size} values for a {w}x{h}x{channels} image")
    data = data.astype(np.float32).reshape(h, w, channels)
    return data[..., 0] if channels == 1 else data


def write_pfm(path, image) -> None:
    """Write ``(H, W)`` or ``(H, W, 3)`` float32 as a little-endian PFM, rows as given (bottom first)."""
    a = np.asarray(image, dtype="<f4")
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got {a.shape}")
    header = b"PF" if a.ndim == 3 else b"Pf"
    Path(path).write_bytes(header + f"\n{a.shape[1]} {a.shape[0]}\n-1.0\n".encode() + a.tobytes())


# ----------------------------------------------------------------------------------------------
# one pair


def _bilinear(vmap: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """FlowNet3D's `bilinear_interp_val`, vectorised (its clamped corners and weights included)."""
    h, w = vmap.shape
    x1, y1 = x.astype(np.int64), y.astype(np.int64)
    x2, y2 = np.minimum(x1 + 1, w - 1), np.minimum(y1 + 1, h - 1)
    return (vmap[y1, x1] * (x2 - x) * (y2 - y) + vmap[y1, x2] * (x - x1) * (y2 - y)
            + vmap[y2, x1] * (x2 - x) * (y - y1) + vmap[y2, x2] * (x - x1) * (y - y1))


def _pop_up(y, x, z, w, h, focal):
    return np.stack([(x - w / 2.0) * z / focal, (y - h / 2.0) * z / focal, z], axis=-1)


def _sample_frame(depth: np.ndarray, rgb, n: int, max_depth: float, focal: float, rng: np.random.RandomState):
    """`n` pixels of one frame closer than `max_depth`, drawn as FlowNet3D draws them (``rng.choice``
    without replacement from the row-major list): rows, columns, points and colours, or None if fewer."""
    pix = np.column_stack(np.where(depth < max_depth))
    if pix.shape[0] < n:
        return None
    pick = pix[rng.choice(pix.shape[0], size=n, replace=False)]
    y, x = pick[:, 0], pick[:, 1]
    h, w = depth.shape
    return y, x, _pop_up(y, x, depth[y, x], w, h, focal), np.asarray(rgb)[h - 1 - y, x, :3] / 255.0


def gen_datapoint(disparity1, disparity2, disparity_change, optical_flow, rgb1, rgb2, n: int = NPOINTS,
                  max_depth: float = MAX_DEPTH, focal: float = FOCAL) -> dict | None:
    """FlowNet3D's arrays of one pair (module docstring, steps 1-5), or None where FlowNet3D has none.

    ``disparity*`` ``(H, W)`` and ``optical_flow`` ``(H, W, >= 2)`` as `read_pfm` returns them (bottom
    row first); ``rgb*`` ``(H, W, 3)`` uint8 images top-down, as a PNG reads.
    """
    d1, d2, dc = (np.asarray(a, dtype=np.float64) for a in (disparity1, disparity2, disparity_change))
    of = np.asarray(optical_flow, dtype=np.float64)
    if not all(np.isfinite(a).all() and (a > 0).all() for a in (d1, d2)) or not np.isfinite(dc).all() \
            or not (d1 + dc > 0).all():
        return None                                  # FlowNet3D: a division warning, raised as an error
    h, w = d1.shape
    depth1, depth2, future_depth = focal / d1, focal / d2, focal / (d1 + dc)
    rng = np.random.RandomState(0)                   # np.random.seed(0), then np.random.choice
    frame1 = _sample_frame(depth1, rgb1, n, max_depth, focal, rng)
    if frame1 is None:
        return None
    y1, x1, pos1, col1 = frame1
    fy, fx = y1 - of[y1, x1, 1], x1 + of[y1, x1, 0]
    moved_depth = future_depth[y1, x1]
    flow = _pop_up(fy, fx, moved_depth, w, h, focal) - pos1
    frame2 = _sample_frame(depth2, rgb2, n, max_depth, focal, rng)  # the same generator, after frame 1
    if frame2 is None:
        return None
    _, _, pos2, col2 = frame2
    fov = (fy > 0) & (fy < h) & (fx > 0) & (fx < w)
    front = np.zeros(n)
    front[fov] = _bilinear(depth2, fy[fov], fx[fov])
    mask = fov & ((front - moved_depth) > -OCCLUSION_SLACK)
    return {"points1": pos1, "points2": pos2, "color1": col1, "color2": col2, "flow": flow, "valid_mask1": mask}


# ----------------------------------------------------------------------------------------------
# a release


def _read_png(path) -> np.ndarray:
    with reading(path, "image"), Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def pair_files(raw: Path, split: str, abc: str, scene: str, cam: str, v: int, render_pass: str = "final") -> dict:
    """The six input files of pair (scene, camera, frame v) under ``raw`` (module docstring)."""
    lr = "L" if cam == "left" else "R"
    frames = f"frames_{render_pass}pass"
    return {"disparity1": raw / "disparity" / split / abc / scene / cam / f"{v:04d}.pfm",
            "disparity2": raw / "disparity" / split / abc / scene / cam / f"{v + 1:04d}.pfm",
            "disparity_change": raw / "disparity_change" / split / abc / scene / "into_future" / cam / f"{v:04d}.pfm",
            "optical_flow": raw / "optical_flow" / split / abc / scene / "into_future" / cam
            / f"OpticalFlowIntoFuture_{v:04d}_{lr}.pfm",
            "rgb1": raw / frames / split / abc / scene / cam / f"{v:04d}.png",
            "rgb2": raw / frames / split / abc / scene / cam / f"{v + 1:04d}.png"}


def find_scenes(raw: Path) -> dict[str, list[tuple[str, str, str, str]]]:
    """``{"TRAIN": [(split, abc, scene, cam), ...], "TEST": [...]}``, sorted, from ``raw/disparity``."""
    out = {"TRAIN": [], "TEST": []}
    for split in out:
        for cam_dir in sorted((raw / "disparity" / split).glob("*/*/*")):
            if cam_dir.is_dir() and cam_dir.name in ("left", "right") and re.fullmatch(r"\d+", cam_dir.parent.name):
                out[split].append((split, cam_dir.parent.parent.name, cam_dir.parent.name, cam_dir.name))
    return out


def prepare(raw, out, train_scenes: int | None = None, test_scenes: int | None = None, render_pass: str = "final",
            max_depth: float = MAX_DEPTH, seed: int = 0, float32: bool = False, overwrite: bool = False,
            progress: bool = False) -> tuple[list[Path], list[str]]:
    """Convert the release under ``raw`` into ``out``; returns (files written, pairs skipped with why).

    ``out`` is written whole (`fast._files.output_folder`): absent or empty, or ``overwrite``.
    """
    raw, out = Path(raw), Path(out)
    max_depth = as_positive(max_depth, "max_depth")
    seed = as_int(seed, "seed", low=0)
    if render_pass not in ("final", "clean"):
        raise ValueError(f"pass must be 'final' or 'clean', got {render_pass!r}")
    if not (raw / "disparity").is_dir():
        raise ValueError(f"raw {raw} has no disparity/ folder (pass the folder holding FlyingThings3D's "
                         f"disparity/, disparity_change/, optical_flow/ and frames_{render_pass}pass/)")
    scenes = find_scenes(raw)
    if not scenes["TRAIN"] and not scenes["TEST"]:
        raise ValueError(f"raw {raw}: no disparity/TRAIN|TEST/<ABC>/<NNNN>/<left|right>/ folder")
    rnd = random.Random(seed)
    for split, limit in (("TRAIN", train_scenes), ("TEST", test_scenes)):
        if limit is not None and as_int(limit, f"{split.lower()}_scenes", low=0) < len(scenes[split]):
            scenes[split] = sorted(rnd.sample(scenes[split], limit))
    todo = [(s, v) for split in ("TRAIN", "TEST") for s in scenes[split] for v in FRAMES]
    written, skipped = [], []
    with output_folder(out, overwrite, "out") as tmp:
        it = todo
        if progress:
            from tqdm import tqdm
            it = tqdm(todo, desc="prepare_ft3d", unit="pair")
        for (split, abc, scene, cam), v in it:
            name = f"{split}_{abc}_{scene}_{cam}_{v:04d}-0.npz"
            files = pair_files(raw, split, abc, scene, cam, v, render_pass)
            missing = [str(p.relative_to(raw)) for p in files.values() if not p.is_file()]
            if missing:
                skipped.append(f"{name}: missing {', '.join(missing)}")
                continue
            arrays = gen_datapoint(read_pfm(files["disparity1"]), read_pfm(files["disparity2"]),
                                   read_pfm(files["disparity_change"]), read_pfm(files["optical_flow"]),
                                   _read_png(files["rgb1"]), _read_png(files["rgb2"]), max_depth=max_depth)
            if arrays is None:
                skipped.append(f"{name}: fewer than {NPOINTS} pixels under {max_depth} m, or a non-positive disparity")
                continue
            if float32:
                arrays = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in arrays.items()}
            write_npz(tmp / name, arrays)
            written.append(out / name)
    return written, skipped


def main(argv=None) -> int:
    parser = ArgumentParser(
        prog="python -m fast.data.prepare_ft3d",
        description="FlyingThings3D's PFM ground truth -> FlowNet3D's processed .npz (points1, points2, color1, "
                    "color2, flow, valid_mask1), FlowNet3D's procedure; documented in fast/data/prepare_ft3d.py.")
    parser.add_argument("raw", type=Path, help="FlyingThings3D folder holding disparity/, disparity_change/, "
                                               "optical_flow/ and frames_finalpass/ (or frames_cleanpass/)")
    parser.add_argument("out", type=Path, help="output folder for SPLIT_ABC_NNNN_CAM_VVVV-0.npz: absent or empty, "
                                               "or --overwrite")
    parser.add_argument("--train-scenes", type=int, default=None,
                        help="TRAIN scene/camera folders to draw (FlowNet3D: 2223; default: all)")
    parser.add_argument("--test-scenes", type=int, default=None,
                        help="TEST scene/camera folders to draw (FlowNet3D: 223; default: all)")
    parser.add_argument("--pass", dest="render_pass", choices=("final", "clean"), default="final",
                        help="rendering pass the colours come from (default: final, FlowNet3D's)")
    parser.add_argument("--max-depth", type=float, default=MAX_DEPTH, help="depth cut in metres (default: 35)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene draw (default: 0)")
    parser.add_argument("--float32", action="store_true", help="store float32 instead of FlowNet3D's float64")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    args = parser.parse_args(argv)
    try:
        written, skipped = prepare(args.raw, args.out, args.train_scenes, args.test_scenes, args.render_pass,
                                   args.max_depth, args.seed, args.float32, args.overwrite,
                                   progress=sys.stderr.isatty())
    except USER_ERRORS as exc:
        parser.error(str(exc))
    for line in skipped:
        print(f"skipped {line}")
    print(f"wrote {len(written)} pairs to {args.out} ({len(skipped)} skipped)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
