"""`python -m fast.reconstruct DATA --flow {none,zero,model,oracle} --out DIR`: dynamic reconstruction of a depth sequence.

Runs the scene-flow integrator (`fast.pipeline`, paper Sec. 3.2) over a depth-frame folder
(`fast.data.frames`: ``depth/NNNNNN.png`` + intrinsics, KillingFusion's Snoopy layout, 7-Scenes'
``frame-NNNNNN.depth.png`` or TUM RGB-D's ``depth.txt``; ``--depth-scale`` for depth not in millimetres)
and writes to DIR:

* ``canonical.ply``  the canonical (first-frame) surface, marching cubes of the fused volume, metres;
  where ``DATA/gt_mesh.ply`` exists its vertices carry ``error.png``'s colours (uchar red, green, blue);
* ``frames.csv``     one row per live frame: ICP residual (point-to-plane RMSE, m) and inlier fraction,
  refinement energy (Eq. 6) before and after, iterations, and the seconds of each step;
* ``canonical.html`` the same mesh and colours as a 3D scene to turn in a browser (`fast.views`);
* ``render.png``     the fused model ray-cast and shaded from the first camera;
* ``summary.json``   the command, configuration, mean frame rate and, where ``DATA/gt_mesh.ply``
  exists, the mesh error (mean, median, RMSE in mm, reconstruction to ground truth, and the symmetric
  mean of both directions; also printed as ``mean error X mm``) with ``error.png``: the reconstructed
  mesh rendered from the first camera, shaded and coloured by each vertex's distance to the ground
  truth (yellow on the surface, green, blue, purple at 5 mm, red beyond; a tick every mm), beside
  the ground-truth mesh.

DIR must be absent or empty (``--overwrite`` replaces a non-empty one, once the new outputs are
complete); the outputs are written into a fresh folder renamed to DIR at the end, so old and new
files never mix and a run that fails leaves DIR as it was.

Flow sources: ``none`` (``--baseline killing`` or ``sobolev`` alone, run to its stopping rule),
``zero`` (no flow: the Eq. 6-8 refinement alone, the control for ``model``), ``model``
(``--checkpoint``: a checkpoint written by `python -m fast.train`, a ``.npz`` weights file or a
shipped name such as ``flownet3dpp-xyz``; FlowNet3D or FlowNet3D++; clouds rescaled into the
FlyingThings3D range by ``--scale`` or the automatic factor, see `reference.pipeline`), ``oracle``
(the folder's ground-truth ``flow/``, the upper bound).

Example (the paper's set-up on Snoopy; ``--downsample 2`` halves the image for a quick look)::

    python -m fast.reconstruct path/to/snoopy --flow none --out runs/snoopy-kf --frames 50:51
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from ._checks import as_device
from ._cli import USER_ERRORS, ArgumentParser, fail
from ._files import check_output_folder, output_folder, write_atomic
from .camera import depth_to_points
from .data.frames import DepthFrames, open_frames
from .figures import ERROR_CMAP, ERROR_RANGE_MM, error_colours, write_error_figure, write_render
from .inference import load_model
from .pipeline import STEPS, PipelineConfig, Reconstruction, downsample, flownet_flow, oracle_flow
from .tsdf import extract_mesh, mesh_error, raycast
from .views import write_mesh_view

CSV_FIELDS = ("frame", "icp_rmse", "icp_fitness", "icp_iterations", "energy_before", "energy_after",
              "refine_iterations", "band_voxels", "live_points", "flow_mean") + tuple(f"time_{s}" for s in STEPS)


#: the model ``--flow model`` takes without ``--checkpoint``: the shipped XYZ-FlowNet3D++
DEFAULT_MODEL = "flownet3dpp-xyz"


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m fast.reconstruct", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    d = PipelineConfig()
    p.add_argument("data", type=Path, help="depth-frame folder")
    p.add_argument("--flow", choices=("none", "zero", "model", "oracle"), required=True,
                   help="scene-flow source: none = the variational baseline alone (--baseline); zero = no flow, "
                        "the Eq. 6-8 refinement alone (the control for model); model = a FlowNet3D checkpoint; "
                        "oracle = the data's ground-truth flow")
    p.add_argument("--checkpoint", type=Path, help="for --flow model: a fast.train checkpoint (best.pt / last.pt), "
                                                   "a .npz weights file or a shipped model name; an 'xyz' model "
                                                   f"(default: the shipped {DEFAULT_MODEL})")
    p.add_argument("--baseline", choices=("killing", "sobolev"), default=d.baseline,
                   help="variational solver for --flow none (default %(default)s)")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder: absent or empty (written whole when the run completes, nothing on failure)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a non-empty --out (only once the new outputs are complete)")
    p.add_argument("--frames", default=None, help="frame ids a:b[:step], both inclusive (default: all)")
    p.add_argument("--volume", type=int, default=d.volume, help="voxels per side (default %(default)s)")
    p.add_argument("--voxel", type=float, default=d.voxel_size, help="voxel size in metres (default %(default)s)")
    p.add_argument("--trunc", type=float, default=d.trunc_voxels, help="truncation in voxels (default %(default)s)")
    p.add_argument("--refine-iterations", type=int, default=d.refine_iterations,
                   help="Eq. 7 steps per frame (default %(default)s, the paper's benchmark setting)")
    p.add_argument("--refine-step", type=float, default=d.refine_step,
                   help="alpha of Eq. 7 on the TSDF in voxel distances (default %(default)s, the paper's; "
                        "divide by trunc^2 for the normalised TSDF's units)")
    p.add_argument("--baseline-iterations", type=int, default=d.baseline_iterations,
                   help="iteration cap of the baseline solver (default %(default)s)")
    p.add_argument("--baseline-step", type=float, default=d.baseline_step,
                   help="gradient step of the baseline solver (default %(default)s)")
    p.add_argument("--icp-max-distance", type=float, default=d.icp_max_distance,
                   help="ICP match rejection distance in metres (default %(default)s)")
    p.add_argument("--scale", type=float, nargs=3, metavar=("SX", "SY", "SZ"), default=None,
                   help="per-axis factors into the FlyingThings3D range (default: automatic, 8 m / object extent)")
    p.add_argument("--npoints", type=int, default=None,
                   help=f"points per cloud for the network (default: the density the model was trained at, which weight "
                        f"files and checkpoints record; {d.npoints} for a file that does not)")
    p.add_argument("--downsample", type=int, default=1, help="use every n-th pixel (default 1)")
    p.add_argument("--max-depth", type=float, default=None, help="ignore depth beyond this many metres")
    p.add_argument("--depth-scale", type=float, default=None,
                   help="depth-image units per metre (default: the layout's, 1000 = millimetres; TUM RGB-D 5000)")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto (default)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="floating-point precision of the reconstruction (default float32; float64 to compare "
                        "with the reference)")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the network's point sampling (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _zero_flow(live_world: torch.Tensor, canonical_world, cam_to_world) -> torch.Tensor:
    """`--flow zero`: every live point stays where ICP put it; only `refine_field` (Eq. 6-8) deforms."""
    return torch.zeros_like(live_world)


def _oracle(frames: DepthFrames, i: int, depth: torch.Tensor, K: torch.Tensor, step: int):
    """Ground-truth canonical targets of the live points: back-projection (camera = world in the data) + flow."""
    flow = frames.flow(i)
    if flow is None:
        raise ValueError(f"--flow oracle needs ground-truth flow, but {frames.root} has no flow/ folder")
    flow = torch.from_numpy(flow[::step, ::step]).to(depth)
    rows, cols = torch.nonzero(depth > 0, as_tuple=True)
    eye = torch.eye(4, dtype=depth.dtype, device=depth.device)
    return oracle_flow(depth_to_points(depth, K, eye) + flow[rows, cols])


def cropped_share(rec: Reconstruction, depth) -> float:
    """The share of `depth`'s points (the first frame, camera = world) outside the volume; above 1 %
    a warning on stderr says the object is cropped and which options widen the volume."""
    pts = depth_to_points(depth.to(rec.device, rec.dtype), rec.K, torch.eye(4, dtype=rec.dtype, device=rec.device))
    if pts.shape[0] == 0:
        return 0.0
    lo = rec.origin
    hi = lo + (rec.config.volume - 1) * rec.config.voxel_size
    share = float(((pts < lo) | (pts > hi)).any(dim=1).double().mean())
    if share > 0.01:
        side = rec.config.volume * rec.config.voxel_size
        print(f"warning: {share:.0%} of the first frame's depth points lie outside the volume ({rec.config.volume} "
              f"voxels of {rec.config.voxel_size * 1000:g} mm = {side:.3g} m a side): the object will be cropped; "
              f"enlarge --volume or --voxel (or cut the background with --max-depth)", file=sys.stderr)
    return share


def run(args) -> dict:
    """Reconstruct `args.data` into `args.out`; returns the summary (also written as summary.json).

    Every input is checked before the work (the folder, its frames' files, the ground-truth mesh,
    the device, `args.out`: absent, empty, or `args.overwrite`); the outputs are written into a
    fresh folder that becomes `args.out` only when complete (`fast._files.output_folder`)."""
    check_output_folder(args.out, getattr(args, "overwrite", False), "--out")
    if args.flow == "model" and args.checkpoint is None:
        args.checkpoint = Path(DEFAULT_MODEL)                 # the shipped FlowNet3D++
    if args.flow != "model" and args.checkpoint is not None:
        raise ValueError(f"--checkpoint is only used with --flow model, not --flow {args.flow}")
    if args.downsample < 1:
        raise ValueError(f"--downsample must be >= 1, got {args.downsample}")
    if args.depth_scale is not None and not args.depth_scale > 0:
        raise ValueError(f"--depth-scale must be > 0, got {args.depth_scale}")
    frames = open_frames(args.data, args.frames, depth_scale=args.depth_scale)
    if len(frames) < 2:
        raise ValueError(f"{args.data}: need at least two frames (a canonical and a live one), got ids {frames.ids}")
    if args.flow == "oracle" and not frames.has_flow:
        raise ValueError(f"--flow oracle needs ground-truth flow, but {frames.root} has no flow/ folder")
    device = as_device(args.device)
    gt = frames.gt_mesh()  # read now: a bad file is found before the work, not after it
    dtype = getattr(torch, args.dtype)
    model = load_model(str(args.checkpoint), device=device, dtype=dtype) if args.flow == "model" else None
    if model is not None and model.config.features != "xyz":
        raise ValueError(f"--checkpoint {args.checkpoint}: a '{model.config.features}' model (colour input), but the "
                         f"pipeline has depth only and needs an 'xyz' model: the shipped {DEFAULT_MODEL}, or one "
                         f"trained with python -m fast.train --input xyz")
    trained = getattr(model, "trained_npoints", None)                   # the density it was trained at, if recorded
    npoints = args.npoints if args.npoints is not None else trained or PipelineConfig.npoints
    cfg = PipelineConfig(volume=args.volume, voxel_size=args.voxel, trunc_voxels=args.trunc,
                         refine_iterations=args.refine_iterations, refine_step=args.refine_step, baseline=args.baseline,
                         baseline_iterations=args.baseline_iterations, baseline_step=args.baseline_step,
                         icp_max_distance=args.icp_max_distance,
                         scale=tuple(args.scale) if args.scale else None, npoints=npoints, seed=args.seed)
    K_full = torch.from_numpy(frames.K)

    def depth_of(i):
        d = frames.masked_depth(i)
        if args.max_depth is not None:
            d = np.where(d <= args.max_depth, d, 0.0)
        if not (d > 0).any():
            raise ValueError("no depth measurement (every pixel is 0" + (" inside the mask" if frames.has_masks else "")
                             + (f" or beyond --max-depth {args.max_depth}" if args.max_depth is not None else "") + ")")
        return downsample(torch.from_numpy(d), K_full, args.downsample)

    with _naming_frame(frames, frames.ids[0]):
        d0, K = depth_of(frames.ids[0])
        rec = Reconstruction(K.numpy(), d0.shape[0], d0.shape[1], cfg, dtype=dtype, device=device)
        rec.first_frame(d0)
    cropped_share(rec, d0)
    with output_folder(args.out, getattr(args, "overwrite", False), "--out") as out:
        summary = _reconstruct(args, frames, rec, cfg, model, depth_of, gt, device, out)
    print(f"{len(summary['frames']) - 1} live frames in {summary['seconds']:.1f} s ({summary['fps']:.3f} frames/s); "
          f"wrote {args.out}")
    return summary


@contextlib.contextmanager
def _naming_frame(frames: DepthFrames, i: int):
    """A `ValueError` raised while processing frame `i` names the frame and its depth file."""
    try:
        yield
    except ValueError as e:
        where = "" if str(frames.depth_files[i]) in str(e) else f" ({frames.depth_files[i]})"
        raise ValueError(f"frame {i}{where}: {e}") from None


def _reconstruct(args, frames, rec, cfg, model, depth_of, gt, device, out: Path) -> dict:
    """`run`'s work after the checks: every live frame, then the outputs written into `out`."""
    rows = []
    start = time.perf_counter()
    bar = tqdm(frames.ids[1:], desc=f"{args.flow} {frames.root.name}", unit="frame", disable=args.no_progress)
    for n, i in enumerate(bar, start=1):
        with _naming_frame(frames, i):
            depth, _ = depth_of(i)
            depth = depth.to(device, rec.dtype)
            flow_fn = (None if args.flow == "none" else _zero_flow if args.flow == "zero" else
                       flownet_flow(model, cfg, frame=n) if args.flow == "model" else
                       _oracle(frames, i, depth, rec.K, args.downsample))
            info = rec.process_frame(depth, flow_fn)
        rows.append({"frame": i, **{k: info[k] for k in CSV_FIELDS if k != "frame"}})
        bar.set_postfix(icp=f"{info['icp_rmse'] * 1000:.2f}mm", E=f"{info['energy_before']:.3g}->{info['energy_after']:.3g}")
    elapsed = time.perf_counter() - start
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_atomic(out / "frames.csv", buf.getvalue())
    verts, faces = extract_mesh(rec.tsdf, rec.weight, rec.origin, cfg.voxel_size)
    verts, faces = verts.cpu().double().numpy(), faces.cpu().numpy()
    if len(faces) == 0:
        raise ValueError("the fused volume has no surface (is the object inside the volume? try --volume / --voxel)")
    label = ({"killing": "KillingFusion", "sobolev": "SobolevFusion"}[args.baseline] if args.flow == "none" else
             f"KF + {args.checkpoint.parent.name if args.checkpoint.suffix == '.pt' else args.checkpoint.stem}"
             if args.flow == "model" else
             "zero flow + refinement" if args.flow == "zero" else "ground-truth flow")
    _, normals = raycast(rec.tsdf, rec.weight, rec.K, torch.eye(4, dtype=rec.dtype, device=rec.device),
                         rec.height, rec.width, rec.origin, rec.config.voxel_size)
    write_render(out / "render.png", normals.cpu().double().numpy(),
                 f"{frames.root.name} {frames.ids[0]}-{frames.ids[-1]}: {label}")
    step_total = {s: float(sum(r[f"time_{s}"] for r in rows)) for s in STEPS}
    summary = {"command": getattr(args, "command", None), "data": str(args.data), "flow": args.flow, "label": label,
               "checkpoint": str(args.checkpoint) if args.checkpoint else None, "frames": frames.ids,
               "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, "device": str(device),
               "dtype": args.dtype, "downsample": args.downsample, "seconds": elapsed,
               "fps": len(rows) / elapsed, "step_seconds": step_total,
               "icp_rmse_mm": [r["icp_rmse"] * 1000 for r in rows],
               "energy_before": [r["energy_before"] for r in rows], "energy_after": [r["energy_after"] for r in rows]}
    colours = None
    if gt is not None:
        err = mesh_error(verts, faces, *gt)
        per_vertex = trimesh.proximity.closest_point(trimesh.Trimesh(*gt, process=False), verts)[1] * 1000
        summary["mesh_error_mm"] = {k: v * 1000 for k, v in err.items()}
        colours = error_colours(per_vertex)
        write_error_figure(out / "error.png", rec.K.cpu().double().numpy(), verts, faces, per_vertex, gt,
                           f"{label}: mean {err['mean'] * 1000:.3f} mm, median {err['median'] * 1000:.3f} mm "
                           f"(reconstruction to ground truth), symmetric {err['symmetric_mean'] * 1000:.3f} mm")
        print(f"mean error {err['mean'] * 1000:.3f} mm (median {err['median'] * 1000:.3f} mm, "
              f"RMSE {err['rmse'] * 1000:.3f} mm) over {len(verts)} vertices, reconstruction to ground truth; "
              f"symmetric {err['symmetric_mean'] * 1000:.3f} mm (the mean of both directions: high where "
              f"parts of the ground truth were not reconstructed)")
    mesh = trimesh.Trimesh(verts, faces, vertex_colors=colours, process=False)    # colours: error.png's scale
    write_atomic(out / "canonical.ply", mesh.export(file_type="ply"))
    write_mesh_view(out / "canonical.html", verts, faces, colours, f"{frames.root.name}, {label}: canonical.ply",
                    scale=None if colours is None else (ERROR_CMAP, 0.0, ERROR_RANGE_MM, "error (mm),<br>red beyond"))
    write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.command = "python -m fast.reconstruct " + " ".join(str(a) for a in argv)
    try:
        run(args)
    except USER_ERRORS as e:
        return fail("python -m fast.reconstruct", e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
