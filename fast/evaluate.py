"""`python -m fast.evaluate CHECKPOINT --data DIR`: scene-flow metrics of a trained FlowNet3D.

Reads a checkpoint written by `python -m fast.train` (strictly: every weight of the model must be in
it and nothing else), runs it over a folder of FlowNet3D's FlyingThings3D or KITTI `.npz` files and
prints EPE, ACC(0.05), ACC(0.10), ADE and the outlier rate under both metric protocols of docs/SPECIFICATION.md
(`flownet3d`: FlowNet3D's evaluation; `hpl`: HPLFlowNet and later papers), beside the zero-flow
baseline on the same pairs. Each figure is the mean over samples of a per-sample mean, as in
FlowNet3D's `evaluate.py`.

Two options reproduce what FlowNet3D and FlowNet3D++ did at test time:

* `--reorderings R` averages the predictions over R random re-orderings of both input clouds
  (FlowNet3D's test-time averaging, R = 10): farthest point sampling starts at index 0 and ball query
  takes the first points in index order, so the network's output depends on the order of its input.
  R = 1 (the default) evaluates the points in the order the loader gives them.
* `--scale sx sy sz` multiplies both clouds per axis before the network and divides the predicted
  flow by the same factors after it, for data at another scale than FlyingThings3D (FlowNet3D++
  resizes KITTI to FlyingThings3D's extent, x in [-15, 15] m, y in [-8, 8] m, z in [0, 35] m).
  Metrics are computed in the data's own units.

Examples::

    python -m fast.evaluate runs/synthetic-xyz-l2+pp+cos-s0/best.pt --data ~/data/flyingthings3d
    python -m fast.evaluate best.pt --data ~/data/kitti --format kitti --reorderings 10 --json kitti.json
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from ._checks import as_device, as_int, as_positive
from ._cli import USER_ERRORS, ArgumentParser, DefaultsHelpFormatter
from ._files import check_output_folder, output_folder, write_atomic, write_npz
from .data import FlyingThings3D
from .data.formats import FORMATS, open_dataset
from .evaluation import METRICS, PROTOCOLS, evaluate_model, format_table, summary_rows
from .figures import write_pair_figure
from .views import write_pair_view
from .inference import default_npoints, load_model



# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="python -m fast.evaluate", description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter)
    parser.add_argument("checkpoint", help="the model: a shipped name (flownet3d-xyz, flownet3dpp-xyz), a .npz "
                                           "weights file, or a checkpoint written by `python -m fast.train` "
                                           "(last.pt or best.pt)")
    parser.add_argument("--data", required=True,
                        help="folder of FlowNet3D .npz files: FlyingThings3D (points1, points2, color1, color2, "
                             "flow, valid_mask1; its test/ split is used) or KITTI (pos1, pos2, gt); or "
                             "HPLFlowNet's layout, one folder per pair with pc1.npy, pc2.npy (FlyingThings3D "
                             "subset: its val/ split; KITTI)")
    parser.add_argument("--format", choices=("auto", *FORMATS), default="auto",
                        help="data format; auto: hpl where the folder holds pc1.npy files, else the keys of "
                             "the first .npz")
    parser.add_argument("--protocol", choices=("both", *PROTOCOLS), default="both",
                        help="metric protocol: flownet3d (<= thresholds, FlowNet3D), hpl (< thresholds, "
                             "relative error over |gt| + 1e-4, HPLFlowNet and later), or both")
    parser.add_argument("--npoints", type=int, default=None,
                        help="points per frame drawn from each file (default: the density the model was trained at, "
                             "which weight files and checkpoints record; 2 x sa1's points for a file that does not)")
    parser.add_argument("--reorderings", type=int, default=1,
                        help="average predictions over this many random re-orderings of the input "
                             "(FlowNet3D used 10); 1 = the loader's order")
    parser.add_argument("--scale", type=float, nargs=3, metavar=("SX", "SY", "SZ"), default=None,
                        help="per-axis factors applied to the input clouds (and undone on the predicted flow) "
                             "for data at another scale than FlyingThings3D")
    parser.add_argument("--batch-size", type=int, default=8, help="pairs per forward pass")
    parser.add_argument("--seed", type=int, default=0, help="seed of the point sampling and the re-orderings")
    parser.add_argument("--device", default="auto", help="torch device; auto = cuda if available, else cpu")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--csv", type=Path, default=None,
                        help="also write the table (one row per model/protocol) as CSV")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures and the options as JSON")
    parser.add_argument("--figures", type=Path, default=None, metavar="DIR",
                        help="write a PNG for each of the first --figures-pairs pairs (frames 1 and 2, predicted and "
                             "ground-truth flow as arrows, frame 1 by end-point error; top and front views) and an "
                             "HTML file to open in a browser, the same pair as a 3D scene to turn")
    parser.add_argument("--figures-pairs", type=int, default=4, metavar="N", help="pairs drawn by --figures")
    parser.add_argument("--save-flow", type=Path, default=None, metavar="DIR",
                        help="write pc1, pc2, flow_pred, flow_gt and mask of every pair as DIR/pair-NNNNN.npz "
                             "(the clouds as the model saw them: sampled, centred)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --figures or --save-flow folder")
    return parser


def write_csv(path: Path, rows: list[tuple[str, dict[str, float]]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["row", *METRICS, "samples"])
    for label, s in rows:
        w.writerow([label, *(s[k] for k in METRICS), s["samples"]])
    write_atomic(path, buf.getvalue())


def _check_output_file(path: Path | None, option: str) -> None:
    """An output file option must not name a folder (checked before the evaluation, not after it)."""
    if path is not None and path.is_dir():
        raise ValueError(f"{option} {path} is a folder; give a file name")
    if path is not None and path.parent.exists() and not path.parent.is_dir():
        raise ValueError(f"{option} {path}: {path.parent} is a file, not a folder")


def has_colours(dataset) -> bool:
    """Whether the pairs of `dataset` carry colours (FlowNet3D's FlyingThings3D files; KITTI and
    HPLFlowNet's layout have none, their features are zeros)."""
    return isinstance(getattr(dataset, "dataset", dataset), FlyingThings3D)


class PairOutputs:
    """`on_batch` of `evaluate_model` for `--figures` (the first `figure_pairs` pairs, one PNG each) and
    `--save-flow` (every pair, one `.npz` each), into folders given by `output_folder`."""

    def __init__(self, dataset, figures: Path | None, figure_pairs: int, flows: Path | None):
        self.dataset, self.figures, self.figure_pairs, self.flows = dataset, figures, figure_pairs, flows
        self.drawn = 0

    def _name(self, index: int) -> str:
        files = getattr(self.dataset, "files", None)
        return str(files[index]) if files is not None and index < len(files) else f"pair {index}"

    def __call__(self, batch: dict, pred: torch.Tensor) -> None:
        arrays = {k: batch[k].detach().cpu().numpy() for k in ("pc1", "pc2", "flow", "mask")}
        pred = pred.detach().cpu().double().numpy()
        for b, index in enumerate(np.asarray(batch["index"]).reshape(-1).tolist()):
            pc1, pc2, gt, mask = (arrays[k][b] for k in ("pc1", "pc2", "flow", "mask"))
            if self.flows is not None:
                write_npz(self.flows / f"pair-{index:05d}.npz", {"pc1": pc1, "pc2": pc2, "flow_pred": pred[b].astype(
                    np.float32), "flow_gt": gt, "mask": mask})
            if self.figures is not None and self.drawn < self.figure_pairs:
                write_pair_figure(self.figures / f"pair-{index:05d}.png", pc1, pc2, pred[b], gt, mask,
                                  title=f"pair {index}: {self._name(index)}")
                write_pair_view(self.figures / f"pair-{index:05d}.html", pc1, pc2, pred[b], gt, mask,
                                title=f"pair {index}: {self._name(index)}")
                self.drawn += 1


def main(argv: list[str] | None = None) -> dict:
    """Command-line entry point; returns `{"options": ..., "results": {row label: summary}}`."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        as_int(args.batch_size, "--batch-size", low=1)
        as_int(args.workers, "--workers", low=0)
        as_int(args.reorderings, "--reorderings", low=1)
        if args.npoints is not None:
            as_int(args.npoints, "--npoints", low=1)
        if args.scale is not None:
            for v in args.scale:
                as_positive(v, "--scale")
        _check_output_file(args.csv, "--csv")
        _check_output_file(args.json, "--json")
        as_int(args.figures_pairs, "--figures-pairs", low=1)
        for folder, option in ((args.figures, "--figures"), (args.save_flow, "--save-flow")):
            if folder is not None:
                check_output_folder(folder, args.overwrite, option)
        device = as_device(args.device)
        model = load_model(args.checkpoint, device)    # a shipped name, a .npz or a checkpoint, strictly
        npoints = args.npoints or default_npoints(model)
        dataset = open_dataset(args.data, args.format, npoints=npoints, seed=args.seed, train=False)
        dataset.check()  # every file read once now: a bad file, or too few points for --npoints, named up front
        loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=False,
                                             num_workers=args.workers)
        if model.config.in_channels > 0 and not has_colours(dataset):
            warnings.warn(f"{args.checkpoint} is an rgb model but {args.data} has no colours: it sees zeros as "
                          f"colours, which it never saw in training (its figures say little)", stacklevel=1)
        protocols = PROTOCOLS if args.protocol == "both" else (args.protocol,)
        with contextlib.ExitStack() as outputs:
            figures, flows = (None if folder is None else outputs.enter_context(output_folder(folder, args.overwrite, option))
                              for folder, option in ((args.figures, "--figures"), (args.save_flow, "--save-flow")))
            results = evaluate_model(model, loader, device, protocols, args.reorderings, args.scale, args.seed,
                                     progress=sys.stderr.isatty(),
                                     on_batch=PairOutputs(dataset, figures, args.figures_pairs, flows)
                                     if figures is not None or flows is not None else None)
    except USER_ERRORS as e:
        parser.error(str(e))
    rows = summary_rows(results)
    print(f"{args.checkpoint} on {args.data} ({len(dataset)} pairs, {npoints} points, "
          f"{args.reorderings} ordering(s), scale {args.scale or [1.0, 1.0, 1.0]})")
    print(format_table(rows))
    report = {"options": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "results": dict(rows)}
    try:
        if args.csv is not None:
            write_csv(args.csv, rows)
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(args.json, json.dumps(report, indent=2, allow_nan=True) + "\n")
    except (OSError, ValueError) as e:
        parser.error(str(e))
    return report


if __name__ == "__main__":
    main()
