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
import csv
import io
import json
import math
import sys
import warnings
import contextlib
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch

from ._checks import as_device, as_int, as_positive
from ._cli import USER_ERRORS, ArgumentParser, DefaultsHelpFormatter
from ._files import check_output_folder, output_folder, reading, write_atomic, write_npz
from .inference import default_npoints, load_model, predict_flow
from .metrics import scene_flow_metrics

PROTOCOLS = ("flownet3d", "hpl")
METRICS = ("epe", "acc05", "acc10", "ade_deg", "outliers")  # the per-sample figures a table shows
# header, scale factor and format of each metric in a printed table (ACC and outliers in percent)
_COLUMNS = {"epe": ("EPE", 1.0, "{:.4f}"), "acc05": ("ACC05 %", 100.0, "{:.2f}"),
            "acc10": ("ACC10 %", 100.0, "{:.2f}"), "ade_deg": ("ADE deg", 1.0, "{:.2f}"),
            "outliers": ("outliers %", 100.0, "{:.2f}")}
CHECKPOINT_KEYS = ("model", "model_config")  # what a checkpoint must hold to be evaluated
FORMATS = ("ft3d", "kitti", "hpl")  # FlowNet3D's FlyingThings3D / KITTI .npz; HPLFlowNet's pc1.npy/pc2.npy folders


# --------------------------------------------------------------------------------------------------
# metrics over a data set
# --------------------------------------------------------------------------------------------------
def _features(batch: dict, model: torch.nn.Module, device) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Frame colours for an `rgb` model, None for an `xyz` one."""
    if model.config.in_channels == 0:
        return None, None
    return batch["feat1"].to(device), batch["feat2"].to(device)


@torch.no_grad()
def evaluate_model(model: torch.nn.Module, loader: Iterable[dict], device=None,
                   protocols: Iterable[str] = PROTOCOLS, reorderings: int = 1, scale=None, seed: int = 0,
                   max_batches: int | None = None, progress: bool = False,
                   on_batch: Callable[[dict, torch.Tensor], object] | None = None) -> dict[str, dict[str, dict]]:
    """Per-sample metrics of `model` and of the zero-flow baseline over the batches of `loader`.

    Returns `{"model": {protocol: {metric: (S,) array}}, "zero": {...}}` for the S samples seen, the
    metrics being those of `fast.scene_flow_metrics` (epe, acc05, acc10, ade_deg, outliers, n_points,
    n_moving). The model is put in eval mode (BatchNorm running statistics) and restored afterwards.
    `max_batches` stops early (used by `--dry-run`). Pairs whose mask selects no point are left out
    with a warning (their metrics are undefined). Re-orderings are drawn from a generator seeded
    with `seed`, so an evaluation is repeatable. `on_batch(batch, pred)` is called with each batch as
    loaded and its predicted flow (B, N, 3), for figures and saved flow (`--figures`, `--save-flow`).
    """
    protocols = tuple(protocols)
    for p in protocols:
        if p not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {p!r}")
    if device is None:
        device = next(model.parameters()).device
    generator = torch.Generator().manual_seed(as_int(seed, "seed"))
    dtype = next(model.parameters()).dtype
    was_training = model.training
    model.eval()
    out = {who: {p: {} for p in protocols} for who in ("model", "zero")}
    skipped = 0
    try:
        batches = loader
        if progress:
            from tqdm import tqdm
            batches = tqdm(loader, desc="evaluate", unit="batch", leave=False)
        for i, batch in enumerate(batches):
            if max_batches is not None and i >= max_batches:
                break
            pc1, pc2 = batch["pc1"].to(device, dtype), batch["pc2"].to(device, dtype)  # (B, N, 3)
            gt, mask = batch["flow"].to(device, dtype), batch["mask"].to(device)  # (B, N, 3), (B, N)
            feat1, feat2 = _features(batch, model, device)
            if feat1 is not None:
                feat1, feat2 = feat1.to(dtype), feat2.to(dtype)
            pred = predict_flow(model, pc1, pc2, feat1, feat2, reorderings, scale, generator,
                                npoints=max(pc1.shape[1], pc2.shape[1]))  # (B, N, 3), the clouds as loaded
            if on_batch is not None:
                on_batch(batch, pred)
            keep = mask.any(dim=1)  # (B,): a pair without any valid point has no metrics
            if not bool(keep.all()):
                skipped += int((~keep).sum())
                pred, gt, mask = pred[keep], gt[keep], mask[keep]
                if not bool(keep.any()):
                    continue
            for who, flow in (("model", pred), ("zero", torch.zeros_like(gt))):
                for p in protocols:
                    for key, value in scene_flow_metrics(flow, gt, mask, protocol=p).items():
                        out[who][p].setdefault(key, []).append(value.detach().double().cpu().numpy())
    finally:
        model.train(was_training)
    if skipped:
        warnings.warn(f"left out {skipped} pair(s) whose mask selects no point (their metrics are undefined)",
                      stacklevel=2)
    if not out["model"][protocols[0]]:
        raise ValueError("loader yielded no pair to evaluate (none, or none with a valid point)")
    return {who: {p: {k: np.concatenate(v) for k, v in d.items()} for p, d in by_p.items()}
            for who, by_p in out.items()}


def summarise(per_sample: dict[str, np.ndarray]) -> dict[str, float]:
    """A data set's figures: the mean over samples of each per-sample metric (FlowNet3D's convention).

    Samples where a metric is undefined (ADE of a sample without moving points is NaN) are left out of
    that metric's mean; a metric undefined on every sample stays NaN and prints as `n/a`.
    """
    summary = {}
    for key in METRICS:
        v = np.asarray(per_sample[key], dtype=np.float64)
        ok = np.isfinite(v)
        summary[key] = float(v[ok].mean()) if ok.any() else math.nan
    summary["samples"] = int(len(per_sample["epe"]))
    return summary


def format_table(rows: list[tuple[str, dict[str, float]]]) -> str:
    """A plain-text table with one row per `(label, summary)` and the columns of `METRICS`."""
    header = ["", *(_COLUMNS[k][0] for k in METRICS), "samples"]
    body = [[label, *("n/a" if math.isnan(s[k]) else _COLUMNS[k][2].format(s[k] * _COLUMNS[k][1])
                      for k in METRICS), str(s["samples"])] for label, s in rows]
    widths = [max(len(r[c]) for r in [header, *body]) for c in range(len(header))]
    line = lambda r: "  ".join(x.ljust(w) if c == 0 else x.rjust(w) for c, (x, w) in enumerate(zip(r, widths)))
    return "\n".join([line(header), "  ".join("-" * w for w in widths), *map(line, body)])


def summary_rows(results: dict, model_label: str = "FlowNet3D") -> list[tuple[str, dict[str, float]]]:
    """`(label, summary)` rows of an `evaluate_model` result: the model and zero flow, per protocol."""
    rows = []
    for p in results["model"]:
        rows.append((f"{model_label} [{p}]", summarise(results["model"][p])))
        rows.append((f"zero flow [{p}]", summarise(results["zero"][p])))
    return rows


# --------------------------------------------------------------------------------------------------
# checkpoints and data
# --------------------------------------------------------------------------------------------------
def load_checkpoint(path, map_location="cpu") -> dict:
    """The dictionary saved by `fast.train` at `path`, checked to hold a model and its configuration."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist or is not a file")
    with reading(path, "checkpoint"):  # a truncated or foreign file: say which one, on one line
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in CHECKPOINT_KEYS):
        got = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"checkpoint {path} must be a dict with keys {CHECKPOINT_KEYS} as written by "
                         f"`python -m fast.train`, got {got}")
    return ckpt


