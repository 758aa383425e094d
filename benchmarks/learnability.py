"""How fast FlowNet3D's parts learn the easiest scene flow there is: one translation per pair.

Why a few-minute CPU run does not beat zero flow (`benchmarks/results/train.md`) is a question
about the network, not the data, and this measures it. Each pair is a frame-1 cloud of the built-in
synthetic data (`fast.data.synthetic`) and the same cloud translated by `t`, in the same point order:
farthest point sampling and ball query are translation-invariant, so both frames pick the same
points at every level and every point has its exact correspondent. The flow is `t` at every point,
`t` a random direction times a length uniform in 0.1-0.6 m (about the built-in data's mean flow).
Three probes, each trained from scratch with FlowNet3D's recipe (Adam 1e-3, l2 loss, batch 8,
Xavier init, BatchNorm momentum 0.5), on the quick preset's hierarchy (`FlowNet3DConfig.small`,
`xyz` input):

- `embedding, displacements only`: sa1 and sa2 of both frames, the flow embedding with the frames'
  features replaced by zeros (it sees `x2_j - x1_i` alone), and a regression head
  (`FlowHead`: 128, then 3) on the embedding at the level-2 points;
- `embedding, with features`: the same with the features (FlowNet3D's embedding);
- `FlowNet3D`: the whole network, flow at every input point.

For each, the mean training EPE over windows of steps against zero flow's on the same batches (in
training mode: no running statistics involved), and at the end the held-out EPE (eval mode) on
the test clouds. It writes `benchmarks/results/learnability.md`, keeping what an earlier file holds
from its "## Findings" heading on (written by hand).

    python benchmarks/learnability.py                  # 600 steps per probe, 1 thread: ~10 min
    python benchmarks/learnability.py --steps 100 --out /tmp/l.md
    python benchmarks/learnability.py --probes 2 --steps 6000 --window 500 \\
        --out benchmarks/results/learnability_flownet3d_long.md   # the whole network alone, longer
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch


from _results import write_keeping_findings  # noqa: E402 (benchmarks/_results.py, beside this script)
from fast.data import FlyingThings3D  # noqa: E402
from fast.flownet3d import FlowHead, FlowNet3D  # noqa: E402
from fast.data.synthetic import builtin_dataset  # noqa: E402
from fast.training.allocator import keep_freed_memory  # noqa: E402
from reference.flownet3d_config import FlowNet3DConfig  # noqa: E402

ROOT = Path(__file__).resolve().parent
PROBES = ("embedding, displacements only", "embedding, with features", "FlowNet3D")


def translated_pairs(clouds: list[torch.Tensor], rng: np.random.Generator):
    """`(pc1, pc2, t)`: `pc1`, `pc2 = pc1 + t` `(B, N, 3)` in the same order, `t (B, 1, 3)` the flow of every point."""
    t = rng.normal(size=(len(clouds), 3))
    t *= rng.uniform(0.1, 0.6, size=(len(clouds), 1)) / np.linalg.norm(t, axis=1, keepdims=True)
    pc1 = torch.stack(clouds)
    t = torch.from_numpy(t).to(pc1.dtype)[:, None, :]  # (B, 1, 3)
    return pc1, pc1 + t, t


class Probe(torch.nn.Module):
    """One of `PROBES` on a fresh `FlowNet3D`; `forward(pc1, pc2)` returns the predicted flow: at the
    level-2 points for the embedding probes, at every point of `pc1` for the whole network."""

    def __init__(self, kind: str, config: FlowNet3DConfig):
        super().__init__()
        self.kind, self.net = kind, FlowNet3D(config)
        c = config
        self.head = None if kind == "FlowNet3D" else FlowHead(self.net.embedding.out_channels, (128,),
                                                              c.bn_eps, c.bn_momentum)

    def forward(self, pc1, pc2):
        if self.head is None:
            return self.net(pc1, pc2)
        _, _, x1, f1, x2, f2 = self.net._encode(pc1, pc2, None, None)  # level 2 of both frames, as FlowNet3D
        if self.kind == "embedding, displacements only":
            f1, f2 = torch.zeros_like(f1), torch.zeros_like(f2)
        return self.head(self.net.embedding(x1, x2, f1, f2))  # (B, M, 3): the flow of the level-2 points


def run_probe(kind: str, train: list, test: list, steps: int, window: int, seed: int) -> dict:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    probe = Probe(kind, FlowNet3DConfig.small(features="xyz"))
    opt = torch.optim.Adam(probe.parameters(), 1e-3)
    test_batch = translated_pairs(test, np.random.default_rng(seed + 1))
    rows, hist, t0 = [], [], time.perf_counter()
    for step in range(1, steps + 1):
        pc1, pc2, t = translated_pairs([train[i] for i in rng.choice(len(train), 8, replace=False)], rng)
        pred = probe(pc1, pc2)
        gt = t.expand_as(pred)  # the translation, at whichever points the probe predicts
        loss = torch.linalg.vector_norm(pred - gt, dim=-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        hist.append((loss.item(), torch.linalg.vector_norm(gt, dim=-1).mean().item()))
        if step % window == 0:
            h = np.array(hist[-window:])
            rows.append((step - window + 1, step, h[:, 0].mean(), h[:, 1].mean()))
    probe.eval()
    with torch.no_grad():
        pred = probe(test_batch[0], test_batch[1])
    gt = test_batch[2].expand_as(pred)
    held = torch.linalg.vector_norm(pred - gt, dim=-1).mean().item()
    zero = torch.linalg.vector_norm(gt, dim=-1).mean().item()
    return dict(rows=rows, held_out=held, held_out_zero=zero, seconds=time.perf_counter() - t0)


def write(path: Path, results: dict, args, n_train: int, n_test: int) -> None:
    probes = list(results)
    lines = ["# How fast FlowNet3D's parts learn one translation per pair", "",
             f"Command: `python benchmarks/learnability.py {' '.join(sys.argv[1:])}`".rstrip() + "  ",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, torch "
             f"{torch.__version__}, {torch.get_num_threads()} thread(s); seed {args.seed}.  ",
             f"Data: frame-1 clouds of the built-in synthetic set ({n_train} training, {n_test} held-out pairs, "
             f"{args.points} points drawn a frame), frame 2 = frame 1 + t in the same order, |t| uniform "
             "in 0.1-0.6 m, random direction. Hierarchy of `FlowNet3DConfig.small` (sa npoints 128 64 16 8, "
             "embedding k 16), `xyz` input, Adam 1e-3, l2 loss, batch 8. See the module docstring.", "",
             "Mean training EPE (m) over each window of steps, and the ratio to zero flow's on the same "
             "batches (below 1: better than predicting no motion):", "",
             "| steps | " + " | ".join(probes) + " |", "| --- |" + " ---: |" * len(probes)]
    for i, (s0, s1, _, _) in enumerate(results[probes[0]]["rows"]):
        cells = []
        for kind in probes:
            _, _, epe, zero = results[kind]["rows"][i]
            cells.append(f"{epe:.3f} ({epe / zero:.2f})")
        lines.append(f"| {s0}-{s1} | " + " | ".join(cells) + " |")
    lines.append("| held-out, eval mode | " + " | ".join(
        f"{results[k]['held_out']:.3f} ({results[k]['held_out'] / results[k]['held_out_zero']:.2f})"
        for k in probes) + " |")
    lines.append("| seconds | " + " | ".join(f"{results[k]['seconds']:.0f}" for k in probes) + " |")
    lines.append("")
    write_keeping_findings(path, lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=600, help="optimiser steps per probe")
    ap.add_argument("--window", type=int, default=100, help="steps averaged per row")
    ap.add_argument("--points", type=int, default=256, help="points drawn from each stored frame")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probes", default=",".join(str(i) for i in range(len(PROBES))),
                    help="comma-separated probe numbers: " + ", ".join(f"{i} {k}" for i, k in enumerate(PROBES)))
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "learnability.md")
    args = ap.parse_args(argv)
    if args.steps < args.window or args.window < 1:
        raise SystemExit("--steps must be at least --window, and --window at least 1")
    try:
        chosen = [PROBES[int(i)] for i in args.probes.split(",")]
    except (ValueError, IndexError):
        raise SystemExit(f"--probes {args.probes!r}: comma-separated numbers from 0 to {len(PROBES) - 1}") from None
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    root = builtin_dataset(n_train=160, n_test=32, seed=0, npoints=1024)  # the quick run's data
    train_set = FlyingThings3D(root, npoints=args.points, train=True, seed=args.seed)
    test_set = FlyingThings3D(root, npoints=args.points, train=False, seed=args.seed)
    train = [train_set[i]["pc1"] for i in range(len(train_set))]
    test = [test_set[i]["pc1"] for i in range(len(test_set))]
    results = {}
    for kind in chosen:
        results[kind] = run_probe(kind, train, test, args.steps, args.window, args.seed)
        r = results[kind]
        print(f"{kind}: last window EPE {r['rows'][-1][2]:.3f} (zero {r['rows'][-1][3]:.3f}), held-out "
              f"{r['held_out']:.3f} (zero {r['held_out_zero']:.3f}), {r['seconds']:.0f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write(args.out, results, args, len(train), len(test))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
