"""Live cases: Hypothesis strategies that build fresh, valid inputs for every function.

Each strategy draws a few integers (a seed and the sizes) and builds the arrays from them with
NumPy, so a failing example prints as a short recipe (``seed=.. n=.. k=..``) that Hypothesis can
shrink, not as pages of floats. Neighbour-search inputs lie on a grid of ``2**-10`` (or a coarse
``1/8`` grid, where ties are everywhere) inside [-1, 1], as the golden cases do, so that the
reference's indices are owed exactly by a float32 port.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from hypothesis import strategies as st

from .cases import GRADIENTS, GRID, flows, lattice, sheet, unit_rows
from .store import load_weights


@dataclass
class Recipe:
    """Keyword arguments with a compact label (what Hypothesis prints for a failing example)."""

    label: str
    kwargs: dict

    def __repr__(self) -> str:
        return f"Recipe({self.label})"


def _label(**params) -> str:
    return "live " + " ".join(f"{k}={v}" for k, v in params.items())


seeds = st.integers(0, 2**32 - 1)
steps = st.sampled_from([GRID, 0.125])          # fine grid (rare ties) or coarse grid (ties everywhere)


def _cloud(rng, n: int, step: float, duplicates: bool = False) -> np.ndarray:
    """n grid points in [-1, 1]^3 (0.125 grid: at most 17^3 distinct); with `duplicates`, repeats."""
    if duplicates:
        base = lattice(rng, max(1, n // 2), -1.0, 1.0, step)
        return base[rng.integers(len(base), size=n)]
    return lattice(rng, n, -1.0, 1.0, step)


@st.composite
def fps(draw):
    seed, n, step, dup = draw(seeds), draw(st.integers(1, 120)), draw(steps), draw(st.booleans())
    npoint = draw(st.integers(1, n))
    rng = np.random.default_rng(seed)
    return Recipe(_label(seed=seed, n=n, npoint=npoint, step=step, duplicates=dup),
                  dict(points=_cloud(rng, n, step, dup), npoint=npoint))


@st.composite
def ball(draw):
    seed, n, m, step = draw(seeds), draw(st.integers(1, 150)), draw(st.integers(1, 20)), draw(steps)
    radius = draw(st.integers(1, 16)) * 0.0625         # multiples of 1/16: r*r exact in float32
    nsample = draw(st.integers(1, 24))
    rng = np.random.default_rng(seed)
    return Recipe(_label(seed=seed, n=n, m=m, radius=radius, nsample=nsample, step=step),
                  dict(points=_cloud(rng, n, step), centers=_cloud(rng, m, step), radius=radius, nsample=nsample))


@st.composite
def knn(draw):
    seed, n, m, step, dup = draw(seeds), draw(st.integers(1, 120)), draw(st.integers(1, 20)), draw(steps), \
        draw(st.booleans())
    k = draw(st.integers(1, n))
    rng = np.random.default_rng(seed)
    return Recipe(_label(seed=seed, n=n, m=m, k=k, step=step, duplicates=dup),
                  dict(points=_cloud(rng, n, step, dup), queries=_cloud(rng, m, step), k=k))


@st.composite
def interpolate(draw):
    seed, n, m, c = draw(seeds), draw(st.integers(3, 80)), draw(st.integers(1, 30)), draw(st.integers(1, 4))
    power, step = draw(st.sampled_from([0.5, 1.0, 2.0, 3.0])), draw(steps)
    rng = np.random.default_rng(seed)
    return Recipe(_label(seed=seed, n=n, m=m, c=c, power=power, step=step),
                  dict(known=_cloud(rng, n, step), known_feats=rng.normal(size=(n, c)),
                       unknown=_cloud(rng, m, step), power=power))


@st.composite
def normals(draw):
    seed, n = draw(seeds), draw(st.integers(6, 120))
    k = draw(st.integers(3, min(n, 20)))
    shape = draw(st.sampled_from(["sheet", "sphere", "line"]))
    view = draw(st.sampled_from([(0.0, 0.0, 0.0), (0.0, 0.0, 3.0), (2.0, -1.0, 0.5)]))
    rng = np.random.default_rng(seed)
    if shape == "sheet":
        pts = sheet(rng, n, bump=float(rng.uniform(0, 0.5)))
    elif shape == "sphere":
        pts = np.round(0.75 * unit_rows(rng, n) / GRID) * GRID
    else:
        pts = np.outer(rng.permutation(n) * 0.03125, [1.0, -0.5, 0.25])
    return Recipe(_label(seed=seed, n=n, k=k, shape=shape, viewpoint=view),
                  dict(points=pts, k=k, viewpoint=np.array(view)))


def _mask(draw, rng, n):
    if not draw(st.booleans()):
        return None
    mask = rng.uniform(size=n) < 0.7
    mask[rng.integers(n)] = True
    return mask


@st.composite
def flow_pair(draw):
    seed, n, zero = draw(seeds), draw(st.integers(1, 80)), draw(st.sampled_from([0.0, 0.3]))
    rng = np.random.default_rng(seed)
    pred, gt, _ = flows(rng, n)
    gt[rng.uniform(size=n) < zero] = 0.0
    if draw(st.booleans()):
        pred[rng.uniform(size=n) < 0.3] = 0.0           # some zero predictions: the cosine's clamp
    return Recipe(_label(seed=seed, n=n, zero_gt=zero), dict(pred=pred, gt=gt, mask=_mask(draw, rng, n)))


@st.composite
def point_to_plane(draw, combined: bool = False):
    seed, n1, n2 = draw(seeds), draw(st.integers(1, 60)), draw(st.integers(1, 60))
    rng = np.random.default_rng(seed)
    pc1, pc2 = lattice(rng, n1), lattice(rng, n2)
    pred, gt, _ = flows(rng, n1, noise=0.03, scale=0.08)
    kw = dict(pc1=pc1, pred=pred, pc2=pc2, normals2=unit_rows(rng, n2), mask=_mask(draw, rng, n1))
    if combined:
        lp, lc = draw(st.integers(0, 8)) * 0.25, draw(st.integers(0, 8)) * 0.25
        kw.update(gt=gt, lambda_pp=lp, lambda_cos=lc)
        return Recipe(_label(seed=seed, n1=n1, n2=n2, lambda_pp=lp, lambda_cos=lc), kw)
    anchor = draw(st.sampled_from(["pred", "gt"]))
    kw.update(anchor=anchor, gt=gt if anchor == "gt" or draw(st.booleans()) else None)
    return Recipe(_label(seed=seed, n1=n1, n2=n2, anchor=anchor), kw)


@st.composite
def metrics(draw):
    seed, n = draw(seeds), draw(st.integers(1, 100))
    protocol = draw(st.sampled_from(["flownet3d", "hpl"]))
    noise, zero = draw(st.sampled_from([0.0, 0.02, 0.1, 0.5])), draw(st.sampled_from([0.0, 0.2, 1.0]))
    rng = np.random.default_rng(seed)
    gt = rng.normal(scale=0.4, size=(n, 3))
    gt[rng.uniform(size=n) < zero] = 0.0
    pred = gt + rng.normal(scale=noise, size=(n, 3))
    return Recipe(_label(seed=seed, n=n, protocol=protocol, noise=noise, zero_gt=zero),
                  dict(pred=pred, gt=gt, mask=_mask(draw, rng, n), protocol=protocol))


@st.composite
def model(draw):
    """Fresh clouds for the stored tiny weights (either variant), on the model cases' 2**-9 grid."""
    seed, variant = draw(seeds), draw(st.sampled_from(["rgb", "xyz"]))
    n1, n2 = draw(st.integers(128, 320)), draw(st.integers(128, 320))
    params, config = load_weights(f"tiny_{variant}")
    rng = np.random.default_rng(seed)
    pc1 = lattice(rng, n1, -2.0, 2.0, 2.0 ** -9)
    pc2 = lattice(rng, n2, -2.0, 2.0, 2.0 ** -9)
    feats = dict(feat1=rng.uniform(size=(n1, 3)), feat2=rng.uniform(size=(n2, 3))) if variant == "rgb" else \
        dict(feat1=None, feat2=None)
    return Recipe(_label(seed=seed, variant=variant, n1=n1, n2=n2),
                  dict(params=params, pc1=pc1, pc2=pc2, config=config, **feats))


STRATEGIES = {
    "farthest_point_sample": fps(),
    "ball_query": ball(),
    "knn": knn(),
    "interpolate_three_nn": interpolate(),
    "estimate_normals": normals(),
    "l2_loss": flow_pair(),
    "squared_l2_loss": flow_pair(),
    "cosine_loss": flow_pair(),
    "point_to_plane_loss": point_to_plane(),
    "combined_loss": point_to_plane(combined=True),
    "scene_flow_metrics": metrics(),
    "flownet3d_forward": model(),
}
STRATEGIES.update({grad: STRATEGIES[loss] for loss, grad in GRADIENTS.items()})
