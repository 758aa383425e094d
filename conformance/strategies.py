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


# ---------------------------------------------------------------------------------------------- reconstruction
from . import cases_recon as scenes  # noqa: E402  (the scene helpers of the golden cases)


def _near_identity(rng) -> np.ndarray:
    return scenes.pose(float(rng.uniform(-0.05, 0.05)), rng.uniform(-0.01, 0.01, 3), axis=rng.normal(size=3))


@st.composite
def scan(draw):
    """A sphere scanned from a pose near the identity, and a prior volume around it."""
    seed, prior = draw(seeds), draw(st.booleans())
    rng = np.random.default_rng(seed)
    K, centre, radius, origin = scenes._scene()
    centre = centre + rng.uniform(-0.01, 0.01, 3)
    T = _near_identity(rng)
    depth = scenes.sphere_depth(K, T, 24, 32, centre, radius * rng.uniform(0.7, 1.1))
    depth[rng.uniform(size=depth.shape) < 0.1] = 0.0
    w = np.where(rng.uniform(size=scenes.SHAPE) < 0.3, rng.integers(1, 4, size=scenes.SHAPE), 0).astype(float) \
        if prior else np.zeros(scenes.SHAPE)
    f = np.where(w > 0, rng.uniform(-1, 1, size=scenes.SHAPE), 1.0)
    return seed, rng, dict(tsdf=f, weight=w, depth=depth, K=K, cam_to_world=T, origin=origin, voxel_size=scenes.VOXEL)


@st.composite
def integrate(draw):
    seed, rng, kw = draw(scan())
    trunc, cap = draw(st.sampled_from([4.0, 2.0])), draw(st.sampled_from([np.inf, 2.0]))
    return Recipe(_label(seed=seed, trunc_voxels=trunc, max_weight=cap), dict(kw, trunc_voxels=trunc, max_weight=cap))


@st.composite
def raycast(draw):
    import reference

    seed, rng, kw = draw(scan())
    F, W = reference.integrate_tsdf(np.ones(scenes.SHAPE), np.zeros(scenes.SHAPE), kw["depth"], kw["K"],
                                    kw["cam_to_world"], kw["origin"], kw["voxel_size"])
    return Recipe(_label(seed=seed), dict(tsdf=F, weight=W, K=scenes.camera(12, 16, 16.0), cam_to_world=_near_identity(rng),
                                          height=12, width=16, origin=kw["origin"], voxel_size=kw["voxel_size"]))


@st.composite
def camera_fn(draw, name: str):
    seed, rng, kw = draw(scan())
    if name == "depth_to_points":
        depth = kw["depth"] + (kw["depth"] == 0) * rng.uniform(0.3, 0.9, size=kw["depth"].shape) * \
            (rng.uniform(size=kw["depth"].shape) < 0.5)
        return Recipe(_label(seed=seed), dict(depth=depth, K=kw["K"], cam_to_world=kw["cam_to_world"]))
    pts = kw["origin"] + rng.uniform(-4, 20, size=(int(rng.integers(1, 200)), 3)) * scenes.VOXEL
    pts[:3] = [[0, 0, -1.0], [0, 0, 0.0], [9.0, 0, 0.5]][: len(pts)]   # behind, in the camera, off the image
    return Recipe(_label(seed=seed, n=len(pts)), dict(points_world=pts, K=kw["K"], cam_to_world=kw["cam_to_world"],
                                                      height=24, width=32))


@st.composite
def volume_pair(draw):
    seed, rng = draw(seeds), None
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(5, 10, size=3))
    c = np.asarray(shape) / 2 + rng.uniform(-0.5, 0.5, 3)
    r = float(rng.uniform(1.5, min(shape) / 2))
    live = scenes.sphere_tsdf(shape, c, r)
    canon = scenes.sphere_tsdf(shape, c + rng.uniform(-0.7, 0.7, 3), r)
    return seed, rng, shape, live, canon


@st.composite
def volume_fn(draw, name: str):
    seed, rng, shape, live, canon = draw(volume_pair())
    field = rng.uniform(-0.8, 0.8, size=shape + (3,))
    label = _label(seed=seed, shape=shape)
    if name == "trilinear_sample":
        vol = live if draw(st.booleans()) else rng.normal(size=shape + (2,))
        return Recipe(label, dict(volume=vol, coords_vox=rng.uniform(-2, max(shape) + 1, size=(40, 3))))
    if name == "sdf_gradient":
        return Recipe(label, dict(volume=rng.uniform(-1, 1, size=shape)))
    if name == "warp_volume":
        return Recipe(label, dict(phi=live, v=field))
    if name == "fuse":
        w = [np.where(rng.uniform(size=shape) < 0.5, rng.integers(1, 4, size=shape), 0).astype(float) for _ in "gl"]
        return Recipe(label, dict(phi_g=canon, w_g=w[0], phi_l=live, w_l=w[1], max_weight=draw(st.sampled_from(
            [np.inf, 3.0]))))
    if name == "refine_field":
        return Recipe(label, dict(phi_live=live, phi_global=canon, v0=0.2 * field, iterations=draw(st.integers(0, 10)),
                                  step=draw(st.sampled_from([0.1, 0.2]))))
    if name == "extract_mesh":
        weight = (rng.uniform(size=shape) < 0.9).astype(float) if draw(st.booleans()) else np.ones(shape)
        return Recipe(label, dict(tsdf=live, weight=weight, origin=rng.uniform(-1, 1, 3), voxel_size=0.25))
    small = tuple(min(s, 6) for s in shape)
    kw = dict(phi_live=live[:small[0], :small[1], :small[2]], phi_global=canon[:small[0], :small[1], :small[2]],
              iterations=draw(st.integers(1, 4)), min_update=0.0)
    return Recipe(label, kw)


@st.composite
def icp(draw):
    seed = draw(seeds)
    rng = np.random.default_rng(seed)
    (_, _, kw), *_ = scenes.icp_cases()
    motion = scenes.pose(float(rng.uniform(-0.02, 0.02)), rng.uniform(-0.005, 0.005, 3), axis=rng.normal(size=3))
    src = (kw["dst"][rng.permutation(len(kw["dst"]))[:200]] - motion[:3, 3]) @ motion[:3, :3]
    return Recipe(_label(seed=seed), dict(kw, src=src, iterations=draw(st.integers(3, 15))))


@st.composite
def mesh_error(draw):
    import trimesh

    seed, sub = draw(seeds), draw(st.integers(0, 2))
    rng = np.random.default_rng(seed)
    gt = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    rec = trimesh.creation.icosphere(subdivisions=sub, radius=float(rng.uniform(0.4, 0.6)))
    verts = rec.vertices + rng.normal(scale=0.01, size=rec.vertices.shape)
    return Recipe(_label(seed=seed, subdivisions=sub), dict(verts=verts, faces=np.asarray(rec.faces, np.int64),
                                                            gt_verts=np.asarray(gt.vertices),
                                                            gt_faces=np.asarray(gt.faces, np.int64)))


STRATEGIES.update({
    "depth_to_points": camera_fn("depth_to_points"),
    "project_to_depth": camera_fn("project_to_depth"),
    "integrate_tsdf": integrate(),
    "raycast": raycast(),
    "point_to_plane_icp": icp(),
    "mesh_error": mesh_error(),
    **{name: volume_fn(name) for name in ("trilinear_sample", "sdf_gradient", "warp_volume", "fuse", "refine_field",
                                          "extract_mesh", "killing_fusion", "sobolev_fusion")},
})
