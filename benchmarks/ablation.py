"""Reproduce the loss ablation of FlowNet3D++ (paper Tables 4 and 5) on the built-in synthetic data.

Trains FlowNet3D with `l2`, `l2+pp`, `l2+cos` and `l2+pp+cos` on the same data with the same budget,
several seeds each; evaluates the final checkpoint (`last.pt`, not the best on the test split: that
would select on the test data) on the held-out split and on KITTI converted from
`../shared/data/kitti_sf2015` by `python -m fast.data.prepare_kitti`; writes

- `benchmarks/results/ablation.md`: mean +/- std over seeds per loss, the paper's numbers beside them,
  the machine, the wall time and the exact command;
- `benchmarks/results/ablation_val_epe.png`: validation EPE per epoch, mean and spread over seeds.

Each run is a `python -m fast.train` subprocess in `runs/ablation/<loss>-s<seed>/`; runs already
finished are reused, interrupted ones resumed, so the script can be re-run to completion.

    python benchmarks/ablation.py                      # the committed configuration
    python benchmarks/ablation.py --seeds 0 --epochs 2 --n-train 32 --n-test 8   # a smoke run
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KITTI_RAW = ROOT.parent / "shared" / "data" / "kitti_sf2015"
LOSSES = ("l2", "l2+pp", "l2+cos", "l2+pp+cos")
METRICS = ("acc05", "acc10", "epe", "ade_deg")
#: the paper's Table 4 (xyz) and Table 5 (rgb), 150 epochs on FlyingThings3D: ACC05, ACC10, EPE, ADE
PAPER = {
    "xyz": {"l2": (23.71, 56.05, 0.1705, 22.83), "l2+pp": (27.79, 60.06, 0.1567, 21.96),
            "l2+cos": (25.30, 58.15, 0.1615, 21.17), "l2+pp+cos": (28.22, 60.11, 0.1556, 20.75)},
    "rgb": {"l2": (25.37, 57.85, 0.1694, 22.58), "l2+pp": (28.52, 62.75, 0.1391, 21.74),
            "l2+cos": (26.84, 61.57, 0.1454, 20.96), "l2+pp+cos": (26.05, 60.53, 0.1492, 21.27)},
}
#: the paper's Table 2 (KITTI, xyz models trained on FlyingThings3D): outliers %, EPE, ADE
PAPER_KITTI = {"l2": (7.53, 0.3259, 42.60), "l2+pp+cos": (4.81, 0.2530, 36.86)}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--losses", nargs="+", default=list(LOSSES), choices=LOSSES)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--input", default="xyz", choices=("xyz", "rgb"))
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--n-train", type=int, default=320, help="synthetic training pairs")
    p.add_argument("--n-test", type=int, default=64, help="synthetic held-out pairs")
    p.add_argument("--npoints", type=int, default=512)
    p.add_argument("--jobs", type=int, default=2, help="training processes at once (one thread each)")
    p.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "ablation")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: report on the runs that have finished all their epochs")
    p.add_argument("--extra", default="", help="extra options passed to fast.train, e.g. '--lr-decay-epochs 4'")
    return p.parse_args(argv)


def run(cmd: list[str], log: Path | None = None) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log, "a") if log else open(os.devnull, "w") as out:
        r = subprocess.run(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    if r.returncode:
        raise RuntimeError(f"command failed ({r.returncode}): {shlex.join(cmd)}" + (f"; log: {log}" if log else ""))


def train_one(args, data: Path, loss: str, seed: int) -> Path:
    name = f"{args.input}-{loss}-s{seed}"
    run_dir = args.runs_dir / name
    done = run_dir / "metrics.csv"
    if done.exists() and len(read_csv(done)) >= args.epochs:
        return run_dir
    base = [sys.executable, "-m", "fast.train", "--no-progress", "--threads", "1", "--workers", "0"]
    if (run_dir / "last.pt").exists():
        cmd = base + ["--resume", str(run_dir), "--epochs", str(args.epochs)]
    else:
        cmd = base + ["--preset", "quick", "--data", str(data), "--input", args.input, "--loss", loss,
                      "--seed", str(seed), "--epochs", str(args.epochs), "--npoints", str(args.npoints),
                      "--runs-dir", str(args.runs_dir), "--name", name, *shlex.split(args.extra)]
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    run(cmd, args.runs_dir / f"{name}.log")
    print(f"  trained {name} in {time.time() - t0:.0f} s", flush=True)
    return run_dir


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def evaluate(run_dir: Path, data: Path, fmt: str, tag: str) -> dict:
    out = run_dir / f"eval-{tag}.json"
    if not out.exists():
        run([sys.executable, "-m", "fast.evaluate", str(run_dir / "last.pt"), "--data", str(data), "--format", fmt,
             "--protocol", "flownet3d", "--json", str(out), "--device", "cpu"])
    report = json.loads(out.read_text())
    rows = report["results"]
    label = next(k for k in rows if "zero" not in k.lower())
    return {"model": rows[label], "zero": next((v for k, v in rows.items() if "zero" in k.lower()), None)}


def run_config(dirs: dict) -> str:
    """The settings the runs share, read back from one run's config.json."""
    cfg = json.loads((next(iter(dirs.values())) / "config.json").read_text())
    keys = ("npoints", "sa_npoints", "embedding_k", "batch_size", "lr", "lr_decay", "lr_decay_epochs", "input")
    return ", ".join(f"{k} {cfg[k]}" for k in keys if k in cfg) + " (the paper's layer widths and radii)"


