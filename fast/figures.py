"""Pictures of training and of predicted flow, written as PNG through `fast._files.write_atomic`.

* `write_curves`: a run's ``curves.png`` (`python -m fast.train`): the training loss per epoch, and
  the held-out EPE per epoch beside zero flow's, from the rows of its ``metrics.csv``.
* `write_pair_figure`: one pair (`python -m fast.evaluate --figures`): frames 1 and 2, the predicted
  flow as arrows coloured by end-point error, the ground-truth flow as arrows, and frame 1 coloured
  by end-point error, each seen from above (x-z) and from the front (x-y). Its interactive twin, a
  scene to turn in a browser, is `fast.views.write_pair_view`.

Matplotlib's object API with the Agg canvas only: no pyplot state, no display needed.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ._files import write_atomic

MAX_ARROWS = 400  # flow arrows drawn per panel (a random subset of the points; all of them is a smudge)
ASPECT_MOST = 4.0  # a view is drawn to scale while its two spans are within this factor of each other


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


def _equal_aspect(xlim, ylim, most: float = ASPECT_MOST) -> bool:
    """Whether a panel drawn to scale stays readable: its two spans within a factor `most` of each other
    (a KITTI frame's front view, 40 m wide and 3 m high, drawn to scale is a strip a few pixels high)."""
    a, b = xlim[1] - xlim[0], ylim[1] - ylim[0]
    return max(a, b) <= most * min(a, b)


def write_pair_figure(path, pc1, pc2, flow_pred, flow_gt, mask=None, title: str = "", seed: int = 0) -> Path:
    """One PNG of a pair: rows the top (x-z) and front (x-y) views; columns frames 1 (blue) and 2 (red)
    together, the predicted flow, the ground-truth flow, and frame 1 coloured by end-point error. The
    flow panels draw an arrow from each of at most `MAX_ARROWS` frame-1 points (a random subset of those
    with a ground truth) to where the flow takes it, over frame 2 in grey: the predicted arrows coloured
    by their end-point error on the error panel's scale, the ground-truth ones dark. A view is drawn to
    scale where its two spans are within `ASPECT_MOST` of each other, else stretched to fill the panel
    (its axis labels say so). `mask` (N1,) marks the points with a ground truth (others grey in the
    error panel). The legend sits below the panels, outside the data. Written atomically."""
    from matplotlib.lines import Line2D

    pc1, pc2 = np.asarray(pc1, np.float64), np.asarray(pc2, np.float64)
    pred, gt = np.asarray(flow_pred, np.float64), np.asarray(flow_gt, np.float64)
    mask = np.ones(len(pc1), bool) if mask is None else np.asarray(mask, bool)
    err = np.linalg.norm(pred - gt, axis=1)
    epe = float(err[mask].mean()) if mask.any() else math.nan
    rng = np.random.default_rng(seed)
    valid = np.flatnonzero(mask) if mask.any() else np.arange(len(pc1))
    arrows = rng.choice(valid, min(MAX_ARROWS, len(valid)), replace=False)
    vmax = float(np.percentile(err[mask], 98)) if mask.any() else 1.0
    vmax = vmax if vmax > 0 else 1.0
    cmap = "viridis"

    fig = _figure(19, 9.5)
    axes = fig.subplots(2, 4)
    dot = dict(s=2, linewidths=0, rasterized=True)
    arrow = dict(angles="xy", scale_units="xy", scale=1.0, width=0.0022, headwidth=3.5, headlength=4.5,
                 headaxislength=4.0, zorder=3)
    for row, (h, v, name) in enumerate(VIEWS):
        xlim = _limits([pc1, pc2, pc1 + pred, pc1 + gt], h)
        ylim = _limits([pc1, pc2, pc1 + pred, pc1 + gt], v)
        to_scale = _equal_aspect(xlim, ylim)
        panels = axes[row]
        panels[0].scatter(pc2[:, h], pc2[:, v], color="tab:red", alpha=0.6, **dot)
        panels[0].scatter(pc1[:, h], pc1[:, v], color="tab:blue", alpha=0.6, **dot)
        panels[0].set_title(f"frames 1 ({len(pc1)} points) and 2 ({len(pc2)})")
        for ax, flow, label in ((panels[1], pred, "predicted"), (panels[2], gt, "ground-truth")):
            ax.scatter(pc2[:, h], pc2[:, v], color="0.8", **dot)
            start, delta = pc1[arrows], flow[arrows]
            colour = dict(C=err[arrows], cmap=cmap, clim=(0.0, vmax)) if label == "predicted" else dict(color="0.15")
            args = (start[:, h], start[:, v], delta[:, h], delta[:, v]) + ((colour.pop("C"),) if "C" in colour else ())
            ax.quiver(*args, **colour, **arrow)
            ax.set_title(f"{label} flow, {len(arrows)} points" + (" (colour: error)" if label == "predicted" else ""))
        ax = panels[3]
        ax.scatter(pc1[~mask, h], pc1[~mask, v], color="0.8", **dot)
        sc = ax.scatter(pc1[mask, h], pc1[mask, v], c=err[mask], cmap=cmap, vmin=0.0, vmax=vmax, **dot)
        ax.set_title(f"frame 1 by end-point error (EPE {epe:.3f} m)")
        fig.colorbar(sc, ax=ax, label="end-point error (m)", extend="max", shrink=0.9)
        scale_note = "" if to_scale else ", not to scale"
        for ax in panels:
            ax.set(xlim=xlim, ylim=ylim, xlabel=f"{_AXIS[h]} (m)", ylabel=f"{_AXIS[v]} (m{scale_note})")
            ax.set_aspect("equal" if to_scale else "auto", adjustable="box")
            ax.tick_params(labelsize=7)
        panels[0].annotate(name, xy=(0, 0.5), xycoords="axes fraction", xytext=(-48, 0), textcoords="offset points",
                           rotation=90, va="center", ha="right", fontsize=11, fontweight="bold")
    mark = dict(marker="o", linestyle="", markersize=6)
    fig.legend(handles=[Line2D([], [], color="tab:blue", label="frame 1", **mark),
                        Line2D([], [], color="tab:red", label="frame 2", **mark),
                        Line2D([], [], color="0.8", label="frame 2 (under the flow)", **mark),
                        Line2D([], [], color="0.15", marker=r"$\rightarrow$", linestyle="", markersize=12,
                               label="flow: from a frame-1 point to where it moves")],
               loc="outside lower center", ncols=4, fontsize=10, frameon=False)
    if title:
        fig.suptitle(title, fontsize=13)
    return _save(fig, path)
