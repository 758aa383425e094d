"""Training throughput of FlowNet3D against this machine's fp32 matrix-multiply rate.

One run measures, with the same thread count:

1. the machine's fp32 matmul rate (best of several 2048 x 2048 products), the ceiling a network made
   of 1x1 convolutions could reach;
2. the model's FLOPs per training sample, counted by `torch.utils.flop_counter.FlopCounterMode` over a
   real forward + backward (matrix products only: the 1x1 convolutions), beside the nominal forward
   count from the layer table (every neighbour multiplied; `fast.flownet3d` computes the first layer of
   each grouped MLP per point before gathering, so it executes fewer);
3. training throughput: samples/s of full optimiser steps (forward, FlowNet3D++ loss `l2+pp+cos`,
   backward, Adam) on a batch of built-in synthetic pairs held in memory, and separately the time
   `fast.data` takes to load such a batch. Each timed step follows its own matmul measurement (best
   of 3), so that a machine whose load changes during the run gives step and rate of one moment;
   the fraction uses the medians of both. On glibc the steps are timed twice: with the default
   allocator (what `python -m fast.train` gets), then with freed memory kept in the heap
   (`keep_freed_memory`), which spares each large tensor the kernel's page faults and zero-filling;
4. a `torch.profiler` breakdown of one step: matrix products, BatchNorm, and the neighbour searches
   (FPS, ball query, kNN, three-NN, timed as scopes around `fast.flownet3d`'s calls), plus the largest
   remaining operators.

It writes `benchmarks/results/train.md` (machine, command, table), keeping what an earlier file holds
from its "## Findings" heading on (written by hand). The reached fraction is
`FLOPs per sample x samples/s / matmul rate`.

    python benchmarks/train.py                        # the paper's configuration, batch 16, 2048 points
    python benchmarks/train.py --steps 2 --out /tmp/t.md --config quick
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

import fast.flownet3d as fm  # noqa: E402
from _results import write_keeping_findings  # noqa: E402 (benchmarks/_results.py, beside this script)
from fast.losses import cosine_loss, l2_loss, point_to_plane_loss  # noqa: E402
from fast.flownet3d import FlowNet3D, FlowNet3DConfig  # noqa: E402
from fast.training.allocator import keep_freed_memory  # noqa: E402

NEIGHBOUR_OPS = ("farthest_point_sample", "ball_query", "knn", "interpolate_three_nn")
MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::matmul", "aten::linear")


def matmul_gflops(n: int = 2048, repeats: int = 10, dtype=torch.float32, device="cpu") -> float:
    """Best-of-`repeats` rate of an `n x n` product, GFLOP/s (2 n^3 flops each)."""
    a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        t = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def timed_steps(step, steps: int, device) -> tuple[float, float]:
    """(median step seconds, median matmul GFLOP/s) over ``steps`` rounds of a best-of-3 matmul
    measurement followed by one timed step, after one warm-up step."""
    step()
    _sync(device)
    times, rates = [], []
    for _ in range(steps):
        rates.append(matmul_gflops(repeats=3, device=device))
        _sync(device)
        t = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(np.median(rates))


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def analytic_forward_flops(cfg: FlowNet3DConfig, n: int) -> float:
    """Forward FLOPs of the 1x1 convolutions per sample (2 per multiply-add), from the layer table:
    each layer of an MLP applied to R rows costs 2 R C_in C_out."""
    flops = 0.0

    def mlp(rows: int, c_in: int, widths) -> int:
        nonlocal flops
        for c_out in widths:
            flops += 2.0 * rows * c_in * c_out
            c_in = c_out
        return c_in

    m1, m2, m3, m4 = cfg.sa_npoints
    s1, s2, s3, s4 = cfg.sa_nsamples
    c1 = mlp(2 * m1 * s1, 3 + cfg.in_channels, cfg.sa_mlps[0])              # sa1, both frames
    c2 = mlp(2 * m2 * s2, 3 + c1, cfg.sa_mlps[1])                           # sa2, both frames
    ce = mlp(m2 * cfg.embedding_k, 2 * c2 + 3, cfg.embedding_mlp)           # flow embedding
    c3 = mlp(m3 * s3, 3 + ce, cfg.sa_mlps[2])
    c4 = mlp(m4 * s4, 3 + c3, cfg.sa_mlps[3])
    c_up = c4
    for rows, skip, i in ((m3, c3, 0), (m2, c2 + ce, 1), (m1, c1, 2)):      # set-upconv 1..3
        pooled = mlp(rows * cfg.upconv_k, c_up + 3, cfg.upconv_mlps[i])
        c_up = mlp(rows, pooled + skip, cfg.upconv_mlp2s[i])
    c0 = mlp(n, c_up + cfg.in_channels, cfg.fp_mlp)
    ch = mlp(n, c0, cfg.head_mlp)
    mlp(n, ch, (3,))
    return flops


def counted_flops(model, batch, loss_fn) -> tuple[float, float]:
    """(forward, forward + backward) FLOPs of one batch as FlopCounterMode counts them."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fwd:
        pred = model(*batch["inputs"])
    with FlopCounterMode(display=False) as both:
        pred = model(*batch["inputs"])
        loss_fn(batch, pred).backward()
    model.zero_grad(set_to_none=True)
    return float(fwd.get_total_flops()), float(both.get_total_flops())