def load_state_strict(model: torch.nn.Module, state: dict, source: str = "checkpoint", config: dict | None = None) -> None:
    """`model.load_state_dict(state)` that fails with a `ValueError` listing every missing or unexpected
    key and every shape mismatch (pretrained weights that silently miss layers are a known trap), and,
    for a `FlowNet3D`, every configuration field where the state dict's differs from the model's.

    `config` (a checkpoint's ``model_config``) stands in for the configuration of a state dict written
    before state dicts carried one."""
    from .flownet3d import EXTRA_STATE_KEY

    own = model.state_dict()
    state = dict(state)
    if EXTRA_STATE_KEY in own and EXTRA_STATE_KEY not in state and config is not None:
        state[EXTRA_STATE_KEY] = {"config": dict(config)}
    arrays = lambda d: {k for k in d if k != EXTRA_STATE_KEY}
    missing = sorted(arrays(own) - arrays(state))
    unexpected = sorted(arrays(state) - arrays(own))
    shapes = sorted(f"{k}: {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in arrays(own) & arrays(state) if tuple(state[k].shape) != tuple(own[k].shape))
    if missing or unexpected or shapes:
        raise ValueError(f"{source} does not match the model: missing keys {missing}, unexpected keys "
                         f"{unexpected}, shape mismatches {shapes}")
    try:
        model.load_state_dict(state, strict=True)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def trained_npoints(ckpt: dict) -> int | None:
    """The points per frame the checkpoint's run trained with (its config's `npoints`), None if it does not say."""
    npoints = (ckpt.get("config") or {}).get("npoints")
    return int(npoints) if npoints else None


def model_from_checkpoint(ckpt: dict, source: str = "checkpoint", device="cpu") -> torch.nn.Module:
    """The FlowNet3D described by `ckpt["model_config"]` with the weights `ckpt["model"]`, strictly."""
    from .flownet3d import FlowNet3D, FlowNet3DConfig

    cfg = ckpt["model_config"]
    try:
        model = FlowNet3D(FlowNet3DConfig.from_dict(cfg))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: model_config {cfg} is not a FlowNet3DConfig: {e}") from e
    load_state_strict(model, ckpt["model"], source, config=cfg)
    return model.to(device)


def detect_format(root) -> str:
    """`"hpl"` for HPLFlowNet's layout (folders of `pc1.npy`, `pc2.npy`: `fast.data.hplflownet`), else
    `"ft3d"` or `"kitti"` from the keys of the first `.npz` under `root` (FT3D: `points1`, KITTI: `pos1`)."""
    from .data.hplflownet import is_hpl_folder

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
    from .data import KITTI, FlyingThings3D
    from .data.hplflownet import HPLFlowNet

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
                        help="points per frame drawn from each file (default: the checkpoint's training npoints)")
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
    from .data import FlyingThings3D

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
        from .figures import write_pair_figure
        from .views import write_pair_view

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
