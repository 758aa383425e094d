"""Pictures of training and of predicted flow, written as PNG through `fast._files.write_atomic`.

* `write_curves`: a run's ``curves.png`` (`python -m fast.train`): the training loss per epoch, and
  the held-out EPE per epoch beside zero flow's, from the rows of its ``metrics.csv``.
* `write_pair_figure`: one pair (`python -m fast.evaluate --figures`): frames 1 and 2, the predicted
  flow as arrows coloured by end-point error, the ground-truth flow as arrows, and frame 1 coloured
  by end-point error, each seen from above (x-z) and from the front (x-y). Its interactive twin, a
  scene to turn in a browser, is `fast.views.write_pair_view`.
* `write_render`, `write_error_figure`: ``render.png`` and ``error.png`` of `python -m fast.reconstruct`,
  the fused model shaded from the first camera, and the reconstructed mesh coloured by its distance
  to the ground truth beside the ground-truth mesh, with what they are drawn from (`render_mesh`,
  `error_image`, `grey_image`, `object_camera`, `error_colours`, `error_colorbar`; the tutorials
  draw with them too).

The one rule: Matplotlib's object API with the Agg canvas only (`_figure`), no pyplot state, no display
needed; every file written atomically (`_save`, `_save_tight`).
"""
from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

from ._files import write_atomic

MAX_ARROWS = 400  # flow arrows drawn per panel (a random subset of the points; all of them is a smudge)
ASPECT_MOST = 4.0  # a view is drawn to scale while its two spans are within this factor of each other


def _figure(width: float, height: float, dpi: float = 100, layout: str | None = "constrained"):
    """A Matplotlib figure of `width` x `height` inches on its own Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    return write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=100))


def _save_tight(fig, path) -> Path:
    """The figure at its own dpi, cropped to what is drawn."""
    return write_atomic(path, lambda f: fig.savefig(f, format="png", bbox_inches="tight"))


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


# --------------------------------------------------------------------------------------------------
# the reconstruction's pictures (python -m fast.reconstruct)
# --------------------------------------------------------------------------------------------------
ERROR_RANGE_MM = 5.0           # the colour scale's top, mm: 1.5 mm and 3 mm get clearly different colours
ERROR_CMAP = "viridis_r"       # sequential: yellow = on the surface, green, blue, purple = ERROR_RANGE_MM
ERROR_OVER = "#d62728"         # red: more than ERROR_RANGE_MM off


def shade(normals: np.ndarray, light=(0.3, -0.5, -1.0)) -> np.ndarray:
    """Lambertian grey level of `(H, W, 3)` world normals (NaN = background -> 1, white)."""
    light = np.asarray(light) / np.linalg.norm(light)
    g = 0.25 + 0.75 * np.abs(np.nan_to_num(normals) @ light)
    return np.where(np.isfinite(normals[..., 0]), g, 1.0)


def write_render(path, normals: np.ndarray, title: str) -> Path:
    """``render.png`` (`python -m fast.reconstruct`): the fused model's `(H, W, 3)` ray-cast normals shaded
    (`shade`) as seen from the first camera. Written atomically."""
    fig = _figure(6.4, 4.8 * 1.05, layout=None)
    ax = fig.subplots()
    ax.imshow(shade(np.asarray(normals, dtype=np.float64)), cmap="gray", vmin=0, vmax=1)
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    return _save_tight(fig, path)


def error_colours(errors_mm: np.ndarray) -> np.ndarray:
    """`(V, 4)` uint8 RGBA of per-vertex errors in mm: `ERROR_CMAP` over [0, `ERROR_RANGE_MM`], `ERROR_OVER`
    above (the colours of ``error.png`` and of ``canonical.ply``'s vertices)."""
    import matplotlib

    cmap = matplotlib.colormaps[ERROR_CMAP].with_extremes(over=ERROR_OVER)
    return np.round(cmap(np.asarray(errors_mm, dtype=np.float64) / ERROR_RANGE_MM) * 255).astype(np.uint8)


def object_camera(K: np.ndarray, points: np.ndarray, size: int) -> tuple[np.ndarray, int, int]:
    """Intrinsics, height and width of a virtual image of the first camera cropped to `points`' projection
    (padded) and scaled so its longer side has `size` pixels: the object fills the picture."""
    z = points[:, 2]
    points = points[z > 1e-6]
    if len(points) == 0:
        return K, size, size
    uv = points[:, :2] / points[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    pad = 0.06 * max(hi - lo) + 1.0
    lo, hi = lo - pad, hi + pad
    s = size / max(hi - lo)
    width, height = (int(np.ceil(x)) for x in (hi - lo) * s)
    Kv = np.array([[K[0, 0] * s, 0.0, (K[0, 2] - lo[0]) * s], [0.0, K[1, 1] * s, (K[1, 2] - lo[1]) * s],
                   [0.0, 0.0, 1.0]])
    return Kv, height, width


def render_mesh(verts: np.ndarray, faces: np.ndarray, K: np.ndarray, height: int, width: int,
                vertex_values: np.ndarray | None = None, light=(0.3, -0.5, -1.0)) -> dict:
    """Z-buffer rendering of a triangle mesh through `K` (camera at the origin looking down +z): per pixel
    the nearest triangle (`fast.data.sequences.cast_mesh`), its Lambertian grey level ``shade`` (normal .
    light, two-sided, the vertex normals interpolated over the triangle; 1 = background) and, where given,
    `vertex_values` interpolated over the triangle (``value``, NaN = background)."""
    from .data.sequences import cast_mesh  # trimesh and SciPy: loaded when a mesh is drawn, not with the module

    hit = cast_mesh(verts, faces, K, height, width)
    face = hit["face"]
    seen = face >= 0
    tri = verts[faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])          # length = 2 x area
    _, same = np.unique(verts, axis=0, return_inverse=True)                        # coincident vertices: one normal
    same = same.reshape(-1)
    normals = np.zeros((same.max() + 1, 3))
    for corner in range(3):
        np.add.at(normals, same[faces[:, corner]], face_normals)                     # area-weighted
    normals = normals[same] / np.maximum(np.linalg.norm(normals[same], axis=1, keepdims=True), 1e-30)
    b = hit["bary"][seen]
    w = np.stack([1 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]], axis=1)[..., None]      # (P, 3, 1)
    corners = faces[face[seen]]                                                      # (P, 3)
    n = (w * normals[corners]).sum(axis=1)
    light = np.asarray(light, dtype=np.float64) / np.linalg.norm(light)
    shade = np.ones(face.shape)
    shade[seen] = np.abs(n @ light) / np.maximum(np.linalg.norm(n, axis=1), 1e-30)
    value = np.full(face.shape, np.nan)
    if vertex_values is not None:
        value[seen] = (w[..., 0] * vertex_values[corners]).sum(axis=1)
    return {"seen": seen, "shade": shade, "value": value}