def make_loss():
    def loss_fn(batch, pred):  # FlowNet3D++: L2 + 1.3 L_pp + 0.9 L_cos
        gt, mask = batch["flow"], batch["mask"]
        return (l2_loss(pred, gt, mask) + 1.3 * point_to_plane_loss(batch["pc1"], pred, batch["pc2"],
                                                                    batch["normals2"], mask)
                + 0.9 * cosine_loss(pred, gt, mask))
    return loss_fn


def load_batch(batch_size: int, npoints: int, device, features: str):
    """A batch of built-in synthetic pairs through `fast.data` (and the time the loading took)."""
    from fast.data import FlyingThings3D
    from fast.data.synthetic import builtin_dataset

    root = builtin_dataset(n_train=batch_size, n_test=1, seed=0, progress=False)
    ds = FlyingThings3D(root, npoints=npoints, train=True, seed=0)
    items = [ds[i] for i in range(batch_size)]  # first pass fills the normals cache
    t = time.perf_counter()
    items = [ds[i] for i in range(batch_size)]
    load_s = time.perf_counter() - t
    batch = {k: torch.stack([it[k] for it in items]).to(device) for k in ("pc1", "pc2", "feat1", "feat2", "flow",
                                                                         "mask", "normals2")}
    feats = (batch["feat1"], batch["feat2"]) if features == "rgb" else ()
    batch["inputs"] = (batch["pc1"], batch["pc2"], *feats)
    return batch, load_s


