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
# # 5. Training: the combined loss against L2 alone
#
# FlowNet3D++'s claim (Sec. 3.1 and 4) is that adding the point-to-plane and cosine terms,
#
# $$ \mathcal L = \mathcal L_2 + 1.3\, \mathcal L_{pp} + 0.9\, \mathcal L_{\cos}, $$
#
# improves the flow and "speeds up and stabilises the training procedure". This tutorial trains the
# same network twice from the same initial weights on the same pairs, once with $\mathcal L_2$ alone
# and once with $\mathcal L$, with `fast.train` (the same code as `python -m fast.train`), and plots
# the curves. The data is the built-in procedural FlyingThings3D-like set (`fast.data.synthetic`); the run
# is tiny (a few hundred pairs, a scaled-down point hierarchy), so read the curves as a demonstration
# of the mechanics, not as a reproduction of the paper's table, which took 151-200 epochs on 20k
# FlyingThings3D pairs.

# %%
import csv
import os
import tempfile
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import torch

from _tutorial import pick, save, table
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
# reads, with the frame-2 normals the point-to-plane term needs (PCA, cached). FlowNet3D draws
# 2048 of each file's 8192 points; we store fewer points per file to keep this quick.

# %%
n_train, n_test, file_points = pick(96, 24), pick(16, 8), pick(1024, 512)
data_dir = generate(runs_dir / "data", n_train, n_test, seed=0, npoints=file_points)
print(f"{n_train} training and {n_test} held-out pairs of {file_points} points in {data_dir}")

# %% [markdown]
# ## Two runs that differ only in the loss
#
# `TrainConfig` holds every number of a run; its defaults are FlowNet3D's recipe (Adam 1e-3, staircase
# decay x0.7, BatchNorm momentum schedule, batch 16, 2048 points). We keep the recipe and shrink the
# sizes: fewer and smaller clouds, a thinner point hierarchy (the layer widths stay the paper's),
# and the learning-rate steps compressed. The seed fixes the initial weights and the data order, so
# the two runs start from the same network and see the same batches. One torch thread: at these
# sizes a second one costs more in synchronisation than it saves (and on a busy machine much more).

# %%
sizes = pick(dict(npoints=512, sa_npoints=(256, 64, 16, 8), embedding_k=32, epochs=6, batch_size=16,
                  lr_decay_epochs=3),
             dict(npoints=256, sa_npoints=(128, 64, 16, 8), embedding_k=16, epochs=3, batch_size=8,
                  lr_decay_epochs=2))
runs = {}
for loss in ("l2", "l2+pp+cos"):
    cfg = TrainConfig(data=str(data_dir), loss=loss, workers=0, threads=1, seed=0, runs_dir=str(runs_dir), **sizes)
    runs[loss] = train(cfg, progress=False)

# %% [markdown]
# ## What a run folder holds
#
# `config.json`, `metrics.csv` (one row per epoch), TensorBoard scalars and the checkpoints
# `last.pt` / `best.pt`. The CSV is what we plot; it agrees with the history `train` returns.

# %%
csv_rows = {}
for loss, result in runs.items():
    with open(result.run_dir / "metrics.csv") as f:
        csv_rows[loss] = list(csv.DictReader(f))
    print(loss, "->", result.run_dir.name, sorted(p.name for p in result.run_dir.iterdir()))
history = {loss: result.history for loss, result in runs.items()}
print(table([(loss, h[-1]["train_l2"], h[-1]["val_epe"], h[-1]["val_acc05"], h[-1]["val_ade"], h[-1]["val_epe_zero"])
             for loss, h in history.items()],
            ("loss", "train L2", "val EPE", "val ACC05", "val ADE (deg)", "zero-flow EPE")))

# %% [markdown]
# The total of the combined run is exactly the paper's weighted sum of its terms, epoch by epoch
# (the means of the batches are linear):

# %%
h = history["l2+pp+cos"]
sum_gap = max(abs(r["train_loss"] - (r["train_l2"] + 1.3 * r["train_pp"] + 0.9 * r["train_cos"])) for r in h)
print(f"max |loss - (L2 + 1.3 L_pp + 0.9 L_cos)| over the epochs: {sum_gap:.2e}")

# %% [markdown]
# ## The loop minimises the reference's equations
#
# The training loop computes its losses with `fast.losses` (PyTorch, autograd). On one held-out pair,
# the trained network's prediction scored with `reference.combined_loss` (NumPy, float64, Eq. 2 with the
# nearest neighbour in frame 2 of the warped point) gives the same number, and
# `reference.scene_flow_metrics` the metrics.

# %%
_, _, val_set = build_datasets(cfg, init_distributed(cfg))          # cfg: the combined run's
sample = {k: (torch.as_tensor(v)[None] if isinstance(v, np.ndarray) or torch.is_tensor(v) else v)
          for k, v in val_set[0].items()}
model = runs["l2+pp+cos"].model.eval()
with torch.no_grad():
    pred = model(sample["pc1"], sample["pc2"], sample["feat1"], sample["feat2"])
    fast_total = float(loss_terms(cfg, sample, pred)["loss"])
np_ = {k: v[0].double().numpy() for k, v in sample.items() if torch.is_tensor(v)}
ref_total = combined_loss(np_["pc1"], pred[0].double().numpy(), np_["flow"], np_["pc2"], np_["normals2"],
                          mask=np_["mask"].astype(bool))
ref_metrics = scene_flow_metrics(pred[0].double().numpy(), np_["flow"], mask=np_["mask"].astype(bool))
print(f"combined loss on one held-out pair: fast {fast_total:.6f}, reference {ref_total:.6f}")
print({k: round(float(v), 4) for k, v in ref_metrics.items()})

# %%
fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
for loss, c in (("l2", "C3"), ("l2+pp+cos", "C0")):
    epochs = [r["epoch"] for r in history[loss]]
    axes[0].plot(epochs, [r["train_l2"] for r in history[loss]], "o-", c=c, label=f"trained with {loss}")
    axes[1].plot(epochs, [r["val_epe"] for r in history[loss]], "o-", c=c, label=loss)
    axes[2].plot(epochs, [r["val_ade"] for r in history[loss]], "o-", c=c, label=loss)
axes[1].axhline(history["l2"][0]["val_epe_zero"], ls="--", c="0.5", label="zero flow")
for ax, title in zip(axes, ("training L2 term (m)", "held-out EPE (m)", "held-out ADE (deg)")):
    ax.set_title(title)
    ax.set_xlabel("epoch")
    ax.legend(fontsize=8)
fig.suptitle(f"{n_train} training pairs, {sizes['npoints']} points, {sizes['epochs']} epochs",
             y=1.03)
save(fig, "05_training_curves")

# %%
results = {"history": history, "csv_rows": csv_rows, "sum_gap": sum_gap, "fast_total": fast_total,
           "ref_total": ref_total, "ref_metrics": {k: float(v) for k, v in ref_metrics.items()}, "sizes": sizes}
print({loss: (h[-1]["val_epe"], h[-1]["val_ade"]) for loss, h in history.items()})
