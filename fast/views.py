"""Interactive 3D views, one self-contained HTML file each (plotly; open it in any browser, no server).

* `write_pair_view`: one pair of `python -m fast.evaluate --figures`: frame 1, frame 2, the predicted
  flow as segments coloured by end-point error and the ground-truth flow as segments, each a trace
  that a click on its legend entry shows or hides; drag to turn the scene, scroll to zoom.
* `write_mesh_view`: a triangle mesh with per-vertex colours (``canonical.html`` beside the
  ``canonical.ply`` of `python -m fast.reconstruct`, coloured by its error to the ground truth).

The files carry plotly.js inside them (about 5 MB each), so they open offline, as PyTorch3D's
``plot_scene`` figures do. Written through `fast._files.write_atomic`, as every picture of the package.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ._checks import as_int
from ._files import write_atomic

MAX_SEGMENTS = 2000     # flow segments drawn per trace (a random subset of the points: all of them is a thicket)
MAX_POINTS = 60000      # points drawn per frame (a random subset beyond that: the browser stays responsive)
ERROR_SCALE = "Viridis"  # end-point error's colour scale, as the --figures PNG's


def _points(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds non-finite values (NaN or inf)")
    return a


def _subset(n: int, most: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, most, replace=False)) if n > most else np.arange(n)


def _segments(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """`(3 S, 3)` rows start, end, NaN per segment: one line trace of S separate segments."""
    gap = np.full_like(start, np.nan)
    return np.stack([start, end, gap], axis=1).reshape(-1, 3)


def _scene(up: tuple[float, float, float], eye: tuple[float, float, float]) -> dict:
    """Equal scale on the three axes (`aspectmode="data"`: a turned scene keeps its shape) and a first
    camera behind the clouds' own (`eye` at -z) with `up` pointing up the screen. With y up and z
    forward (FlowNet3D's and HPLFlowNet's clouds: x right, y up, z forward, a left-handed frame) the
    x axis is drawn reversed, so that the scene is seen as the camera saw it, not mirrored."""
    return dict(aspectmode="data", xaxis=dict(title="x (m)", autorange="reversed" if up[1] > 0 else True),
                yaxis_title="y (m)", zaxis_title="z (m)", camera=dict(up=dict(zip("xyz", up)), eye=dict(zip("xyz", eye))))


def _write(fig, path) -> Path:
    html = fig.to_html(include_plotlyjs=True, full_html=True, default_height="92vh",
                       config={"displaylogo": False, "responsive": True})
    return write_atomic(path, html)


def pair_view(pc1, pc2, flow_pred, flow_gt, mask=None, title: str = "", seed: int = 0,
              max_segments: int = MAX_SEGMENTS, up=(0.0, 1.0, 0.0)):
    """The plotly Figure of `write_pair_view` (arguments there)."""
    import plotly.graph_objects as go

    pc1, pc2 = _points(pc1, "pc1"), _points(pc2, "pc2")
    pred, gt = _points(flow_pred, "flow_pred"), _points(flow_gt, "flow_gt")
    if pred.shape != pc1.shape or gt.shape != pc1.shape:
        raise ValueError(f"flow_pred {pred.shape} and flow_gt {gt.shape} must have pc1's shape {pc1.shape}")
    mask = np.ones(len(pc1), bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
    if mask.shape != (len(pc1),):
        raise ValueError(f"mask must have shape ({len(pc1)},), got {mask.shape}")
    max_segments = as_int(max_segments, "max_segments", low=1)
    rng = np.random.default_rng(seed)
    err = np.linalg.norm(pred - gt, axis=1)
    epe = float(err[mask].mean()) if mask.any() else math.nan
    top = float(np.percentile(err[mask], 98)) if mask.any() else 0.0
    top = top if top > 0 else 1.0
    fig = go.Figure()
    dot = dict(mode="markers", hoverinfo="skip")
    for cloud, name, colour in ((pc1, "frame 1", "#1f77b4"), (pc2, "frame 2", "#d62728")):
        keep = _subset(len(cloud), MAX_POINTS, rng)
        shown = "" if len(keep) == len(cloud) else f", {len(keep)} drawn"
        fig.add_trace(go.Scatter3d(x=cloud[keep, 0], y=cloud[keep, 1], z=cloud[keep, 2],
                                   name=f"{name} ({len(cloud)} points{shown})",
                                   marker=dict(size=1.5, color=colour, opacity=0.6), **dot))
    valid = np.flatnonzero(mask)
    pick = valid[_subset(len(valid), max_segments, rng)]
    for flow, name in ((pred, "predicted flow"), (gt, "ground-truth flow")):
        seg = _segments(pc1[pick], pc1[pick] + flow[pick])
        if name == "predicted flow":    # coloured by each point's end-point error
            colour = np.repeat(err[pick], 3)
            line = dict(width=3, color=colour, colorscale=ERROR_SCALE, cmin=0.0, cmax=top,
                        colorbar=dict(title=dict(text="end-point<br>error (m)"), x=1.0, len=0.7))
        else:
            line = dict(width=2, color="#222222")
        fig.add_trace(go.Scatter3d(x=seg[:, 0], y=seg[:, 1], z=seg[:, 2], mode="lines", line=line, hoverinfo="skip",
                                   name=f"{name} ({len(pick)} of {len(valid)} points)",
                                   visible=True if name == "predicted flow" else "legendonly"))
    head = f"{title}<br>" if title else ""
    fig.update_layout(
        title=dict(text=f"{head}<sup>EPE {epe:.3f} m over {int(mask.sum())} points; click a legend entry to show "
                        f"or hide it, drag to turn, scroll to zoom</sup>", x=0.02),
        scene=_scene(up, (0.9, 1.4, -2.1)),
        legend=dict(x=0.0, y=0.98, bgcolor="rgba(255,255,255,0.7)", itemsizing="constant"),
        margin=dict(l=0, r=0, t=70, b=0), template="plotly_white")
    return fig


def write_pair_view(path, pc1, pc2, flow_pred, flow_gt, mask=None, title: str = "", seed: int = 0,
                    max_segments: int = MAX_SEGMENTS, up=(0.0, 1.0, 0.0)) -> Path:
    """One HTML file of a pair: frame 1 (blue) and frame 2 (red) as points, the predicted flow as
    segments from frame-1 points to where it takes them, coloured by end-point error (a colour bar
    up to the 98th percentile), and the ground-truth flow as dark segments (hidden at first: a click
    on its legend entry shows it). Segments for at most `max_segments` points with a ground truth
    (`mask`, (N1,) bool; all when None), drawn at random with `seed`. `up` is the direction shown up
    the screen at first (FlowNet3D's and HPLFlowNet's clouds: +y). Written atomically; returns `path`."""
    return _write(pair_view(pc1, pc2, flow_pred, flow_gt, mask, title, seed, max_segments, up), path)


def mesh_view(verts, faces, colours=None, title: str = "", up=(0.0, -1.0, 0.0), scale=None):
    """The plotly Figure of `write_mesh_view` (arguments there)."""
    import plotly.graph_objects as go

    verts = _points(verts, "verts")
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an (F, 3) integer array, got {faces.dtype} {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError(f"faces index vertices outside 0..{len(verts) - 1}")
    mesh = dict(x=verts[:, 0], y=verts[:, 1], z=verts[:, 2], i=faces[:, 0], j=faces[:, 1], k=faces[:, 2],
                name=f"mesh ({len(verts)} vertices, {len(faces)} triangles)", showlegend=True, hoverinfo="skip",
                flatshading=False, lighting=dict(ambient=0.7, diffuse=0.5, specular=0.1, roughness=0.7))
    if colours is None:
        mesh["color"] = "#b0b0b0"
    else:
        colours = np.asarray(colours)
        if colours.shape not in ((len(verts), 3), (len(verts), 4)):
            raise ValueError(f"colours must have shape ({len(verts)}, 3) or ({len(verts)}, 4), got {colours.shape}")
        rgb = colours[:, :3].astype(np.float64)
        rgb = rgb * 255.0 if rgb.max(initial=0.0) <= 1.0 and not np.issubdtype(colours.dtype, np.integer) else rgb
        mesh["vertexcolor"] = [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in np.clip(np.round(rgb), 0, 255).astype(int).tolist()]
    fig = go.Figure(go.Mesh3d(**mesh))
    if scale is not None:   # the colours' key: a colour bar on an empty trace
        cmap_name, low, high, label = scale
        fig.add_trace(go.Scatter3d(x=[None], y=[None], z=[None], mode="markers", showlegend=False, hoverinfo="skip",
                                   marker=dict(color=[low, high], cmin=low, cmax=high, colorscale=_colorscale(cmap_name),
                                               colorbar=dict(title=dict(text=label), len=0.7), showscale=True)))
    fig.update_layout(title=dict(text=f"{title}<br><sup>drag to turn, scroll to zoom</sup>" if title else
                                 "<sup>drag to turn, scroll to zoom</sup>", x=0.02),
                      scene=_scene(up, (0.0, -0.4, -2.0)), legend=dict(x=0.0, y=0.98),
                      margin=dict(l=0, r=0, t=70, b=0), template="plotly_white")
    return fig


def write_mesh_view(path, verts, faces, colours=None, title: str = "", up=(0.0, -1.0, 0.0), scale=None) -> Path:
    """One HTML file of a triangle mesh (`verts` (V, 3), `faces` (F, 3) vertex indices) shaded, with
    per-vertex `colours` ((V, 3) or (V, 4): uint8 0-255 or floats 0-1; None: grey), e.g.
    `fast.reconstruct`'s error colours. `scale` ``(matplotlib colormap name, low, high, title)``
    draws the colours' key as a colour bar. `up`: the direction shown up the screen at first (a depth
    camera's frame: -y). Written atomically; returns `path`."""
    return _write(mesh_view(verts, faces, colours, title, up, scale), path)


def _colorscale(name: str, steps: int = 11) -> list:
    """A matplotlib colormap as a plotly colour scale."""
    import matplotlib

    cmap = matplotlib.colormaps[name]
    return [[t, "rgb({:.0f},{:.0f},{:.0f})".format(*(np.array(cmap(t)[:3]) * 255))] for t in np.linspace(0, 1, steps)]
