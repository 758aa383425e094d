# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     name: python3
# ---

# %% [markdown]
# # 5. Training: the network's unit of length decides whether it learns
#
# FlowNet3D++ (Sec. 3.1) trains FlowNet3D's network with
#
# $$ \mathcal L = \mathcal L_2 + 1.3\, \mathcal L_{pp} + 0.9\, \mathcal L_{\cos}. $$
#
# This tutorial trains it as `python -m fast.train` with no arguments does (the *quick* preset:
# coordinates only, the loss above, 640 training and 64 held-out pairs of the built-in procedural
# FlyingThings3D-like data, the central half of each image, 256 points a frame, a thinner point
# hierarchy with the paper's layer widths and radii, batch 8, 20 epochs = 1600 optimiser steps), twice
# from the same initial weights on the same batches. The two runs differ in one number, the length
# the network measures in, `length_unit`:
#
# - `length_unit = 1.0`: metres, as FlowNet3D computes;
# - `length_unit = 0.1`: decimetres, the quick preset's. The network computes
#   $u\,f(\mathbf X / u)$ with its radii divided by $u$: an exact change of variables, the same
#   architecture and the same data.
#
# What the project found (`benchmarks/results/plateau.md`): in metres the relative coordinates and
# displacements entering each layer are small beside its normalised features, and the head's first
# outputs (about 1 m) are three times the flow, so the network sits on the *zero-flow plateau*,
# predicting about no motion, for thousands of steps. In decimetres it leaves the plateau within a
# few hundred steps. The figure shows both runs beside zero flow's line; the last cell checks the
# numbers this text quotes against the run.
#
# Full size this takes about 20 minutes of one CPU core (two runs of 1600 steps); `TUTORIAL_SMALL=1`
# runs 3 epochs of 3 steps each, which shows the mechanics only (nothing is learnt in 9 steps).

# %%
import csv
import os
import tempfile
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import torch

from _tutorial import SMALL, check_quoted, pick, save, table
from fast.data.synthetic import generate
from fast.train import train
from fast.training.batches import build_datasets
from fast.training.config import TrainConfig
from fast.training.distributed import init_distributed
from fast.training.objective import loss_terms
from reference import combined_loss, scene_flow_metrics

runs_dir = Path(os.environ.get("TUTORIAL_RUNS") or tempfile.mkdtemp(prefix="flownet3dpp-tutorial05-"))
print("run folders under", runs_dir)

# %% [markdown]
# ## The data
#
# `fast.data.synthetic.generate` writes pairs in FlowNet3D's processed FlyingThings3D format
# (`points1`, `points2`, `color1`, `color2`, `flow`, `valid_mask1`), which `fast.data.FlyingThings3D`
# reads, with the frame-2 normals the point-to-plane term needs (PCA, cached). These are the
# no-argument run's pairs (seed 0, 1024 points a file, `crop=0.5`: the central half of each image
# side, four times denser than the whole view, so that neighbouring points lie closer than the flow
# is long); FlowNet3D's files hold 8192 points, of which it draws 2048.

# %%
n_train, n_test, file_points = pick(640, 24), pick(64, 8), pick(1024, 512)
data_dir = generate(runs_dir / "data", n_train, n_test, seed=0, npoints=file_points, crop=0.5)
print(f"{n_train} training and {n_test} held-out pairs of {file_points} points in {data_dir}")

# %% [markdown]
# ## Two runs that differ only in the unit
#
# `TrainConfig` holds every number of a run; its defaults are FlowNet3D's recipe (Adam 1e-3, staircase
# decay x0.7, BatchNorm momentum schedule, batch 16, 2048 points) and `sizes` below are the quick
# preset's. The seed fixes the initial weights and the data order, so both runs start from the same
# network and see the same batches. One torch thread (what the project's ablation ran; a second
# thread changes the order of reductions, and so the trajectory a little).

# %%
sizes = dict(input="xyz", loss="l2+pp+cos", npoints=256, sa_npoints=(128, 64, 16, 8), embedding_k=16,
             batch_size=8, epochs=pick(20, 3), lr_decay_epochs=pick(8, 2))
units = (1.0, 0.1)
runs = {}
for unit in units:
    cfg = TrainConfig(data=str(data_dir), length_unit=unit, workers=0, threads=1, seed=0,
                      runs_dir=str(runs_dir), name=f"unit-{unit:g}", **sizes)
    runs[unit] = train(cfg, progress=False)
history = {unit: result.history for unit, result in runs.items()}
zero_epe = history[1.0][-1]["val_epe_zero"]

