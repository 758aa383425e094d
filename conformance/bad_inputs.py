"""Bad input: what every function must reject with a `ValueError` naming the argument (docs/SPECIFICATION.md, Conventions).

`bad_inputs()` lists ``(function, label, kwargs, argument)``: a valid call with one argument broken.
Array arguments are broken in the generic ways of their kind (NaN, inf, integer dtype, wrong shape,
empty); the function-specific rules (``k > N``, a negative radius, an unknown protocol, a mask that
selects nothing, ...) are listed by hand.

Only what the protocol rejects under every reading is listed: a port may accept more (a batched
port may read a ``(1, N)`` mask as a batch of one; an integer viewpoint is a usable viewpoint), so
those are not bad input here (PROTOCOL.md, "Bad input").
"""
from __future__ import annotations

import re

import numpy as np

from .cases import GRADIENTS, flows, lattice, rng_for, unit_rows
from .store import load_weights


def naming(arg: str) -> str:
    """The regular expression of a message that names `arg`: the name whole, not inside a longer one
    (``k`` names the argument in "k must be at least 1", not in "kind" or "pick k_max"; ``--npoints``
    not in "--npoints-max"). For ``pytest.raises(ValueError, match=naming(arg))`` and `re.search`."""
    return rf"(?<![\w-]){re.escape(arg)}(?![\w-])"


def _valid() -> dict[str, dict]:
    r = rng_for("bad_input")
    pts, q = lattice(r, 12), lattice(r, 4)
    pred, gt, mask = flows(r, 12)
    pp = dict(pc1=pts, pred=0.1 * pred, pc2=lattice(r, 10), normals2=unit_rows(r, 10))
    base = {
        "farthest_point_sample": dict(points=pts, npoint=4),
        "ball_query": dict(points=pts, centers=q, radius=0.25, nsample=4),
        "knn": dict(points=pts, queries=q, k=3),
        "interpolate_three_nn": dict(known=pts, known_feats=r.normal(size=(12, 2)), unknown=q, power=2.0),
        "estimate_normals": dict(points=pts, k=4, viewpoint=np.zeros(3)),
        "l2_loss": dict(pred=pred, gt=gt, mask=mask),
        "squared_l2_loss": dict(pred=pred, gt=gt, mask=mask),
        "cosine_loss": dict(pred=pred, gt=gt, mask=mask),
        "point_to_plane_loss": dict(pp, mask=mask),
        "combined_loss": dict(pp, gt=0.1 * gt, mask=mask),
        "scene_flow_metrics": dict(pred=pred, gt=gt, mask=mask),
    }
    base.update({grad: base[loss] for loss, grad in GRADIENTS.items()})
    from .cases_recon import recon_inputs

    for fn, _, kw in recon_inputs():                   # the first golden case of each reconstruction function
        base.setdefault(fn, kw)
    params, config = load_weights("tiny_rgb")
    base["flownet3d_forward"] = dict(params=params, pc1=lattice(r, 140, -2, 2), pc2=lattice(r, 150, -2, 2),
                                     feat1=r.uniform(size=(140, 3)), feat2=r.uniform(size=(150, 3)), config=config)
    return base


#: array arguments and their kind: "xyz" (N, 3) coordinates or flows, "feat" (N, C), "mask" (N,) bool,
#: "vec3" a (3,) vector
KINDS = {"points": "xyz", "centers": "xyz", "queries": "xyz", "known": "xyz", "unknown": "xyz",
         "known_feats": "feat", "pred": "xyz", "gt": "xyz", "pc1": "xyz", "pc2": "xyz", "normals2": "xyz",
         "mask": "mask", "viewpoint": "vec3", "feat1": "feat", "feat2": "feat",
         # reconstruction
         "points_world": "xyz", "coords_vox": "xyz", "src": "xyz", "dst": "xyz", "dst_normals": "xyz", "verts": "xyz",
         "gt_verts": "xyz", "origin": "vec3", "depth": "image", "K": "intrinsics", "cam_to_world": "pose",
         "init": "pose", "faces": "faces", "gt_faces": "faces", "v": "field", "v0": "field",
         **{name: "volume" for name in ("tsdf", "weight", "volume", "phi", "phi_live", "phi_global", "phi_g", "w_g",
                                        "phi_l", "w_l", "weight_live", "weight_global")}}


