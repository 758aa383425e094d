"""The golden inputs: a fixed-seed random case or two per function, and docs/SPECIFICATION.md's edge cases.

The case makers here (and the reconstruction's in `cases_recon`) give ``(case, kwargs)``;
`conformance.generate.golden_inputs` lists them all and runs the reference on each, storing the
outputs. Every coordinate fed to a neighbour search is a multiple of ``GRID = 2**-10`` inside [-1, 1]
(radii too), so that every squared distance is exact in float32 as in float64 and the reference's
indices, ties included, are owed exactly by a float32 port (PROTOCOL.md, "Inputs the suite uses").
"""
from __future__ import annotations

import zlib

import numpy as np

SEED = 20200301  # the paper's WACV 2020, March
FLOAT32_BOUND = float(np.sqrt(np.finfo(np.float32).max) / 4)   # reference._checks.coordinate_bound(float32)
GRID = 2.0 ** -10
#: loss name -> its gradient's name; every loss case is also a gradient case
GRADIENTS = {f: f + "_grad" for f in ("l2_loss", "squared_l2_loss", "cosine_loss", "point_to_plane_loss",
                                      "combined_loss")}


def rng_for(name: str) -> np.random.Generator:
    """One generator per case, so adding a case never changes another's data."""
    return np.random.default_rng([SEED, zlib.crc32(name.encode())])


def lattice(rng: np.random.Generator, n: int, low: float = 0.0, high: float = 1.0, step: float = GRID) -> np.ndarray:
    """n distinct points with coordinates on the grid `step * Z` inside [low, high]^3, float64."""
    k_lo, k_hi = int(np.ceil(low / step)), int(np.floor(high / step))
    side = k_hi - k_lo + 1
    flat = rng.choice(side ** 3, size=n, replace=False)
    ijk = np.stack(np.unravel_index(flat, (side,) * 3), axis=1) + k_lo
    return ijk * step


def on_grid(x: np.ndarray, step: float = GRID) -> np.ndarray:
    return np.round(np.asarray(x, dtype=np.float64) / step) * step