def mean_std(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{v.mean():.4f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.4f}"


def pct(values) -> str:
    v = 100 * np.asarray(values, dtype=float)
    return f"{v.mean():.2f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.2f}"


def machine() -> str:
    cpu = "unknown CPU"
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import torch
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {torch.__version__}"


def plot(curves: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for loss, runs in curves.items():
        n = min(len(r) for r in runs)
        a = np.array([r[:n] for r in runs])
        ep = np.arange(1, n + 1)
        ax.plot(ep, a.mean(0), label=f"{loss} (n={len(runs)})")
        ax.fill_between(ep, a.min(0), a.max(0), alpha=0.2)
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation EPE (m)")
    ax.set_title("FlowNet3D loss ablation on the built-in synthetic data\n(line: mean over seeds, band: min-max)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    args = parse_args(argv)
    t_start = time.time()
    sys.path.insert(0, str(ROOT))
    from benchmarks._results import write_keeping_findings
    from fast.data.synthetic import builtin_dataset

    data = builtin_dataset(cache_dir=args.runs_dir / "data", n_train=args.n_train, n_test=args.n_test, seed=0,
                           progress=False)
    kitti = None
    if KITTI_RAW.exists():
        kitti = args.runs_dir / "kitti"
        if not any(kitti.glob("*.npz")):
            run([sys.executable, "-m", "fast.data.prepare_kitti", str(KITTI_RAW), str(kitti)])
    jobs = [(loss, seed) for seed in args.seeds for loss in args.losses]
    print(f"{len(jobs)} runs on {data}", flush=True)
    if args.report_only:
        finished = lambda d: (d / "metrics.csv").exists() and len(read_csv(d / "metrics.csv")) >= args.epochs  # noqa: E731
        dirs = {j: args.runs_dir / f"{args.input}-{j[0]}-s{j[1]}" for j in jobs}
        dirs = {j: d for j, d in dirs.items() if finished(d)}
        args.seeds = sorted({s for _, s in dirs})
        if not dirs:
            raise SystemExit("no finished runs to report on")
    else:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            dirs = dict(zip(jobs, pool.map(lambda j: train_one(args, data, *j), jobs)))

    table, kitti_table, curves = {}, {}, {}
    for (loss, _seed), d in dirs.items():
        hist = read_csv(d / "metrics.csv")
        curves.setdefault(loss, []).append([float(r["val_epe"]) for r in hist])
        table.setdefault(loss, []).append(evaluate(d, data, "ft3d", "test"))
        if kitti is not None:
            kitti_table.setdefault(loss, []).append(evaluate(d, kitti, "kitti", "kitti"))
    wall = time.time() - t_start

    args.out.mkdir(parents=True, exist_ok=True)
    fig = args.out / f"ablation_val_epe_{args.input}.png"
    plot(curves, fig)
    zero = table[args.losses[0]][0]["zero"]
    lines = [
        f"# Loss ablation (paper Tables 4 and 5) on the built-in synthetic data, `{args.input}` input",
        "",
        f"Command: `python benchmarks/ablation.py {shlex.join(argv if argv is not None else sys.argv[1:])}`  ",
        f"Machine: {machine()}  ",
        f"Wall time: {wall / 60:.1f} min for {len(jobs)} runs ({args.jobs} at a time, one thread each; "
        "the machine was shared with other work, so the times are loose)  ",
        f"Data: built-in procedural FT3D-format set, {args.n_train} training / {args.n_test} held-out pairs "
        f"(seed 0), {args.npoints} points per frame; seeds {args.seeds}; {args.epochs} epochs per run; "
        f"model and schedule (from the runs' config.json): {run_config(dirs)}.",
        "",
        "Scaled down from the paper (2048 points, ~20k FlyingThings3D pairs, 150 epochs) to fit one 2-core session: "
        "the absolute numbers are not comparable with the paper's, only the differences between losses.",
        "",
        f"## Held-out synthetic pairs (final checkpoint, FlowNet3D protocol; mean ± std over {len(args.seeds)} seeds)",
        "",
        "| loss | ACC(0.05) % | ACC(0.10) % | EPE (m) | ADE (deg) | paper ACC05 / ACC10 / EPE / ADE |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for loss in args.losses:
        m = [r["model"] for r in table[loss]]
        p = PAPER[args.input][loss]
        lines.append(f"| {loss} | {pct([x['acc05'] for x in m])} | {pct([x['acc10'] for x in m])} | "
                     f"{mean_std([x['epe'] for x in m])} | {mean_std([x['ade_deg'] for x in m])} | "
                     f"{p[0]:.2f} / {p[1]:.2f} / {p[2]:.4f} / {p[3]:.2f} |")
    if zero:
        lines += ["", f"Zero-flow baseline on the same pairs: EPE {zero['epe']:.4f} m, ACC(0.10) {100 * zero['acc10']:.2f} %."]
    if kitti_table:
        lines += ["", "## KITTI (sample 000002 of ../shared/data/kitti_sf2015, converted by `fast.data.prepare_kitti`; "
                      "one scene, so a noisy figure)", "",
                  "| loss | outliers % | EPE (m) | ADE (deg) | ACC(0.10) % | paper outliers / EPE / ADE |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for loss in args.losses:
            m = [r["model"] for r in kitti_table[loss]]
            p = PAPER_KITTI.get(loss)
            ref = f"{p[0]:.2f} / {p[1]:.4f} / {p[2]:.2f}" if p else "-"
            lines.append(f"| {loss} | {pct([x['outliers'] for x in m])} | {mean_std([x['epe'] for x in m])} | "
                         f"{mean_std([x['ade_deg'] for x in m])} | {pct([x['acc10'] for x in m])} | {ref} |")
    lines += ["", "## Convergence", "",
              "Validation EPE per epoch (held-out split), mean over seeds, and the first epoch at which the mean "
              "drops below 1.1x the best mean EPE of the `l2` runs:", "",
              f"![validation EPE per epoch]({fig.name})", "",
              "| loss | " + " | ".join(f"ep {i + 1}" for i in range(args.epochs)) + " | epoch to 1.1x best l2 |",
              "|" + " --- |" * (args.epochs + 2)]
    target = 1.1 * np.min(np.mean([c[:args.epochs] for c in curves[args.losses[0]]], axis=0))
    for loss in args.losses:
        mean = np.mean([c[:args.epochs] for c in curves[loss]], axis=0)
        hit = np.flatnonzero(mean <= target)
        lines.append(f"| {loss} | " + " | ".join(f"{v:.4f}" for v in mean) + f" | {hit[0] + 1 if hit.size else '-'} |")
    summary = {loss: {k: [r["model"][k] for r in table[loss]] for k in METRICS} for loss in args.losses}
    (args.out / f"ablation_{args.input}.json").write_text(json.dumps(
        {"test": summary, "kitti": {loss: [r["model"] for r in v] for loss, v in kitti_table.items()},
         "curves": curves, "wall_s": wall}, indent=1) + "\n")
    md = args.out / ("ablation.md" if args.input == "xyz" else f"ablation_{args.input}.md")
    write_keeping_findings(md, lines + [""])   # the hand-written reading (## Findings ...) is kept
    print(md.read_text())


if __name__ == "__main__":
    main()