def _with_nan(a: np.ndarray, value: float) -> np.ndarray:
    b = a.copy()
    b.flat[min(5, b.size - 1)] = value
    return b


def _generic(arg: str, a: np.ndarray) -> list[tuple[str, object]]:
    kind = KINDS[arg]
    if kind == "mask":
        return [("int dtype", a.astype(np.int64)), ("wrong length", a[:-1])]
    if kind == "faces":
        one_past, negative = a.copy(), a.copy()
        one_past[0, 0], negative[0, 0] = a.max() + 1, -1      # the golden faces use every vertex: max + 1 == V
        return [("index out of range", a + a.max() + 1), ("index one past the last vertex", one_past),
                ("index -1", negative), ("float dtype", a.astype(np.float64)), ("2 columns", a[:, :2]),
                ("no faces", a[:0])]
    out = [("NaN", _with_nan(a, np.nan)), ("inf", _with_nan(a, np.inf))]
    if kind == "xyz":
        out += [("integer dtype", np.round(a).astype(np.int64)), ("2 columns", a[:, :2]), ("1-D", a.ravel()),
                ("empty", a[:0])]
    elif kind == "feat":
        out += [("integer dtype", np.round(a).astype(np.int64)), ("1-D", a[:, 0]), ("one row too few", a[:-1])]
    elif kind == "vec3":
        out += [("2 entries", a[:2])]
    elif kind == "image":
        out = [("negative", _with_nan(a, -0.5)), ("1-D", a.ravel()), ("integer dtype", (a * 1000).astype(np.int64))]
    elif kind == "intrinsics":
        out += [("2x3", a[:2]), ("negative focal length", a * [[-1], [1], [1]]), ("last row not 0 0 1", a + 0.5),
                ("fx 0", a * [[0], [1], [1]]), ("fy 0", a * [[1], [0], [1]]), ("fy -0.5", np.where(
                    np.arange(9).reshape(3, 3) == 4, -0.5, a))]
    elif kind == "pose":
        out += [("3x4", a[:3]), ("scaled rotation", a * [[2], [2], [2], [1]]), ("mirror", a * [[1], [1], [-1], [1]])]
    elif kind == "volume":
        out += [("2-D", a[0]), ("one voxel thick", a[:1]), ("integer dtype", np.round(a).astype(np.int64))]
    elif kind == "field":
        out += [("2 components", a[..., :2]), ("one voxel short", a[:-1])]
    return out


