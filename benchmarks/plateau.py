"""Where FlowNet3D's zero-flow plateau comes from: the network's unit of length, with and without.

`python -m fast.train` on the built-in data used to end worse than predicting no motion: the whole
network sat at zero flow's EPE for thousands of optimiser steps (`learnability.md`). This trains the
same network on the same built-in pairs (the data and hierarchy of the earlier quick preset, `xyz`, loss `l2`,
batch 8, Adam 1e-3) in several variants and seeds, evaluates the held-out EPE after every epoch of
20 steps, and reports how many steps each needs to get below 0.9 and 0.8 times zero flow's EPE.

The variants change one thing each, written as ``u`` (`FlowNet3DConfig.length_unit`: the network
computes on ``X / u`` with radii ``/ u`` and returns ``u`` times its head's output) and an extra
factor ``s`` on the returned flow, so that the two halves of the change of unit come apart:

- ``TF (u = 1)``: FlowNet3D as TensorFlow trains it, lengths in metres;
- ``u = 0.1`` and others: the change of unit;
- ``inputs only``: ``u = 0.1``, ``s = 10``: coordinates and displacements ten times larger against
  the features, the head's output taken as the flow in metres as before;
- ``output only``: ``u = 1``, ``s = 0.1``: the head's output divided by ten, the inputs as before.

    python benchmarks/plateau.py                             # all variants, seeds 0 1 2, 30 epochs
    python benchmarks/plateau.py --variants tf u0.1 --seeds 0 --epochs 10 --out /tmp/p.md
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch


from fast.train import train  # noqa: E402
from fast.training.config import TrainConfig  # noqa: E402
from fast.training.model import build_model  # noqa: E402
from _results import write_keeping_findings  # noqa: E402 (benchmarks/_results.py, beside this script)

ROOT = Path(__file__).resolve().parent
#: the data and hierarchy of the earlier quick preset, on which the plateau was first measured
DATA = dict(synthetic_train=160, synthetic_test=32, synthetic_points=1024, npoints=256, sa_npoints=(128, 64, 16, 8),
            embedding_k=16, batch_size=8, workers=0)
#: name -> (length unit u, factor s on the returned flow, label)
VARIANTS = {
    "tf": (1.0, 1.0, "TF (u = 1)"),
    "u0.1": (0.1, 1.0, "u = 0.1"),
    "u0.33": (0.33, 1.0, "u = 0.33 (about the mean flow)"),
    "u0.033": (1 / 30, 1.0, "u = 0.033"),
    "inputs": (0.1, 10.0, "inputs only (u = 0.1, s = 10)"),
    "output": (1.0, 0.1, "output only (u = 1, s = 0.1)"),
}


class Scaled(torch.nn.Module):
    """``s`` times a model's flow; attributes (config, BatchNorm helpers) pass through."""

    def __init__(self, net: torch.nn.Module, s: float):
        super().__init__()
        self.net, self.s = net, s

    def forward(self, *args):
        return self.net(*args) * self.s

    def __getattr__(self, name):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self.net, name)


def run(variant: str, seed: int, epochs: int, runs_dir: Path, threads: int) -> dict:
    u, s, _ = VARIANTS[variant]
    cfg = TrainConfig(**{**DATA, "input": "xyz", "loss": "l2", "length_unit": u, "epochs": epochs,
                         "lr_decay_epochs": 10, "seed": seed, "threads": threads,
                         "runs_dir": str(runs_dir), "name": f"{variant}-s{seed}"})

    def scaled(cfg, device):
        model, opt, sched = build_model(cfg, device)
        return Scaled(model, s), opt, sched
    t0 = time.perf_counter()
    train(cfg, progress=False, build=scaled if s != 1.0 else build_model)
    with open(runs_dir / cfg.name / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    ratio = [float(r["val_epe"]) / float(r["val_epe_zero"]) for r in rows]
    steps = [int(r["step"]) for r in rows]

    def first_below(x):
        return next((st for st, q in zip(steps, ratio) if q < x), None)

    return dict(variant=variant, seed=seed, ratio=ratio, steps=steps, below_0_9=first_below(0.9),
                below_0_8=first_below(0.8), best=min(ratio), last=ratio[-1], seconds=time.perf_counter() - t0)


def write(path: Path, results: list[dict], args) -> None:
    lines = ["# The zero-flow plateau and the network's unit of length", "",
             f"Command: `python benchmarks/plateau.py {' '.join(sys.argv[1:])}`".rstrip() + "  ",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, torch "
             f"{torch.__version__}, {args.threads} thread(s) a run.  ",
             "Data and network: the earlier quick preset's (built-in synthetic pairs: "
             f"{DATA['synthetic_train']} training, {DATA['synthetic_test']} held-out, "
             f"{DATA['npoints']} points a frame; sa npoints 128 64 16 8, embedding k 16), `xyz`, "
             "loss `l2`, batch 8, Adam 1e-3 (x0.7 every 10 epochs), held-out EPE after each epoch of 20 steps.",
             "", "Held-out EPE over zero flow's (below 1: better than predicting no motion); the first step "
             "at which it is below 0.9 and 0.8 (`-`: not within the run):", "",
             "| variant | seed | < 0.9 at step | < 0.8 at step | best | last | seconds |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        lines.append(f"| {VARIANTS[r['variant']][2]} | {r['seed']} | {r['below_0_9'] or '-'} | "
                     f"{r['below_0_8'] or '-'} | {r['best']:.3f} | {r['last']:.3f} | {r['seconds']:.0f} |")
    lines += ["", "Per epoch (ratio to zero flow), for plotting: `" + path.with_suffix(".json").name + "`.", ""]
    path.with_suffix(".json").write_text(json.dumps(results, indent=1))
    write_keeping_findings(path, lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "plateau.md")
    ap.add_argument("--runs-dir", type=Path, default=None, help="keep the run folders here (default: a temporary folder)")
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        runs_dir = args.runs_dir or Path(tmp)
        for variant in args.variants:
            for seed in args.seeds:
                r = run(variant, seed, args.epochs, runs_dir, args.threads)
                results.append(r)
                print(f"{VARIANTS[variant][2]} seed {seed}: < 0.8 at {r['below_0_8']}, best {r['best']:.3f}, "
                      f"last {r['last']:.3f}, {r['seconds']:.0f} s", flush=True)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                write(args.out, results, args)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
