"""Held-out EPE per epoch of several `fast.train` runs, relative to zero flow, from their metrics CSVs.

    python benchmarks/plot_runs.py benchmarks/results/train_cpu_long_runs.png \
        "rgb l2, 256 pts=benchmarks/results/train_cpu_zf256.csv" ...

Each argument after the output is `label=metrics.csv` (the `metrics.csv` of a run folder, or a copy of
it in benchmarks/results/). The x axis is optimiser steps, so runs of different lengths line up; the
y axis is the run's held-out EPE over zero flow's on the same pairs (1 = no better than predicting no
motion).
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_curve(path: Path) -> tuple[list[int], list[float]]:
    """(steps, val_epe / val_epe_zero) per epoch of a metrics CSV; a clear error for a file that is not one."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    need = {"step", "val_epe", "val_epe_zero"}
    if not rows or not need <= set(rows[0]):
        raise ValueError(f"{path}: not a fast.train metrics CSV (needs columns {sorted(need)})")
    return [int(r["step"]) for r in rows], [float(r["val_epe"]) / float(r["val_epe_zero"]) for r in rows]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("runs", nargs="+", help="label=metrics.csv")
    a = p.parse_args(argv)
    curves = []
    for item in a.runs:
        label, sep, path = item.rpartition("=")
        if not sep or not label:
            p.error(f"runs: expected label=metrics.csv, got {item!r}")
        curves.append((label, *read_curve(Path(path))))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    for label, steps, ratio in curves:
        ax.plot(steps, ratio, marker=".", label=label)
    ax.axhline(1.0, color="0.4", lw=1, ls="--", label="zero flow")
    ax.set_xlabel("optimiser steps (batch 8)")
    ax.set_ylabel("held-out EPE / zero flow's EPE")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