def unit_rows(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def flows(rng: np.random.Generator, n: int, noise: float = 0.3, scale: float = 0.5):
    """A ground-truth flow, a prediction near it and a mask with at least one True."""
    gt = rng.normal(scale=scale, size=(n, 3))
    pred = gt + rng.normal(scale=noise, size=(n, 3))
    mask = rng.uniform(size=n) < 0.8
    mask[rng.integers(n)] = True
    return pred, gt, mask


def sheet(rng: np.random.Generator, n: int, bump: float = 0.25, noise: float = 0.005, height: float = 0.5):
    """Points of a gently curved surface z = height + bump (x^2 - y^2 / 2) with noise, on the grid."""
    uv = rng.uniform(-0.9, 0.9, size=(n, 2))
    z = height + bump * (uv[:, 0] ** 2 - 0.5 * uv[:, 1] ** 2) + rng.normal(scale=noise, size=n)
    return on_grid(np.c_[uv, z])


# ---------------------------------------------------------------------------------------------- neighbours
def fps_cases():
    r = rng_for("fps")
    square = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0]], float)
    dup = np.array([[0, 0, 0], [0, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [0, 0.25, 0], [0, 0, 0]], float)
    grid = np.stack(np.meshgrid(*[np.arange(3) * 0.5] * 3, indexing="ij"), -1).reshape(-1, 3)
    return [
        ("random", dict(points=lattice(r, 200, -1, 1), npoint=32)),
        ("npoint_1", dict(points=lattice(r, 10), npoint=1)),
        ("npoint_equals_n", dict(points=lattice(r, 24), npoint=24)),
        ("ties_square", dict(points=square, npoint=5)),           # equal distances: the lower index
        ("duplicate_points", dict(points=dup, npoint=6)),          # distinct indices all the same
        ("grid_ties", dict(points=grid, npoint=14)),
    ]


def ball_cases():
    r = rng_for("ball")
    c = 0.25
    at_radius = np.array([[c + 0.5, c, c],        # d2 == r*r exactly: outside (strict <)
                          [c, c - 0.5, c],        # outside
                          [c + 0.25, c, c],       # inside
                          [c, c, c + 0.375],      # inside
                          [c - 0.5, c, c],        # outside
                          [c, c + 0.5, c]])       # outside
    only_on_sphere = np.array([[2 * c, 0.0, 0.0], [-0.5, 0, 0], [0.75, 0, 0]])  # around the origin, r = 0.5
    spread = np.array([[0.0, 0.0, 0.375],         # inside, far
                       [1.0, 1.0, 1.0],           # outside
                       [0.0, 0.125, 0.0],         # inside
                       [0.0, 0.0, 0.0],           # inside, nearest
                       [0.25, 0.0, 0.0],          # inside
                       [0.0, 0.0, 0.0625]])       # inside
    far = lattice(r, 8, 0.5, 1.0)
    tie = np.array([[0.75, 0, 0], [0, 0.75, 0], [0.5, 0.5, 0.5], [0, 0, 0.75]])  # nearest to 0: 0, 1, 3 tie
    return [
        ("random", dict(points=lattice(r, 256), centers=lattice(r, 32), radius=0.25, nsample=8)),
        ("random_padding", dict(points=lattice(r, 128), centers=lattice(r, 24), radius=0.125, nsample=16)),
        ("at_radius", dict(points=at_radius, centers=np.array([[c, c, c]]), radius=0.5, nsample=4)),
        ("only_point_on_sphere", dict(points=only_on_sphere, centers=np.zeros((1, 3)), radius=0.5, nsample=3)),
        ("first_in_index_order", dict(points=spread, centers=np.zeros((1, 3)), radius=0.5, nsample=3)),
        ("fewer_than_nsample", dict(points=spread, centers=np.zeros((1, 3)), radius=0.2, nsample=5)),
        ("empty_ball", dict(points=far, centers=np.array([[0.0, 0.0, 0.0], [0.25, 0.25, 0.25]]), radius=0.125,
                            nsample=4)),
        ("empty_ball_nearest_tie", dict(points=tie, centers=np.zeros((1, 3)), radius=0.5, nsample=2)),
    ]


def knn_cases():
    r = rng_for("knn")
    axes = np.array([[0.5, 0, 0], [0, -0.5, 0], [0.75, 0.75, 0.75], [0, 0, 0.5], [-0.5, 0, 0],
                     [0, 0.5, 0], [0.25, 0, 0], [0, 0, -0.5]])
    dup = np.array([[0.5, 0.5, 0.5], [0.25, 0, 0], [0.5, 0.5, 0.5], [0.25, 0, 0], [0.5, 0.5, 0.5]])
    pts = lattice(r, 40)
    return [
        ("random", dict(points=lattice(r, 200, -1, 1), queries=lattice(r, 30, -1, 1), k=8)),
        ("k_1", dict(points=lattice(r, 50), queries=lattice(r, 10), k=1)),
        ("k_equals_n", dict(points=lattice(r, 12), queries=lattice(r, 5), k=12)),
        ("distance_ties", dict(points=axes, queries=np.zeros((1, 3)), k=4)),   # the tie cut: lower indices
        ("duplicate_points", dict(points=dup, queries=np.array([[0.5, 0.5, 0.5], [0.25, 0, 0]]), k=4)),
        ("query_on_a_point", dict(points=pts, queries=pts[[3, 17, 29]], k=5)),
        ("k_1_queries_on_points", dict(points=pts, queries=pts[[0, 8, 39]], k=1)),   # the k-th distance is 0
        # the k-th neighbour one grid step (2^-10 < 1e-3) away: the candidate radius' relative slack
        # is smaller than its absolute one here
        ("neighbour_one_grid_step_away", dict(points=np.r_[pts, pts[[5]] + [GRID, 0, 0]], queries=pts[[5]], k=2)),
        # float32 coordinates near the largest whose squared distances float32 holds (sqrt(max) / 4)
        ("float32_near_the_coordinate_bound", dict(points=(np.array(
            [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0.5, 0.5, -1], [-1, -1, 1]]) * 0.9 * FLOAT32_BOUND).astype(
            np.float32), queries=(np.array([[0.75, 0, 0], [0, -0.5, 0.5]]) * FLOAT32_BOUND).astype(np.float32), k=3)),
    ]