def error_image(verts: np.ndarray, faces: np.ndarray, errors_mm: np.ndarray, K: np.ndarray, height: int,
                width: int) -> np.ndarray:
    """`(H, W, 3)` RGB in [0, 1]: the mesh rendered through `K` (`render_mesh`), each pixel the colour of its
    interpolated error (`error_colours`) darkened by the shading; white background."""
    r = render_mesh(verts, faces, K, height, width, errors_mm)
    rgb = error_colours(np.nan_to_num(r["value"]))[..., :3] / 255.0 * (0.3 + 0.7 * r["shade"])[..., None]
    rgb[~r["seen"]] = 1.0
    return rgb


def grey_image(verts: np.ndarray, faces: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """`(H, W)` grey levels in [0, 1]: the mesh rendered through `K` and shaded; white background."""
    r = render_mesh(verts, faces, K, height, width)
    return np.where(r["seen"], 0.15 + 0.8 * r["shade"], 1.0)


def error_colorbar(fig, axes):
    """The colour scale of `error_image` beside `axes`: 0-`ERROR_RANGE_MM` mm, a tick every mm, red beyond."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    cmap = matplotlib.colormaps[ERROR_CMAP].with_extremes(over=ERROR_OVER)
    sm = ScalarMappable(cmap=cmap, norm=Normalize(0, ERROR_RANGE_MM))
    bar = fig.colorbar(sm, ax=axes, fraction=0.04, shrink=0.9, extend="max",
                       ticks=np.arange(0, ERROR_RANGE_MM + 0.5, 1.0))
    bar.set_label(f"distance to ground truth, mm (scale 0-{ERROR_RANGE_MM:g} mm; red: over {ERROR_RANGE_MM:g} mm)",
                  fontsize=8)
    return bar


def write_error_figure(path, K: np.ndarray, verts: np.ndarray, faces: np.ndarray, errors_mm: np.ndarray,
                       gt, title: str, size: int = 600) -> Path:
    """The ground-truth mesh (shaded grey) beside the reconstructed mesh shaded and coloured by each
    vertex's distance to the ground truth, both rendered from the first camera and cropped to the
    object (side by side, or one above the other for a wide object); the colour scale runs over
    0-`ERROR_RANGE_MM` mm with a tick every mm, `ERROR_OVER` beyond. ``error.png`` of
    `python -m fast.reconstruct`; `K` the first camera's `(3, 3)` intrinsics. Written atomically."""
    gt_verts, gt_faces = np.asarray(gt[0], dtype=np.float64), np.asarray(gt[1])
    K, height, width = object_camera(np.asarray(K, dtype=np.float64), np.concatenate([verts, gt_verts]), size)
    aspect = width / height
    panel = 5.2                                                     # inches of the panels' longer side
    if aspect > 1.4:                                                # wide: one above the other
        fig = _figure(panel + 1.4, 2 * panel / aspect + 1.2, dpi=size / panel, layout=None)
        axes = fig.subplots(2, 1)
    else:
        fig = _figure(2 * panel * min(aspect, 1.0) + 1.4, panel / max(aspect, 1.0) + 0.9, dpi=size / panel,
                      layout=None)
        axes = fig.subplots(1, 2)
    axes[0].imshow(grey_image(gt_verts, gt_faces, K, height, width), cmap="gray", vmin=0, vmax=1)
    axes[0].set_title("ground-truth mesh (canonical frame)", fontsize=9)
    axes[1].imshow(error_image(verts, faces, errors_mm, K, height, width))
    axes[1].set_title(textwrap.fill(title, 70), fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_visible(False)
    error_colorbar(fig, list(axes))
    return _save_tight(fig, path)
