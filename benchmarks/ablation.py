"""Reproduce the loss ablation of FlowNet3D++ (paper Tables 4 and 5) on the built-in synthetic data.

Trains FlowNet3D with `l2`, `l2+pp`, `l2+cos` and `l2+pp+cos` with the no-argument run's recipe
(`python -m fast.train`'s quick preset: `xyz`, the built-in data, `--length-unit 0.1`), several seeds
each; evaluates the final checkpoint (`last.pt`, not the best on the test split: that
would select on the test data) on the held-out split and on KITTI converted from
`../shared/data/kitti_sf2015` by `python -m fast.data.prepare_kitti`; writes

- `benchmarks/results/ablation.md`: mean +/- std over seeds per loss, the paper's numbers beside them,
  the machine, the wall time and the exact command;
- `benchmarks/results/ablation_val_epe_xyz.png`: held-out EPE over zero flow's per epoch, each seed and
  the mean per loss, with zero flow's line.

Whether `l2+pp+cos` beats `l2` "beyond the seed spread" is read two ways: the two losses' ranges over
seeds do not overlap, and Welch's t statistic of the difference of means is above 2.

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
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
from _results import machine  # noqa: E402 (benchmarks/_results.py, beside this script)
from fast.training.config import QUICK, TrainConfig  # noqa: E402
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
    p.add_argument("--epochs", type=int, default=QUICK["epochs"])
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
        cmd = base + ["--preset", "quick", "--input", args.input, "--loss", loss, "--seed", str(seed),
                      "--epochs", str(args.epochs), "--runs-dir", str(args.runs_dir), "--name", name,
                      *shlex.split(args.extra)]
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
    keys = ("synthetic_train", "synthetic_test", "synthetic_crop", "npoints", "sa_npoints", "embedding_k",
            "length_unit", "batch_size", "lr", "lr_decay", "lr_decay_epochs", "input")
    return ", ".join(f"{k} {cfg[k]}" for k in keys if k in cfg) + " (the paper's layer widths and radii)"


def mean_std(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{v.mean():.4f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.4f}"


def pct(values) -> str:
    v = 100 * np.asarray(values, dtype=float)
    return f"{v.mean():.2f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.2f}"


def plot(ratios: dict, path: Path) -> None:
    """Held-out EPE over zero flow's per epoch: each seed thin, the mean per loss thick, zero flow at 1."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, (loss, runs) in enumerate(ratios.items()):
        colour = f"C{i}"
        n = min(len(r) for r in runs)
        a = np.array([r[:n] for r in runs])
        ep = np.arange(1, n + 1)
        for r in a:
            ax.plot(ep, r, color=colour, lw=0.7, alpha=0.45)
        ax.plot(ep, a.mean(0), color=colour, lw=2.2, label=f"{loss} (mean of {len(runs)} seeds)")
    ax.axhline(1.0, color="k", ls="--", lw=1.2, label="zero flow")
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
    ax.set_ylabel("held-out EPE / zero flow's EPE")
    ax.set_title("Loss ablation on the built-in synthetic data (xyz): thin lines are single seeds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def welch_t(a, b) -> float:
    """Welch's t statistic of mean(a) - mean(b) (inf where both spreads are zero)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b)) if min(len(a), len(b)) > 1 else 0.0
    return float((a.mean() - b.mean()) / se) if se > 0 else float("inf") * np.sign(a.mean() - b.mean())


def compare(table: dict, a: str, b: str) -> list[str]:
    """Per metric: does loss ``a`` beat ``b`` beyond the seed spread (ranges apart, |t| > 2)?"""
    out = ["| metric | " + a + " | " + b + " | better | ranges apart | Welch t | beyond the seed spread |",
           "| --- | --- | --- | --- | --- | ---: | --- |"]
    for key, label, higher in (("epe", "EPE (m)", False), ("acc05", "ACC(0.05)", True), ("acc10", "ACC(0.10)", True),
                               ("ade_deg", "ADE (deg)", False)):
        va = [r["model"][key] for r in table[a]]
        vb = [r["model"][key] for r in table[b]]
        fmt = pct if key.startswith("acc") else mean_std
        better = a if (np.mean(va) > np.mean(vb)) == higher else b
        apart = max(va) < min(vb) or max(vb) < min(va)
        t = welch_t(va, vb)
        out.append(f"| {label} | {fmt(va)} | {fmt(vb)} | {better} | {'yes' if apart else 'no'} | {t:.2f} | "
                   f"{'yes' if apart and abs(t) > 2 else 'no'} |")
    return out


def first_below(ratio: list, x: float):
    return next((i + 1 for i, q in enumerate(ratio) if q < x), None)


def main(argv=None) -> None:
    args = parse_args(argv)
    t_start = time.time()
    from _results import write_keeping_findings  # benchmarks/_results.py, beside this script
    from fast.data.synthetic import builtin_dataset

    preset = TrainConfig(**QUICK)
    data = builtin_dataset(n_train=preset.synthetic_train, n_test=preset.synthetic_test, seed=0,
                           npoints=preset.synthetic_points, progress=False, crop=preset.synthetic_crop)
    kitti = None
    if KITTI_RAW.exists():
        kitti = args.runs_dir / "kitti"
        if not any(kitti.glob("*.npz")):
            run([sys.executable, "-m", "fast.data.prepare_kitti", str(KITTI_RAW), str(kitti)])
    jobs = [(loss, seed) for seed in args.seeds for loss in args.losses]
    print(f"{len(jobs)} runs on {data}", flush=True)
    finished = lambda d: (d / "metrics.csv").exists() and len(read_csv(d / "metrics.csv")) >= args.epochs  # noqa: E731
    if args.report_only:
        dirs = {j: args.runs_dir / f"{args.input}-{j[0]}-s{j[1]}" for j in jobs}
        dirs = {j: d for j, d in dirs.items() if finished(d)}
        if not dirs:
            raise SystemExit("no finished runs to report on")
    else:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            dirs = dict(zip(jobs, pool.map(lambda j: train_one(args, data, *j), jobs)))
    losses = [loss for loss in args.losses if any(j[0] == loss for j in dirs)]
    seeds = sorted({s for _, s in dirs})

    table, kitti_table, ratios, per_seed = {}, {}, {}, []
    for (loss, seed), d in sorted(dirs.items(), key=lambda kv: (losses.index(kv[0][0]), kv[0][1])):
        hist = read_csv(d / "metrics.csv")
        ratio = [float(r["val_epe"]) / float(r["val_epe_zero"]) for r in hist]
        ratios.setdefault(loss, []).append(ratio)
        result = evaluate(d, data, "ft3d", "test")
        table.setdefault(loss, []).append(result)
        m = result["model"]
        per_seed.append(f"| {loss} | {seed} | {m['epe']:.4f} | {100 * m['acc05']:.2f} | {100 * m['acc10']:.2f} | "
                        f"{m['ade_deg']:.2f} | {first_below(ratio, 0.9) or '-'} | {first_below(ratio, 0.8) or '-'} | "
                        f"{min(ratio):.3f} |")
        if kitti is not None:
            kitti_table.setdefault(loss, []).append(evaluate(d, kitti, "kitti", "kitti"))
    wall = time.time() - t_start

    args.out.mkdir(parents=True, exist_ok=True)
    fig = args.out / f"ablation_val_epe_{args.input}.png"
    plot(ratios, fig)
    zero = table[losses[0]][0]["zero"]
    lines = [
        f"# Loss ablation (paper Tables 4 and 5) on the built-in synthetic data, `{args.input}` input",
        "",
        f"Command: `python benchmarks/ablation.py {shlex.join(argv if argv is not None else sys.argv[1:])}`".replace(" `", "`")
        .replace("py`", "py `") + "  ",
        f"Machine: {machine()}  ",
        f"Wall time: {wall / 60:.1f} min for {len(dirs)} runs ({args.jobs} at a time, one thread each; "
        "the machine was shared with other work, so the times are loose)  ",
        f"Recipe: `python -m fast.train --loss LOSS --seed SEED` (the quick preset), {args.epochs} epochs; "
        f"from the runs' config.json: {run_config(dirs)}. Seeds {seeds}.",
        "",
        "Scaled down from the paper (2048 points, ~20k FlyingThings3D pairs, 150 epochs) to fit a 2-core CPU: "
        "the absolute numbers are not comparable with the paper's, only the differences between losses.",
        "",
        "## Held-out synthetic pairs (final checkpoint, FlowNet3D protocol; mean ± std over seeds)",
        "",
        "| loss | seeds | ACC(0.05) % | ACC(0.10) % | EPE (m) | ADE (deg) | paper ACC05 / ACC10 / EPE / ADE |",
        "| --- | ---: | --- | --- | --- | --- | --- |",
    ]
    for loss in losses:
        m = [r["model"] for r in table[loss]]
        p = PAPER[args.input][loss]
        lines.append(f"| {loss} | {len(m)} | {pct([x['acc05'] for x in m])} | {pct([x['acc10'] for x in m])} | "
                     f"{mean_std([x['epe'] for x in m])} | {mean_std([x['ade_deg'] for x in m])} | "
                     f"{p[0]:.2f} / {p[1]:.2f} / {p[2]:.4f} / {p[3]:.2f} |")
    if zero:
        lines += ["", f"Zero flow on the same pairs: EPE {zero['epe']:.4f} m, ACC(0.05) {100 * zero['acc05']:.2f} %, "
                      f"ACC(0.10) {100 * zero['acc10']:.2f} %."]
    lines += ["", "Per seed (final checkpoint), and the first epoch at which the held-out EPE is below 0.9 and 0.8 "
                  "of zero flow's (the convergence speed the paper's claim is about):", "",
              "| loss | seed | EPE (m) | ACC(0.05) % | ACC(0.10) % | ADE (deg) | epoch < 0.9 | epoch < 0.8 | best ratio |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |", *per_seed]
    if "l2" in table and "l2+pp+cos" in table:
        lines += ["", "## Does `l2+pp+cos` beat `l2` beyond the seed spread?", "", *compare(table, "l2+pp+cos", "l2")]
    if kitti_table:
        lines += ["", "## KITTI (one scene of KITTI Scene Flow 2015, converted by `fast.data.prepare_kitti`; "
                      "a noisy figure)", "",
                  "| loss | outliers % | EPE (m) | ADE (deg) | ACC(0.10) % | paper outliers / EPE / ADE |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for loss in losses:
            m = [r["model"] for r in kitti_table[loss]]
            p = PAPER_KITTI.get(loss)
            ref = f"{p[0]:.2f} / {p[1]:.4f} / {p[2]:.2f}" if p else "-"
            lines.append(f"| {loss} | {pct([x['outliers'] for x in m])} | {mean_std([x['epe'] for x in m])} | "
                         f"{mean_std([x['ade_deg'] for x in m])} | {pct([x['acc10'] for x in m])} | {ref} |")
    lines += ["", "## Convergence", "", f"![held-out EPE over zero flow's per epoch]({fig.name})", "",
              "Mean over seeds of the held-out EPE over zero flow's, per epoch:", "",
              "| loss | " + " | ".join(f"ep {i + 1}" for i in range(args.epochs)) + " |",
              "|" + " --- |" * (args.epochs + 1)]
    for loss in losses:
        n = min(len(r) for r in ratios[loss])
        mean = np.mean([r[:n] for r in ratios[loss]], axis=0)
        lines.append(f"| {loss} | " + " | ".join(f"{v:.3f}" for v in mean) + " |")
    summary = {loss: {k: [r["model"][k] for r in table[loss]] for k in METRICS} for loss in losses}
    (args.out / f"ablation_{args.input}.json").write_text(json.dumps(
        {"test": summary, "kitti": {k: [r["model"] for r in v] for k, v in kitti_table.items()},
         "ratios": ratios, "seeds": seeds, "wall_s": wall}, indent=1) + "\n")
    md = args.out / ("ablation.md" if args.input == "xyz" else f"ablation_{args.input}.md")
    write_keeping_findings(md, lines + [""])   # the hand-written reading (## Findings ...) is kept
    print(md.read_text())


if __name__ == "__main__":
    main()