def _specific(fn: str, kw: dict) -> list[tuple[str, str, object]]:
    """(label, argument, value) for the function's own rules."""
    n = lambda key: len(kw[key])  # noqa: E731
    loss = fn.removesuffix("_grad")
    rules = {
        "farthest_point_sample": lambda: [("npoint 0", "npoint", 0), ("npoint > N", "npoint", n("points") + 1),
                                          ("npoint float", "npoint", 2.0)],
        "ball_query": lambda: [("radius 0", "radius", 0.0), ("radius < 0", "radius", -0.25),
                               ("radius NaN", "radius", np.nan), ("nsample 0", "nsample", 0),
                               ("nsample float", "nsample", 4.5)],
        "knn": lambda: [("k 0", "k", 0), ("k > N", "k", n("points") + 1)],
        "interpolate_three_nn": lambda: [("two known points", "known", kw["known"][:2]), ("power 0", "power", 0.0),
                                         ("power < 0", "power", -1.0)],
        "estimate_normals": lambda: [("k 2", "k", 2), ("k > N", "k", n("points") + 1)],
        "cosine_loss": lambda: [("eps < 0", "eps", -1e-8)],
        "point_to_plane_loss": lambda: [("unknown anchor", "anchor", "nearest"), ("anchor gt without gt", "gt", None)],
        "combined_loss": lambda: [("lambda_pp < 0", "lambda_pp", -1.0), ("lambda_cos < 0", "lambda_cos", -0.5)],
        "scene_flow_metrics": lambda: [("unknown protocol", "protocol", "kitti")],
        "project_to_depth": lambda: [("height 0", "height", 0), ("width < 0", "width", -3)],
        "integrate_tsdf": lambda: [("tsdf beyond 1", "tsdf", kw["tsdf"] * 1.5),
                                   ("negative weight", "weight", -kw["weight"] - 1),
                                   ("voxel_size 0", "voxel_size", 0.0), ("trunc_voxels 0", "trunc_voxels", 0.0),
                                   ("max_weight below 1", "max_weight", 0.5)],
        "raycast": lambda: [("height 0", "height", 0), ("width 0", "width", 0), ("voxel_size < 0", "voxel_size", -1.0)],
        "extract_mesh": lambda: [("tsdf beyond 1", "tsdf", kw["tsdf"] * 1.5), ("voxel_size 0", "voxel_size", 0.0)],
        "point_to_plane_icp": lambda: [("iterations 0", "iterations", 0), ("max_distance 0", "max_distance", 0.0),
                                       ("no match within max_distance", "max_distance", 1e-9),
                                       ("five matches", "src", np.r_[kw["src"][:5], kw["src"][5:] + 1.0]),
                                       ("dst_normals one row short", "dst_normals", kw["dst_normals"][:-1])],
        "refine_field": lambda: [("iterations < 0", "iterations", -1), ("step 0", "step", 0.0),
                                 ("phi_global another shape", "phi_global", kw["phi_global"][:-1])],
        "fuse": lambda: [("phi_l another shape", "phi_l", kw["phi_l"][:-1]),
                         ("negative weight", "w_g", kw["w_g"] - 0.5)],
        "killing_fusion": lambda: [("iterations < 0", "iterations", -1), ("step 0", "step", 0.0)],
        "sobolev_fusion": lambda: [("iterations < 0", "iterations", -1), ("step 0", "step", 0.0),
                                   ("kernel_size even", "kernel_size", 4)],
        "flownet3d_forward": lambda: [
            ("fewer points than sa1 samples", "pc1", kw["pc1"][:100]),
            ("rgb variant without feat1", "feat1", None),
            ("params missing an entry", "params", {k: v for k, v in kw["params"].items() if k != "sa1.mlp.0.conv.bias"}),
            ("params misshapen", "params", {**kw["params"], "head.conv.bias": np.zeros(4)}),
            ("params NaN", "params", {**kw["params"], "fp.mlp.0.conv.weight": _with_nan(
                kw["params"]["fp.mlp.0.conv.weight"], np.nan)}),
        ],
    }.get(loss, list)()
    if "mask" in kw:
        rules.append(("mask selects nothing", "mask", np.zeros(len(kw["mask"]), bool)))
    return rules


def bad_inputs() -> list[tuple[str, str, dict, str]]:
    out = []
    for fn, kw in _valid().items():
        for arg, value in kw.items():
            if isinstance(value, np.ndarray):
                out += [(fn, f"{arg} {label}", {**kw, arg: bad}, arg) for label, bad in _generic(arg, value)]
        for label, arg, value in _specific(fn, kw):
            extra = {"anchor": "gt"} if label == "anchor gt without gt" else {}
            # the reference's sobolev_kernel names its argument "size" (sobolev_fusion's kernel_size)
            named = "size" if (fn, arg) == ("sobolev_fusion", "kernel_size") else arg
            out.append((fn, label, {**kw, **extra, arg: value}, named))
    return out