def interpolate_cases():
    r = rng_for("interpolate")
    known = np.array([[0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.5], [-0.5, 0, 0], [0.75, 0.75, 0.75]])
    feats = np.array([[1.0, -2.0], [3.0, 0.5], [-1.0, 4.0], [10.0, 10.0], [0.0, 7.0]])
    k = lattice(r, 64)
    return [
        ("random_power_2", dict(known=k, known_feats=r.normal(size=(64, 4)), unknown=lattice(r, 32), power=2.0)),
        ("power_1", dict(known=k, known_feats=r.normal(size=(64, 3)), unknown=lattice(r, 16), power=1.0)),
        ("power_3", dict(known=k, known_feats=r.normal(size=(64, 1)), unknown=lattice(r, 16), power=3.0)),
        ("unknown_on_known", dict(known=k, known_feats=r.normal(size=(64, 2)), unknown=k[[0, 5, 63]], power=2.0)),
        ("third_neighbour_tie", dict(known=known, known_feats=feats, unknown=np.zeros((1, 3)), power=2.0)),
        ("exactly_three_known", dict(known=known[:3], known_feats=feats[:3], unknown=lattice(r, 6), power=2.0)),
        ("default_power", dict(known=k, known_feats=r.normal(size=(64, 2)), unknown=lattice(r, 8))),
    ]


def normals_cases():
    r = rng_for("normals")
    sphere = on_grid(0.75 * unit_rows(r, 120))
    line = np.outer(np.arange(12) * 0.0625, [1.0, 0.5, 0.0])            # collinear
    dup = np.repeat(lattice(r, 6), 4, axis=0)                             # each point four times
    return [
        ("curved_sheet", dict(points=sheet(r, 150), k=12, viewpoint=np.array([0.0, 0.0, 0.0]))),
        ("viewpoint_above", dict(points=sheet(r, 100), k=8, viewpoint=np.array([0.25, 0.0, 3.0]))),
        ("sphere_inward", dict(points=sphere, k=10, viewpoint=np.zeros(3))),
        ("sphere_outward", dict(points=sphere, k=10, viewpoint=np.array([0.0, 0.0, 1e3]))),
        ("k_equals_n", dict(points=sheet(r, 6, bump=0.0), k=6, viewpoint=np.zeros(3))),
        ("collinear", dict(points=line, k=4, viewpoint=np.array([0.0, 0.0, 1.0]))),
        ("duplicate_points", dict(points=dup, k=3, viewpoint=np.zeros(3))),
        ("defaults", dict(points=sphere)),                        # k = 16, viewpoint at the origin (inside)
    ]


# ---------------------------------------------------------------------------------------------- losses
def _well_matched(rng, n1: int, n2: int):
    """pc1, pred, gt, pc2 with every warped point's nearest neighbour in pc2 unambiguous in float32."""
    while True:
        pc2 = lattice(rng, n2)
        pc1 = lattice(rng, n1)
        pred, gt, mask = flows(rng, n1, noise=0.03, scale=0.08)
        ok = True
        for a in (pc1 + pred, pc1 + gt):
            d = np.sort(np.linalg.norm(a[:, None] - pc2[None], axis=-1), axis=1)
            ok &= bool(np.all(d[:, 1] - d[:, 0] > 1e-4))
        if ok:
            return pc1, pred, gt, pc2, mask