# %% [markdown]
# ## What a run folder holds
#
# `config.json`, `metrics.csv` (one row per epoch), TensorBoard scalars and the checkpoints
# `last.pt` / `best.pt`. The CSV is what we plot; it agrees with the history `train` returns.

# %%
csv_rows = {}
for unit, result in runs.items():
    with open(result.run_dir / "metrics.csv") as f:
        csv_rows[unit] = list(csv.DictReader(f))
    print(f"length_unit {unit:g} ->", result.run_dir.name, sorted(p.name for p in result.run_dir.iterdir()))
ratios = {unit: [row["val_epe"] / row["val_epe_zero"] for row in h] for unit, h in history.items()}


def first_below(values, level):
    """The first epoch (1-based) whose value is below `level`, or None."""
    return next((i + 1 for i, v in enumerate(values) if v < level), None)


print(table([(f"{unit:g} m", h[-1]["val_epe"], zero_epe, ratios[unit][-1], min(ratios[unit]),
              str(first_below(ratios[unit], 0.9)), h[-1]["val_acc10"], h[-1]["val_ade"])
             for unit, h in history.items()],
            ("length_unit", "val EPE (m)", "zero flow", "ratio", "best ratio", "epoch < 0.9", "ACC10",
             "ADE (deg)")))

# %% [markdown]
# The metre run never gets below zero flow's EPE: its best epoch is at 1.03 of it and it ends at
# 1.13, its training loss nearly flat from step 320 on (1.31 to 1.20, where the decimetre run's
# falls from 1.19 to 0.60), its angle error near 90 degrees (86 at the end),
# what directions chosen at random score. Its first epochs overshoot (1.9 x zero flow after 80 steps):
# the head's first outputs are about a metre, three times the flow, and the optimiser's steps are
# sized in metres. It sits on the plateau. The decimetre run, the same network and batches, gets below
# 0.9 of zero flow's EPE at epoch 9 and ends at 0.72 (EPE 0.258 m against 0.358 m), its ADE near
# 51 degrees. (This is the no-argument run itself, which ends at 0.2575 on one thread:
# `benchmarks/results/train.md`.) Both are far from FlowNet3D's FlyingThings3D accuracy, which took
# about 190k steps of 2048 points on a GPU.
#
# The total of each run is exactly the paper's weighted sum of its terms, epoch by epoch (the means
# of the batches are linear):

# %%
sum_gap = max(abs(r["train_loss"] - (r["train_l2"] + 1.3 * r["train_pp"] + 0.9 * r["train_cos"]))
              for h in history.values() for r in h)
print(f"max |loss - (L2 + 1.3 L_pp + 0.9 L_cos)| over the epochs: {sum_gap:.2e}")

# %% [markdown]
# ## The loop minimises the reference's equations
#
# The training loop computes its losses with `fast.losses` (PyTorch, autograd). On one held-out pair,
# the decimetre network's prediction scored with `reference.combined_loss` (NumPy, float64, Eq. 2 with
# the nearest neighbour in frame 2 of the warped point) gives the same number, and
# `reference.scene_flow_metrics` the metrics.

# %%
_, _, val_set = build_datasets(cfg, init_distributed(cfg))          # cfg: the decimetre run's
sample = {k: (torch.as_tensor(v)[None] if isinstance(v, np.ndarray) or torch.is_tensor(v) else v)
          for k, v in val_set[0].items()}
model = runs[0.1].model.eval()
with torch.no_grad():
    pred = model(sample["pc1"], sample["pc2"])                       # xyz: coordinates only
    fast_total = float(loss_terms(cfg, sample, pred)["loss"])
np_ = {k: v[0].double().numpy() for k, v in sample.items() if torch.is_tensor(v)}
ref_total = combined_loss(np_["pc1"], pred[0].double().numpy(), np_["flow"], np_["pc2"], np_["normals2"],
                          mask=np_["mask"].astype(bool))
ref_metrics = scene_flow_metrics(pred[0].double().numpy(), np_["flow"], mask=np_["mask"].astype(bool))
print(f"combined loss on one held-out pair: fast {fast_total:.6f}, reference {ref_total:.6f}")
print({k: round(float(v), 4) for k, v in ref_metrics.items()})

# %%
fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
colours = {1.0: "C3", 0.1: "C0"}
for unit, h in history.items():
    steps = [r["step"] for r in h]
    label = f"length_unit {unit:g} ({'metres' if unit == 1.0 else 'decimetres'})"
    axes[0].plot(steps, [r["train_loss"] for r in h], "o-", ms=3, c=colours[unit], label=label)
    axes[1].plot(steps, [r["val_epe"] for r in h], "o-", ms=3, c=colours[unit], label=label)
    axes[2].plot(steps, [r["val_ade"] for r in h], "o-", ms=3, c=colours[unit], label=label)
