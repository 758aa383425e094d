"""Pictures of training and of predicted flow, written as PNG through `fast._files.write_atomic`.

* `write_curves`: a run's ``curves.png`` (`python -m fast.train`): the training loss per epoch, and
  the held-out EPE per epoch beside zero flow's, from the rows of its ``metrics.csv``.
* `write_pair_figure`: one pair (`python -m fast.evaluate --figures`): frame 1, frame 2, frame 1
  moved by the predicted flow, frame 1 moved by the ground truth, and frame 1 coloured by end-point
  error, each seen from above (x-z) and from the front (x-y).

Matplotlib's object API with the Agg canvas only: no pyplot state, no display needed.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ._files import write_atomic

MAX_ARROWS = 400  # flow segments drawn per panel (a random subset of the points; all of them is a smudge)


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    return write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=100))


def _column(rows: list[dict], key: str) -> np.ndarray:
    """`key` of every row as floats (rows read back from metrics.csv hold strings; a blank is NaN)."""
    out = []
    for r in rows:
        v = r.get(key, "")
        try:
            out.append(float(v))
        except (TypeError, ValueError):
            out.append(math.nan)
    return np.asarray(out, dtype=np.float64)


def write_curves(path, rows: list[dict], title: str = "") -> Path:
    """``curves.png`` at `path` from metrics rows (`epoch`, `train_loss`, `val_epe`, `val_epe_zero`):
    the training loss per epoch, and the held-out EPE per epoch beside zero flow's. Written atomically."""
    epoch = _column(rows, "epoch")
    fig = _figure(10, 4)
    left, right = fig.subplots(1, 2)
    left.plot(epoch, _column(rows, "train_loss"), "o-", color="tab:blue", label="training loss")
    left.set(xlabel="epoch", ylabel="loss (mean over the epoch's batches)", title="training loss")
    right.plot(epoch, _column(rows, "val_epe"), "o-", color="tab:blue", label="model")
    right.plot(epoch, _column(rows, "val_epe_zero"), "s--", color="tab:gray", label="zero flow")
    right.set(xlabel="epoch", ylabel="EPE (m)", title="held-out end-point error")
    right.legend()
    for ax in (left, right):
        ax.grid(alpha=0.3)
        if len(epoch):
            ax.set_xlim(min(epoch.min(), 1) - 0.5, epoch.max() + 0.5)
        ax.xaxis.get_major_locator().set_params(integer=True)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


# (horizontal axis, vertical axis, name) of each projection of camera coordinates
VIEWS = ((0, 2, "top view (x-z)"), (0, 1, "front view (x-y)"))
_AXIS = "xyz"


def _limits(clouds: list[np.ndarray], a: int, pad: float = 0.03) -> tuple[float, float]:
    lo = min(float(c[:, a].min()) for c in clouds if len(c))
    hi = max(float(c[:, a].max()) for c in clouds if len(c))
    span = max(hi - lo, 1e-6)
    return lo - pad * span, hi + pad * span


def write_pair_figure(path, pc1, pc2, flow_pred, flow_gt, mask=None, title: str = "", seed: int = 0) -> Path:
    """One PNG of a pair: columns frame 1, frame 2, frame 1 + predicted flow, frame 1 + ground truth,
    frame 1 coloured by end-point error (with a colour bar); rows the top (x-z) and front (x-y) views.
    The moved frame 1 is drawn over frame 2 (grey) with segments from a point to where its flow takes it
    (at most `MAX_ARROWS` of them). `mask` (N1,) marks the points with a ground truth (others grey in
    the error panel). Written atomically."""
    from matplotlib.collections import LineCollection

    pc1, pc2 = np.asarray(pc1, np.float64), np.asarray(pc2, np.float64)
    pred, gt = np.asarray(flow_pred, np.float64), np.asarray(flow_gt, np.float64)
    mask = np.ones(len(pc1), bool) if mask is None else np.asarray(mask, bool)
    err = np.linalg.norm(pred - gt, axis=1)
    epe = float(err[mask].mean()) if mask.any() else math.nan
    rng = np.random.default_rng(seed)
    arrows = rng.choice(len(pc1), min(MAX_ARROWS, len(pc1)), replace=False)
    vmax = float(np.percentile(err[mask], 98)) if mask.any() else 1.0
    vmax = vmax if vmax > 0 else 1.0

    fig = _figure(20, 8.5)
    axes = fig.subplots(2, 5)
    dot = dict(s=2, linewidths=0, rasterized=True)
    for row, (h, v, name) in enumerate(VIEWS):
        xlim = _limits([pc1, pc2, pc1 + pred, pc1 + gt], h)
        ylim = _limits([pc1, pc2, pc1 + pred, pc1 + gt], v)
        panels = axes[row]
        panels[0].scatter(pc1[:, h], pc1[:, v], color="tab:blue", **dot)
        panels[0].set_title(f"frame 1 ({len(pc1)} points)")
        panels[1].scatter(pc2[:, h], pc2[:, v], color="tab:red", **dot)
        panels[1].set_title(f"frame 2 ({len(pc2)} points)")
        for ax, flow, label, colour in ((panels[2], pred, "predicted", "tab:green"),
                                        (panels[3], gt, "ground truth", "tab:purple")):
            moved = pc1 + flow
            ax.scatter(pc2[:, h], pc2[:, v], color="0.75", label="frame 2", **dot)
            seg = np.stack([pc1[arrows][:, [h, v]], moved[arrows][:, [h, v]]], axis=1)  # (A, 2, 2)
            ax.add_collection(LineCollection(seg, colors="0.3", linewidths=0.5, alpha=0.5, zorder=1))
            ax.scatter(moved[:, h], moved[:, v], color=colour, label=f"frame 1 + {label} flow", zorder=2, **dot)
            ax.set_title(f"frame 1 + {label} flow")
            ax.legend(loc="upper right", fontsize=7, markerscale=4, framealpha=0.8)
        ax = panels[4]
        ax.scatter(pc1[~mask, h], pc1[~mask, v], color="0.8", **dot)
        sc = ax.scatter(pc1[mask, h], pc1[mask, v], c=err[mask], cmap="viridis", vmin=0.0, vmax=vmax, **dot)
        ax.set_title(f"frame 1 by end-point error (EPE {epe:.3f} m)")
        fig.colorbar(sc, ax=ax, label="end-point error (m)", extend="max", shrink=0.9)
        for ax in panels:
            ax.set(xlim=xlim, ylim=ylim, xlabel=f"{_AXIS[h]} (m)", ylabel=f"{_AXIS[v]} (m)")
            ax.set_aspect("equal", adjustable="box")
            ax.tick_params(labelsize=7)
        panels[0].annotate(name, xy=(0, 0.5), xycoords="axes fraction", xytext=(-48, 0), textcoords="offset points",
                           rotation=90, va="center", ha="right", fontsize=11, fontweight="bold")
    if title:
        fig.suptitle(title, fontsize=13)
    return _save(fig, path)