def loss_cases():
    """Cases of the five losses (each also a gradient case, see GRADIENTS)."""
    out = []
    r = rng_for("flow_losses")
    pred, gt, mask = flows(r, 64)
    exact = pred.copy()
    exact[::3] = gt[::3]                                                 # pred == gt: subgradient 0
    gt_zero = gt.copy()
    gt_zero[::4] = 0.0                                                   # no direction: left out of cos
    pred_zero = pred.copy()
    pred_zero[1::5] = 0.0                                                # |pred||gt| clamped at eps
    # |gt| exactly eps = 1e-8, in float32 as in float64: left out (|gt| > eps is strict)
    gt_at_eps, pred_at_eps = gt.copy(), pred.copy()
    gt_at_eps[2] = [1e-8, 0, 0]
    one = np.zeros(64, bool)
    one[7] = True
    for fn in ("l2_loss", "squared_l2_loss", "cosine_loss"):
        out += [
            (fn, "masked", dict(pred=pred, gt=gt, mask=mask)),
            (fn, "no_mask", dict(pred=pred, gt=gt, mask=None)),
            (fn, "single_valid_point", dict(pred=pred, gt=gt, mask=one)),
            (fn, "pred_equals_gt_rows", dict(pred=exact, gt=gt, mask=mask)),
            (fn, "zero_gt_rows", dict(pred=pred, gt=gt_zero, mask=mask)),
            (fn, "n_1", dict(pred=pred[:1], gt=gt[:1], mask=None)),
        ]
    out += [
        ("cosine_loss", "all_gt_zero", dict(pred=pred, gt=np.zeros_like(gt), mask=mask)),   # static scene: 0
        ("cosine_loss", "zero_pred_rows", dict(pred=pred_zero, gt=gt, mask=mask)),
        ("cosine_loss", "opposite", dict(pred=-2.0 * gt, gt=gt, mask=None)),                # 2
        ("cosine_loss", "eps_1e-2", dict(pred=0.05 * pred, gt=0.05 * gt_zero, mask=mask, eps=1e-2)),
        ("cosine_loss", "norms_at_eps", dict(pred=pred_at_eps, gt=gt_at_eps, mask=None)),
    ]
    r = rng_for("point_to_plane")
    pc1, pred, gt, pc2, mask = _well_matched(r, 48, 64)
    normals2 = unit_rows(r, 64)
    base = dict(pc1=pc1, pred=pred, pc2=pc2, normals2=normals2)
    plane = lattice(r, 40)
    plane[:, 2] = 0.5
    shift = np.tile([0.0625, -0.03125, 0.0], (40, 1))                     # a motion within the plane
    up = np.tile([0.0, 0.0, 1.0], (40, 1))
    out += [
        ("point_to_plane_loss", "anchor_pred", dict(base, mask=mask, anchor="pred", gt=None)),
        ("point_to_plane_loss", "anchor_gt", dict(base, mask=mask, anchor="gt", gt=gt)),
        ("point_to_plane_loss", "no_mask", dict(base, mask=None, anchor="pred", gt=None)),
        ("point_to_plane_loss", "slide_in_plane", dict(pc1=plane, pred=shift, pc2=plane, normals2=up, mask=None,
                                                       anchor="pred", gt=None)),              # 0
        ("combined_loss", "paper_weights", dict(base, gt=gt, mask=mask)),
        ("combined_loss", "no_mask", dict(base, gt=gt, mask=None)),
        ("combined_loss", "custom_weights", dict(base, gt=gt, mask=mask, lambda_pp=0.5, lambda_cos=2.0)),
        ("combined_loss", "zero_weights", dict(base, gt=gt, mask=mask, lambda_pp=0.0, lambda_cos=0.0)),
    ]
    return out


def metrics_cases():
    r = rng_for("metrics")
    n = 96
    gt = r.normal(scale=0.4, size=(n, 3))
    noisy = gt + r.normal(scale=0.08, size=(n, 3))
    mask = r.uniform(size=n) < 0.85
    gt_zero = gt.copy()
    gt_zero[::6] = 0.0                                  # static points: excluded from ADE
    exact_zero = noisy.copy()
    exact_zero[::12] = 0.0                              # ... some predicted exactly (relative error 0/0 := 0)
    out = []
    for protocol in ("flownet3d", "hpl"):
        out += [
            (f"{protocol}_masked", dict(pred=noisy, gt=gt, mask=mask, protocol=protocol)),
            (f"{protocol}_zero_gt_rows", dict(pred=exact_zero, gt=gt_zero, mask=mask, protocol=protocol)),
        ]
    out += [
        ("no_mask", dict(pred=noisy, gt=gt, mask=None, protocol="flownet3d")),
        ("perfect", dict(pred=gt, gt=gt, mask=mask, protocol="flownet3d")),
        ("static_scene", dict(pred=noisy * 0.01, gt=np.zeros_like(gt), mask=mask, protocol="flownet3d")),
        ("large_errors", dict(pred=gt + r.normal(scale=0.6, size=(n, 3)), gt=gt, mask=None, protocol="hpl")),
    ]
    # motions of ~1e-4 with errors of ~15 %: relative errors the protocols' formulas disagree on
    # (|gt| against |gt| + 1e-4); a static point predicted to move 1e-6 (relative error inf or 0.01)
    tiny = r.normal(scale=1e-4, size=(n, 3))
    tiny_pred = tiny * (1 + 0.15 * r.choice([-1.0, 1.0], size=(n, 1)))
    tiny[::8], tiny_pred[::8] = 0.0, 1e-6 / np.sqrt(3)
    # large motions (|gt| ~ 4) with ~5 % error: outliers by the absolute error alone (> 0.3, rel < 0.1)
    big = r.normal(scale=4.0, size=(n, 3))
    big_pred = big * (1 + 0.05 * r.uniform(-1, 1, size=(n, 1)))
    # predictions equal to the ground truth whose cosines round above 1: the clip keeps arccos defined
    g = r.normal(scale=0.4, size=(4 * n, 3))
    above = g[np.einsum("ij,ij->i", g, g) / np.linalg.norm(g, axis=1) ** 2 > 1][:24]
    for protocol in ("flownet3d", "hpl"):
        out.append((f"{protocol}_tiny_motions", dict(pred=tiny_pred, gt=tiny, mask=None, protocol=protocol)))
    out += [
        ("large_motions", dict(pred=big_pred, gt=big, mask=None, protocol="flownet3d")),
        ("opposite", dict(pred=-noisy, gt=gt, mask=mask, protocol="flownet3d")),         # mean cosine < 0
        ("perfect_cosine_above_1", dict(pred=above, gt=above.copy(), mask=None, protocol="flownet3d")),
    ]
    # a ground-truth vector of norm exactly EPS = 1e-8 (in float32 as in float64): static, not moving
    at_eps = gt.copy()
    at_eps[5] = [1e-8, 0.0, 0.0]
    out.append(("gt_norm_at_eps", dict(pred=noisy, gt=at_eps, mask=None, protocol="flownet3d")))
    return [("scene_flow_metrics", name, kw) for name, kw in out]


