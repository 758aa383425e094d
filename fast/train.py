"""`python -m fast.train`: train FlowNet3D with the FlowNet3D++ losses.

With no arguments it trains a scaled-down FlowNet3D on the built-in procedural data set
(`fast.data.synthetic`, generated and cached on first use) in a few minutes on 2 CPU cores and ends with a
table of held-out metrics beside the zero-flow baseline. With `--data DIR` (FlowNet3D's processed
FlyingThings3D, or any folder of that format with `train/` and `test/`) the defaults are FlowNet3D's
training recipe, which FlowNet3D++ keeps:

* Adam, learning rate 1e-3, staircase decay x0.7 every 10 epochs (FlowNet3D: every 200k samples,
  about 10 epochs of its 20k pairs), floored at 1e-5 (`--lr-min`: FlowNet3D's `train.py` computes that
  floor but returns the unclipped rate, its `learing_rate` typo, so its rate fell to 4.7e-6 by epoch
  150; `--lr-min 0` reproduces that); batch 16; 2048 points per frame drawn at random
  from the file's 8192, afresh every epoch; 151 epochs; no weight decay, no augmentation.
* BatchNorm momentum following TensorFlow's `bn_decay` schedule, 0.5 -> 0.99 in TF's terms
  (PyTorch momentum 0.5, halved with every learning-rate step, floored at 0.01).
* Xavier-initialised weights (in `fast.flownet3d`).

The loss is selectable: `l2` (the paper's L2, the mean norm of the error), `sql2` (FlowNet3D's
`||error||^2 / 2`, averaged over the valid points where TF averages over all), each optionally plus
`pp` (point-to-plane, Eq. 2, weight 1.3) and `cos` (cosine distance, weight 0.9): `l2+pp+cos` is
FlowNet3D++.

Each run writes `runs/<name>/` (the name made of the data, the input, the loss, the sizes and the seed):
`config.json`, `metrics.csv` (one row per epoch: training loss terms, validation EPE / ACC05 / ACC10 /
ADE / outliers, learning rate, time), `curves.png` (the training loss and the validation EPE beside zero
flow's, per epoch, redrawn after each), TensorBoard scalars (`tensorboard --logdir runs`), and the
checkpoints `last.pt` (every epoch) and `best.pt` (lowest validation EPE) with model, optimiser,
scheduler, step, epoch, configuration and RNG states, each written atomically (a temporary file
renamed into place; a full disk or a kill mid-save leaves the previous file). A run folder is locked
by the process writing it, and a new run refuses a folder that holds a run, so two runs never share
one. `--resume RUN_DIR` continues a run of the same configuration (only `RESUME_OVERRIDES` may
change, `--epochs` only upwards; never a `--dry-run` folder) to the same weights an uninterrupted
run reaches. Under `torchrun --nproc_per_node=N`
the same command trains with DistributedDataParallel (gloo on CPU, nccl on GPU); `--batch-size` stays
the global batch, split over the processes.

This file is the script: parse the command line, build the data, model and optimiser, loop over the
epochs, save. What other code reuses lives in `fast.training` (`config`: `TrainConfig` and the presets;
`batches`: the data; `objective`: the loss terms; `distributed`, `rng`, `allocator`: the processes,
their random state and the allocator setting; `runs`: the run folder, its lock, checkpoints and
resume; `log`: what a run writes), and the metrics and tables in `fast.evaluation`.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from ._cli import USER_ERRORS, ArgumentParser
from .evaluation import PROTOCOLS, evaluate_model, format_table, held_out_line, summarise, summary_rows, verdict
from .training.batches import TrainBatches, build_datasets
from .training.config import PRESETS, QUICK, RESUME_OVERRIDES, TrainConfig, bn_momentum, describe, show
from .training.distributed import Dist, init_distributed, mean_over_processes, set_up_process, sync_buffers
from .training.log import RunLog
from .training.model import build_model
from .training.objective import loss_names, loss_terms
from .training.rng import rng_states, seed_everything
from .training.runs import Position, checkpoint_record, open_run_folder, resume_run, saved_config


# --------------------------------------------------------------------------------------------------
# parse: the command line
# --------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> TrainResult:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
        return train(cfg, resume=args.resume, dry_run=args.dry_run, progress=False if args.no_progress else None)
    except USER_ERRORS as e:
        parser.error(str(e))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="python -m fast.train", description="\n\n".join(__doc__.split("\n\n")[:4]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Defaults are FlowNet3D's recipe; [quick: ...] is what the no-argument run on the built-in "
               "data uses instead (--preset quick; --preset flownet3d = the recipe on the built-in data).")
    parser.add_argument("--preset", choices=("quick", "flownet3d"), default=argparse.SUPPRESS,
                        help="starting values: quick (default without --data: a few minutes on 2 CPU cores) or "
                             "flownet3d (default with --data: FlowNet3D's recipe); explicit options override it")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help=f"continue the run in RUN_DIR from its last.pt with its config.json (only "
                             f"{', '.join('--' + k.replace('_', '-') for k in RESUME_OVERRIDES)} may change, "
                             f"--epochs only upwards; a --dry-run folder is not resumed)")
    parser.add_argument("--dry-run", action="store_true",
                        help="one batch through everything (data, forward, loss, backward, step, validation, "
                             "checkpoint, logs), written to <run name>-dry-run/")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        quick = f" [quick: {show(QUICK[f.name])}]" if f.name in QUICK else ""
        help_text = f"{f.metadata['help']} (default: {show(default)}){quick}"
        kw = dict(default=argparse.SUPPRESS, help=help_text)
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
            continue
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if "nargs" in f.metadata:
            kw["type"] = type(default[0])
            kw["nargs"], kw["metavar"] = f.metadata["nargs"], "N" if kw["type"] is int else "X"
        elif isinstance(default, (int, float)):
            kw["type"], kw["metavar"] = type(default), "N" if isinstance(default, int) else "X"
        else:
            kw["metavar"] = {"data": "DIR", "runs_dir": "DIR", "device": "DEVICE"}.get(f.name, "NAME")
        if "choices" in kw:
            kw.pop("metavar", None)
        parser.add_argument(flag, **kw)
    return parser


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed arguments: preset values, then the options given."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if hasattr(args, f.name)}
    for key in ("sa_npoints", "sa_radii"):
        if key in given:
            given[key] = tuple(given[key])
    if args.resume is not None:
        cfg_path = Path(args.resume) / "config.json"
        if not cfg_path.is_file():
            raise ValueError(f"--resume {args.resume}: no config.json there (not a run folder)")
        if hasattr(args, "preset"):
            raise ValueError("--preset cannot be combined with --resume (the run folder has its config)")
        fixed = sorted(k for k in given if k not in RESUME_OVERRIDES)
        if fixed:
            raise ValueError(f"--resume keeps the run's config; these options cannot change: "
                             f"{', '.join('--' + k.replace('_', '-') for k in fixed)}")
        return TrainConfig.from_dict({**saved_config(Path(args.resume)), **given})
    preset = getattr(args, "preset", "flownet3d" if "data" in given else "quick")
    if preset == "quick" and not hasattr(args, "preset"):
        print("no --data: the quick run on the built-in synthetic data (a scaled-down FlowNet3D, --preset quick; "
              "see --help)", flush=True)
    return TrainConfig(**{**PRESETS[preset], **given})


# --------------------------------------------------------------------------------------------------
# build, loop, save: `train`, then its steps in the order it takes them
# --------------------------------------------------------------------------------------------------
def train(cfg: TrainConfig, resume: str | os.PathLike | None = None, dry_run: bool = False,
          progress: bool | None = None, build=build_model) -> TrainResult:
    """Train FlowNet3D as `cfg` says (continuing the run folder `resume` if given; see the module
    docstring). `dry_run` takes one batch through everything (data, forward, loss, backward, step,
    validation, checkpoint, logs) into `<name>-dry-run/`. `progress` (default: stderr is a terminal)
    shows a tqdm bar with the loss. `build(cfg, device)` makes the model, its optimiser and schedule
    (`fast.training.model.build_model`; an experiment may wrap the model it returns). Works in a single
    process and under torchrun (DDP)."""
    ctx = init_distributed(cfg)
    threads = set_up_process(cfg, ctx)
    with open_run_folder(cfg, resume, dry_run, main=ctx.main) as run:  # locked until the run ends
        run_dir = run.path
        root, train_set, val_set = build_datasets(cfg, ctx, progress is not False)
        seed_everything(cfg.seed)
        model, optimizer, scheduler = build(cfg, ctx.device)  # same initial weights in every process
        at = resume_run(run_dir / "last.pt", cfg, model, optimizer, scheduler, ctx) if resume is not None else Position()
        net = (DistributedDataParallel(model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
               if ctx.world > 1 else model)  # buffers broadcast from rank 0: DDP's default (its flag warns, deprecated)
        batches = TrainBatches(train_set, cfg, ctx)
        log = RunLog(run_dir, cfg, ctx, at if resume is not None else None, dry_run=dry_run)
        log.say(f"run {run_dir}: {len(train_set)} training / {len(val_set)} held-out pairs from {root}, "
                f"{ctx.world} process(es) on {ctx.device}, {threads} thread(s) each\n{describe(cfg)}")
        progress = sys.stderr.isatty() if progress is None else progress
        history, results = [], None
        for epoch in range(at.epoch, at.epoch + 1) if dry_run else range(at.epoch, cfg.epochs):
            t0 = time.perf_counter()
            lr, momentum = optimizer.param_groups[0]["lr"], bn_momentum(cfg, epoch)
            model.set_bn_momentum(momentum)
            means, n_batches = train_epoch(net, batches.epoch(epoch), optimizer, cfg, ctx, at, log,
                                           progress=progress and ctx.main, one_batch=dry_run)
            train_time = time.perf_counter() - t0
            scheduler.step()
            sync_buffers(model, ctx)
            results = validate(model, val_set, cfg, ctx, max_batches=1 if dry_run else None)
            row = {"epoch": epoch + 1, "step": at.step, "lr": lr, "bn_momentum": momentum,
                   **{f"train_{t}": v for t, v in means.items()}, **_summary_of(results),
                   "train_samples_per_s": n_batches * cfg.batch_size / train_time,
                   "epoch_time_s": time.perf_counter() - t0}
            history.append(row)
            improved = row["val_epe"] < at.best_epe
            at = Position(epoch + 1, at.step, min(at.best_epe, row["val_epe"]))
            log.epoch(row, checkpoint_record(cfg, model, optimizer, scheduler, at, row, rng_states(ctx), dry_run), improved)
        if results is None:  # resumed a finished run: report its final weights
            sync_buffers(model, ctx)
            results = validate(model, val_set, cfg, ctx)
        rows = summary_rows(results, model_label=f"FlowNet3D ({cfg.loss})")
        log.close(f"\n{describe(cfg)}\n{held_out_line(rows, len(val_set), dry_run)}, final weights of {run_dir}:\n"
                  f"{format_table(rows)}\n{verdict(rows)}")
        if ctx.world > 1:
            dist.barrier()
        return TrainResult(run_dir, model, history, rows)


def train_epoch(net, loader, optimizer, cfg: TrainConfig, ctx: Dist, at: Position, log: RunLog,
                progress: bool, one_batch: bool = False) -> tuple[dict[str, float], int]:
    """One pass over `loader` (epoch `at.epoch`), one optimiser step a batch, each counted in
    `at.step` and logged; a non-finite loss stops the run. Returns each loss value's mean over the
    batches and the processes, and the number of batches (`one_batch`: stop after the first)."""
    net.train()
    dtype = next(net.parameters()).dtype
    names = loss_names(cfg)
    sums, n_batches = dict.fromkeys(names, 0.0), 0
    desc = "dry run" if one_batch else f"epoch {at.epoch + 1}/{cfg.epochs}"
    bar = tqdm(loader, desc=desc, unit="batch", leave=False, disable=not progress, dynamic_ncols=True)
    for batch in bar:
        values = train_step(net, _to(batch, ctx.device, dtype), optimizer, cfg)
        at.step += 1
        if not math.isfinite(values["loss"]):
            raise FloatingPointError(f"training loss is {values['loss']} at epoch {at.epoch + 1}, step {at.step}")
        for name in names:
            sums[name] += values[name]
        n_batches += 1
        bar.set_postfix(loss=f"{values['loss']:.4f}")
        log.step(values, at.step)
        if one_batch:
            break
    bar.close()
    return mean_over_processes({name: sums[name] / max(n_batches, 1) for name in names}, ctx), n_batches


def train_step(net, batch: dict, optimizer, cfg: TrainConfig) -> dict[str, float]:
    """Forward, loss, backward and one optimiser step on `batch`; the loss values (`loss_names`)."""
    feats = (batch["feat1"], batch["feat2"]) if cfg.input == "rgb" else (None, None)
    pred = net(batch["pc1"], batch["pc2"], *feats)  # (B, N, 3)
    losses = loss_terms(cfg, batch, pred)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    optimizer.step()
    return {name: float(value.detach()) for name, value in losses.items()}


def _to(batch: dict, device, dtype) -> dict:
    return {k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) if torch.is_tensor(v) else v
            for k, v in batch.items()}


def validate(model, val_set, cfg: TrainConfig, ctx: Dist, max_batches=None) -> dict:
    """Per-sample metrics (model and zero flow, both protocols) over the held-out pairs, each process
    evaluating every `world`-th pair and all of them receiving the union."""
    shard = Subset(val_set, range(ctx.rank, len(val_set), ctx.world)) if ctx.world > 1 else val_set
    loader = DataLoader(shard, batch_size=max(1, cfg.batch_size // ctx.world), shuffle=False,
                        num_workers=cfg.workers)
    results = evaluate_model(model, loader, ctx.device, PROTOCOLS, max_batches=max_batches)
    if ctx.world > 1:
        parts = [None] * ctx.world
        dist.all_gather_object(parts, results)
        results = {who: {p: {k: np.concatenate([r[who][p][k] for r in parts]) for k in d}
                         for p, d in by_p.items()} for who, by_p in parts[0].items()}
    return results


def _summary_of(results: dict) -> dict[str, float]:
    s = summarise(results["model"]["flownet3d"])
    return {"val_epe": s["epe"], "val_acc05": s["acc05"], "val_acc10": s["acc10"], "val_ade": s["ade_deg"],
            "val_outliers": s["outliers"], "val_epe_zero": summarise(results["zero"]["flownet3d"])["epe"]}


@dataclass
class TrainResult:
    """What `train` returns: the run folder, the trained model (unwrapped, on its device), one dict per
    epoch as in metrics.csv, and the final held-out summaries `(label, figures)`."""

    run_dir: Path
    model: torch.nn.Module
    history: list = field(default_factory=list)
    summary: list = field(default_factory=list)


if __name__ == "__main__":
    main()
