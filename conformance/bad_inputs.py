"""Bad input: what every function must reject with a `ValueError` naming the argument (SPEC.md).

`bad_inputs()` lists ``(function, label, kwargs, argument)``: a valid call with one argument broken.
Array arguments are broken in the generic ways of their kind (NaN, inf, integer dtype, wrong shape,
empty); the function-specific rules (``k > N``, a negative radius, an unknown protocol, a mask that
selects nothing, ...) are listed by hand.

Only what the protocol rejects under every reading is listed: a port may accept more (a batched
port may read a ``(1, N)`` mask as a batch of one; an integer viewpoint is a usable viewpoint), so
those are not bad input here (PROTOCOL.md, "Bad input").
"""
from __future__ import annotations

import numpy as np

from .cases import GRADIENTS, flows, lattice, rng_for, unit_rows
from .store import load_weights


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
    params, config = load_weights("tiny_rgb")
    base["flownet3d_forward"] = dict(params=params, pc1=lattice(r, 140, -2, 2), pc2=lattice(r, 150, -2, 2),
                                     feat1=r.uniform(size=(140, 3)), feat2=r.uniform(size=(150, 3)), config=config)
    return base


#: array arguments and their kind: "xyz" (N, 3) coordinates or flows, "feat" (N, C), "mask" (N,) bool,
#: "vec3" a (3,) vector
KINDS = {"points": "xyz", "centers": "xyz", "queries": "xyz", "known": "xyz", "unknown": "xyz",
         "known_feats": "feat", "pred": "xyz", "gt": "xyz", "pc1": "xyz", "pc2": "xyz", "normals2": "xyz",
         "mask": "mask", "viewpoint": "vec3", "feat1": "feat", "feat2": "feat"}


def _with_nan(a: np.ndarray, value: float) -> np.ndarray:
    b = a.copy()
    b.flat[min(5, b.size - 1)] = value
    return b


def _generic(arg: str, a: np.ndarray) -> list[tuple[str, object]]:
    kind = KINDS[arg]
    if kind == "mask":
        return [("int dtype", a.astype(np.int64)), ("wrong length", a[:-1])]
    out = [("NaN", _with_nan(a, np.nan)), ("inf", _with_nan(a, np.inf))]
    if kind == "xyz":
        out += [("integer dtype", np.round(a).astype(np.int64)), ("2 columns", a[:, :2]), ("1-D", a.ravel()),
                ("empty", a[:0])]
    elif kind == "feat":
        out += [("integer dtype", np.round(a).astype(np.int64)), ("1-D", a[:, 0]), ("one row too few", a[:-1])]
    else:
        out += [("2 entries", a[:2])]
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
        "flownet3d_forward": lambda: [
            ("fewer points than sa1 samples", "pc1", kw["pc1"][:100]),
            ("rgb variant without feat1", "feat1", None),
            ("params missing an entry", "params", {k: v for k, v in kw["params"].items() if k != "sa1.mlp.0.conv.bias"}),
            ("params misshapen", "params", {**kw["params"], "head.conv.bias": np.zeros(4)}),
            ("params NaN", "params", {**kw["params"], "fp.mlp.0.conv.weight": _with_nan(kw["params"]["fp.mlp.0.conv.weight"], np.nan)}),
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
            out.append((fn, label, {**kw, **extra, arg: value}, arg))
    return out