# ---------------------------------------------------------------------------------------------- model
def tiny_config(features: str):
    """FlowNet3D at the test scale (`FlowNet3DConfig.small`) with every MLP narrowed to 8-64
    channels, so that its stored weights take ~300 KiB; the layer structure is the paper's."""
    from reference.flownet3d_config import FlowNet3DConfig

    return FlowNet3DConfig.small(
        features=features, sa_mlps=((8, 8, 16), (16, 16, 32), (32, 32, 32), (32, 32, 64)),
        embedding_mlp=(32, 32, 32), upconv_mlps=((), (32, 32, 32), (32, 32, 32)),
        upconv_mlp2s=((32, 32), (32,), (32,)), fp_mlp=(32, 32), head_mlp=(16,))


def random_weights(config, rng: np.random.Generator) -> dict:
    """A state dict of the config's names and shapes: He-scaled convolutions, BatchNorm statistics
    away from the trivial (gamma, beta, running mean and variance all drawn)."""
    from reference.flownet3d_config import parameter_shapes

    params = {}
    for name, shape in parameter_shapes(config).items():
        if name.endswith("num_batches_tracked"):
            params[name] = np.array(1000, dtype=np.int64)
        elif name.endswith("conv.weight"):
            params[name] = rng.normal(size=shape) * np.sqrt(2.0 / shape[1])
        elif name.endswith("bn.running_var"):
            params[name] = rng.uniform(0.5, 2.0, size=shape)
        elif name.endswith("bn.weight"):
            params[name] = rng.uniform(0.5, 1.5, size=shape)
        else:                                               # biases, beta, running mean
            params[name] = rng.normal(scale=0.1, size=shape)
    return params


def model_weights() -> dict[str, tuple[dict, object]]:
    """Stored weight sets: name -> (params, config)."""
    return {f"tiny_{f}": (random_weights(tiny_config(f), rng_for(f"weights_{f}")), tiny_config(f))
            for f in ("rgb", "xyz")}


def model_cases(weights: dict):
    """Two frames of 256 points on a 2**-9 grid in [-2, 2]^3 (every distance exact in float32), the
    second a moved copy with noise, or an unrelated cloud; colours for the rgb variant."""
    out = []
    for variant in ("rgb", "xyz"):
        params, config = weights[f"tiny_{variant}"]
        for name in ("moved", "unrelated", "n_unequal"):
            r = rng_for(f"model_{variant}_{name}")
            n1, n2 = (256, 256) if name != "n_unequal" else (200, 300)
            pc1 = lattice(r, n1, -2.0, 2.0, 2.0 ** -9)
            pc2 = (on_grid(pc1 + [0.25, -0.125, 0.0625] + r.normal(scale=0.02, size=pc1.shape), 2.0 ** -9)
                   if name == "moved" else lattice(r, n2, -2.0, 2.0, 2.0 ** -9))
            kw = dict(params=params, pc1=pc1, pc2=pc2, feat1=None, feat2=None, config=config)
            if variant == "rgb":
                kw.update(feat1=r.uniform(0, 1, size=(len(pc1), 3)), feat2=r.uniform(0, 1, size=(len(pc2), 3)))
            out.append(("flownet3d_forward", f"{variant}_{name}", kw, {"weights": f"tiny_{variant}"}))
    return out