@contextlib.contextmanager
def neighbour_scopes():
    """Wrap `fast.flownet3d`'s neighbour-search calls in profiler scopes named after them."""
    saved = {name: getattr(fm, name) for name in NEIGHBOUR_OPS}

    def scoped(name, fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            with torch.profiler.record_function(f"neighbours::{name}"):
                return fn(*args, **kwargs)
        return wrapper

    try:
        for name, fn in saved.items():
            setattr(fm, name, scoped(name, fn))
        yield
    finally:
        for name, fn in saved.items():
            setattr(fm, name, fn)


def profile_step(step_fn, device) -> dict:
    """Self time by category over one training step (seconds), and the top other operators."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.device(device).type == "cuda" else [])
    with neighbour_scopes(), profile(activities=acts) as prof:
        step_fn()
        _sync(device)
    events = prof.key_averages()
    use_cuda = torch.device(device).type == "cuda"
    self_time = lambda e: (e.self_device_time_total if use_cuda else e.self_cpu_time_total) / 1e6  # noqa: E731
    total = sum(self_time(e) for e in events if not e.key.startswith("neighbours::"))
    # neighbour scopes: their total time (the scope's own self time is ~0; use cpu_time_total)
    scopes = {e.key.split("::")[1]: e.cpu_time_total / 1e6 for e in events if e.key.startswith("neighbours::")}
    matmul = sum(self_time(e) for e in events if e.key in MATMUL_OPS)
    bn = sum(self_time(e) for e in events if "batch_norm" in e.key)
    others = sorted(((self_time(e), e.key) for e in events
                     if e.key not in MATMUL_OPS and "batch_norm" not in e.key and not e.key.startswith("neighbours::")),
                    reverse=True)[:8]
    return {"total": total, "matmul": matmul, "batch_norm": bn, "neighbours": scopes, "others": others}


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpu = f", {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ""
    return f"{cpu}, {cores} usable cores{gpu}; Python {platform.python_version()}, torch {torch.__version__}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--config", choices=("paper", "quick"), default="paper",
                        help="paper = FlowNet3D's network at 2048 points; quick = fast.train's no-argument run")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--npoints", type=int, default=None, help="points per frame (default: 2048 / quick's 512)")
    parser.add_argument("--features", choices=("rgb", "xyz"), default="rgb")
    parser.add_argument("--steps", type=int, default=3, help="timed optimiser steps (after one warm-up step)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = usable cores)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "train.md")
    args = parser.parse_args(argv)

    threads = args.threads or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    torch.set_num_threads(threads)
    device = torch.device(args.device)
    if args.config == "paper":
        cfg, npoints = FlowNet3DConfig(features=args.features), args.npoints or 2048
    else:
        from fast.training.config import QUICK
        cfg = FlowNet3DConfig(features=args.features, sa_npoints=QUICK["sa_npoints"], embedding_k=QUICK["embedding_k"])
        npoints = args.npoints or QUICK["npoints"]

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rate0 = matmul_gflops(device=device)
    print(f"fp32 matmul 2048^3: {rate0:.1f} GFLOP/s ({threads} threads)", flush=True)
    batch, load_s = load_batch(args.batch_size, npoints, device, args.features)
    torch.manual_seed(0)
    model = FlowNet3D(cfg).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = make_loss()
    fwd_flops, train_flops = counted_flops(model, batch, loss_fn)
    per_sample = train_flops / args.batch_size
    analytic = analytic_forward_flops(cfg, npoints)

    def step():
        opt.zero_grad(set_to_none=True)
        loss_fn(batch, model(*batch["inputs"])).backward()
        opt.step()

    step_s, rate = timed_steps(step, args.steps, device)
    sps = args.batch_size / step_s
    frac = per_sample * sps / (rate * 1e9)
    prof = profile_step(step, device)
    kept = None
    if device.type == "cpu" and keep_freed_memory():
        kept_s, kept_rate = timed_steps(step, args.steps, device)
        kept = (kept_s, args.batch_size / kept_s, per_sample * args.batch_size / kept_s / (kept_rate * 1e9))
    print(f"step {step_s:.2f} s (median of {args.steps}): {sps:.2f} samples/s, {per_sample / 1e9:.2f} GFLOP/sample "
          f"-> {frac:.1%} of the matmul rate", flush=True)
    if kept:
        print(f"freed memory kept: step {kept[0]:.2f} s, {kept[1]:.2f} samples/s -> {kept[2]:.1%}", flush=True)

    cmd = "python benchmarks/train.py" + (" " + " ".join(argv if argv is not None else sys.argv[1:])).rstrip()
    network = "FlowNet3D, TF model_concat_upsa" if args.config == "paper" else "fast.train quick preset"
    pct = lambda x: f"{100 * x / prof['total']:.1f} %"  # noqa: E731
    lines = [
        "# FlowNet3D training throughput",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {machine()}; {threads} torch threads; device {device}; load average when started "
        f"{load:.1f} (other jobs on the machine share its cores).  ",
        f"Configuration: {args.config} network ({network}: "
        f"sa npoints {' '.join(map(str, cfg.sa_npoints))}, embedding k {cfg.embedding_k}), `{args.features}` input, "
        f"{npoints} points per frame, batch {args.batch_size}, loss l2+pp+cos, Adam.",
        *([f"**The machine was busy** (load average {load:.1f} on {os.cpu_count()} cores): rates are measured under "
           f"contention and the fraction is only indicative; rerun on an idle machine.", ""]
          if load > 0.5 * (os.cpu_count() or 1) else []),
        "",
        "| quantity | value |",
        "| --- | --- |",
        f"| fp32 matmul rate (2048 x 2048, before each timed step: median of the best of 3) | {rate:.1f} GFLOP/s "
        f"(best of 10 at the start: {rate0:.1f}) |",
        f"| forward FLOPs per sample (FlopCounterMode) | {fwd_flops / args.batch_size / 1e9:.3f} G |",
        f"| forward FLOPs per sample, nominal (the layer table's 1x1 convs, every neighbour multiplied) | "
        f"{analytic / 1e9:.3f} G |",
        f"| forward + backward FLOPs per sample (FlopCounterMode) | {per_sample / 1e9:.3f} G "
        f"({train_flops / fwd_flops:.2f} x forward) |",
        f"| training step (median of {args.steps}, after 1 warm-up) | {step_s:.3f} s |",
        f"| **training throughput** | **{sps:.2f} samples/s** |",
        f"| **fraction of the matmul rate reached** (executed FLOPs) | **{frac:.1%}** (target >= 40 %) |",
        f"| fraction with the nominal FLOPs (3 x nominal forward) | {3 * analytic * sps / (rate * 1e9):.1%} |",
        *([f"| with freed memory kept in the heap (`keep_freed_memory`, glibc): step, throughput, fraction | "
           f"{kept[0]:.3f} s, {kept[1]:.2f} samples/s, **{kept[2]:.1%}** |"] if kept else []),
        f"| loading one batch through fast.data (normals cached, 1 process) | {load_s:.3f} s "
        f"({load_s / step_s:.1%} of a step) |",
        "",
        f"## Where one step's time goes (torch.profiler, self time, {prof['total']:.3f} s in total)",
        "",
        "| part | time | share |",
        "| --- | --- | --- |",
        f"| matrix products ({', '.join(MATMUL_OPS[:3])}) | {prof['matmul']:.3f} s | {pct(prof['matmul'])} |",
        f"| BatchNorm forward + backward | {prof['batch_norm']:.3f} s | {pct(prof['batch_norm'])} |",
        *(f"| neighbours: {name} (forward, whole call) | {t:.3f} s | {pct(t)} |"
          for name, t in prof["neighbours"].items()),
        "",
        "Largest other operators (self time; gathers, concatenations, max-pools, element-wise work, "
        "including what the neighbour searches run inside):",
        "",
        "| operator | time | share |",
        "| --- | --- | --- |",
        *(f"| `{name}` | {t:.3f} s | {pct(t)} |" for t, name in prof["others"]),
        "",
    ]
    write_keeping_findings(args.out, lines)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