axes[1].axhline(zero_epe, ls="--", c="0.3", label=f"zero flow ({zero_epe:.3f} m)")
axes[1].axhline(0.9 * zero_epe, ls=":", c="0.5", label="0.9 x zero flow")
axes[2].axhline(90.0, ls="--", c="0.3", label="zero flow (90 deg)")
for ax, title in zip(axes, ("training loss L2 + 1.3 Lpp + 0.9 Lcos", "held-out EPE (m)", "held-out ADE (deg)")):
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("optimiser step")
    ax.legend(fontsize=7)
fig.suptitle(f"XYZ-FlowNet3D++, the no-argument run's recipe ({n_train} pairs, {sizes['npoints']} points, "
             f"batch {sizes['batch_size']}, {sizes['epochs']} epochs): metres against decimetres", y=1.02)
save(fig, "05_training_curves")

# %% [markdown]
# ## The numbers this text quotes
#
# Each value the prose above states, as the full-size run printed it, with the tolerance it is held
# to (a run on another machine or torch build takes a slightly different trajectory). The small run
# learns nothing in 9 steps, so there only the mechanics are checked (by `tests/test_tutorials.py`).

# %%
summary = {"u1_last_ratio": ratios[1.0][-1], "u1_best_ratio": min(ratios[1.0]), "u1_first_ratio": ratios[1.0][0],
           "u1_ade_deg": history[1.0][-1]["val_ade"],
           "u01_first_below_0.9": first_below(ratios[0.1], 0.9), "u01_last_ratio": ratios[0.1][-1],
           "u01_epe": history[0.1][-1]["val_epe"], "u01_ade_deg": history[0.1][-1]["val_ade"],
           "zero_epe": zero_epe}
QUOTED = {"u1_best_ratio": (1.03, 0.03), "u1_last_ratio": (1.13, 0.1), "u1_ade_deg": (86.0, 4.0),
          "u1_first_ratio": (1.9, 0.1), "u01_first_below_0.9": (9, 1), "u01_last_ratio": (0.72, 0.03),
          "u01_epe": (0.258, 0.01), "u01_ade_deg": (51.0, 3.0), "zero_epe": (0.358, 0.001)}
if not SMALL:
    check_quoted(summary, QUOTED)
    assert ratios[1.0][-1] > 0.9 and first_below(ratios[1.0], 0.9) is None   # never off the plateau

results = {"history": history, "csv_rows": csv_rows, "sum_gap": sum_gap, "fast_total": fast_total,
           "ref_total": ref_total, "ref_metrics": {k: float(v) for k, v in ref_metrics.items()}, "sizes": sizes,
           "summary": summary}
print(summary)

# %% [markdown]
# ## Summary
#
# - `fast.train` is a function as well as a command line: a `TrainConfig` in, a run folder and the
#   per-epoch history out; its loss is the reference's combined loss (Eq. 3), term for term.
# - The unit a network measures lengths in is not cosmetic: with the same architecture, data,
#   initial weights and batches, metres leave XYZ-FlowNet3D++ at or above zero flow's EPE for 1600
#   steps and decimetres take it to 0.72 of it.
# - Beating zero flow is the first thing to check in any scene-flow training run; an EPE that looks
#   small can still be the plateau.
#
# ## Exercises
#
# Each exercise is one more 1600-step run (10-25 minutes of a core); drop `1.0` from `units` to train
# the decimetre network alone. Seed 0 is the project's ablation's seed 0 (`benchmarks/results/ablation.md`),
# whose numbers these are.
#
# 1. Set `loss="l2"` in `sizes` (FlowNet3D's loss). You should see the decimetre run end lower, at
#    0.67 of zero flow's EPE (0.239 m), and reach 0.8 of it at epoch 13 against 14: at this budget
#    the cosine term costs more than point-to-plane gains.
# 2. Set `loss="l2+pp"`. You should see it end lowest of the three, at 0.66 of zero flow's EPE
#    (0.235 m), and reach 0.8 of it first, at epoch 10.
# 3. Generate the data with `crop=1.0` (the whole view: points about 0.49 m apart against a 0.33 m
#    flow). You should see the decimetre run get just below 0.9 of zero flow's EPE and no further
#    (`plateau.md`: best 0.879, last 0.907): matching needs clouds denser than the motion is long.
