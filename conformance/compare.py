"""Comparators: does a port's output match the reference's, and if not, where and by how much.

Every failure reads ``function(case): got X at index I, reference Y, tolerance T`` (the worst
element), so a port author sees the function, the input and the value at once. `COMPARATORS` maps a
function name to its comparator; functions without an entry compare their output structurally
(arrays, floats, tuples and dicts of them) with `compare_any`.
"""
from __future__ import annotations

import numpy as np
import pytest

import reference

from .tolerances import EXACT, THRESHOLD_SLACK, Tol


def _fmt(x) -> str:
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.9g}"
    if isinstance(x, np.ndarray) and x.ndim == 0:
        return _fmt(x.item())
    return repr(x.tolist() if isinstance(x, np.ndarray) else x)


def fail(fn: str, case: str, got, index, want, tol, note: str = "") -> None:
    index = tuple(int(i) for i in index) if isinstance(index, (tuple, np.ndarray)) else index
    msg = f"{fn}({case}): got {_fmt(got)} at index {index!r}, reference {_fmt(want)}, tolerance {tol}"
    pytest.fail(msg + (f" ({note})" if note else ""), pytrace=False)


def as_array(fn: str, case: str, got, want: np.ndarray, what: str = "") -> np.ndarray:
    """`got` as a NumPy array of `want`'s shape and kind (integer outputs must be integers)."""
    where = f" {what}" if what else ""
    try:
        arr = np.asarray(got)
    except Exception as exc:  # an object NumPy cannot read
        pytest.fail(f"{fn}({case}): output{where} is not an array: {type(got).__name__} ({exc})", pytrace=False)
    if arr.shape != want.shape:
        pytest.fail(f"{fn}({case}): got shape {arr.shape}{where}, reference shape {want.shape}", pytrace=False)
    if np.issubdtype(want.dtype, np.integer) and not np.issubdtype(arr.dtype, np.integer):
        pytest.fail(f"{fn}({case}): got dtype {arr.dtype}{where}, reference {want.dtype} (indices are integers)",
                    pytrace=False)
    if np.issubdtype(want.dtype, np.floating) and not (np.issubdtype(arr.dtype, np.floating)
                                                       or np.issubdtype(arr.dtype, np.integer)):
        pytest.fail(f"{fn}({case}): got dtype {arr.dtype}{where}, reference {want.dtype}", pytrace=False)
    return arr


def assert_close(fn: str, case: str, got, want, tol: Tol, what: str = "") -> None:
    """Element-wise ``|got - want| <= atol + rtol |want|``; NaN only where the reference has NaN."""
    want = np.asarray(want)
    got = as_array(fn, case, got, want, what)
    note = what
    if want.size == 0:
        return
    if np.issubdtype(want.dtype, np.integer) or tol == EXACT:
        bad = got != want
        if bad.any():
            i = np.argwhere(bad)[0]
            fail(fn, case, got[tuple(i)], i, want[tuple(i)], EXACT, note)
        return
    g, w = got.astype(np.float64), want.astype(np.float64)
    nan_w, nan_g = np.isnan(w), np.isnan(g)
    if (nan_w != nan_g).any():
        i = np.argwhere(nan_w != nan_g)[0]
        fail(fn, case, g[tuple(i)], i, w[tuple(i)], tol, note)
    with np.errstate(invalid="ignore"):
        excess = np.where(nan_w, -np.inf, np.abs(g - w) - tol.bound(w))
    excess[np.isnan(excess)] = np.inf          # an inf where the reference is finite, or the converse
    if (excess > 0).any():
        i = np.unravel_index(int(np.argmax(excess)), excess.shape)
        fail(fn, case, g[i], i if g.ndim else (), w[i], tol, note)


def compare_any(fn: str, case: str, got, want, kwargs: dict, tol: Tol) -> None:
    """Structural comparison: tuples element by element, dicts key by key, arrays and scalars closely."""
    if isinstance(want, tuple):
        if not isinstance(got, (tuple, list)) or len(got) != len(want):
            pytest.fail(f"{fn}({case}): got {type(got).__name__} of length {len(got) if hasattr(got, '__len__') else '-'}, "
                        f"reference a tuple of {len(want)}", pytrace=False)
        for i, (g, w) in enumerate(zip(got, want)):
            assert_close(fn, case, g, w, tol, what=f"output {i}")
    elif isinstance(want, dict):
        if not isinstance(got, dict):
            pytest.fail(f"{fn}({case}): got {type(got).__name__}, reference a dict", pytrace=False)
        for key, w in want.items():
            if key not in got:
                pytest.fail(f"{fn}({case}): output has no key {key!r} (reference keys {sorted(want)})", pytrace=False)
            assert_close(fn, case, got[key], w, tol, what=f"key {key!r}")
    else:
        assert_close(fn, case, got, want, tol)


def compare_knn(fn, case, got, want, kwargs, tol):
    if not isinstance(got, (tuple, list)) or len(got) != 2:
        pytest.fail(f"{fn}({case}): got {type(got).__name__}, reference a tuple (dist, idx)", pytrace=False)
    assert_close(fn, case, got[1], want[1], EXACT, what="idx")
    assert_close(fn, case, got[0], want[0], tol, what="dist")


def neighbourhood_spectrum(points: np.ndarray, k: int):
    """Eigenvalues (ascending) and eigenvectors of each point's k-neighbourhood covariance, float64."""
    _, idx = reference.knn(points, points, k)
    nbrs = points[idx]                                         # (N, k, 3)
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / k)


def compare_normals(fn, case, got, want, kwargs, tol):
    """Normals are defined up to what the neighbourhood determines, so this checks exactly that.

    Every row: finite, unit length, orthogonal to each principal direction whose eigenvalue is
    separated from the smallest (for collinear points: the line), and not facing away from the
    viewpoint. Rows whose normal is unique (both larger eigenvalues separated, viewpoint off the
    tangent plane) must also equal the reference's, component by component.
    """
    x = np.asarray(kwargs["points"], dtype=np.float64)
    v = np.asarray(kwargs.get("viewpoint", (0.0, 0.0, 0.0)), dtype=np.float64)
    n = as_array(fn, case, got, want).astype(np.float64)
    if not np.isfinite(n).all():
        i = np.argwhere(~np.isfinite(n))[0]
        fail(fn, case, n[tuple(i)], i, want[tuple(i)], tol, "normals are never NaN")
    length = np.linalg.norm(n, axis=1)
    assert_close(fn, case, length, np.ones_like(length), tol, what="unit length |n|")
    lam, vecs = neighbourhood_spectrum(x, kwargs.get("k", 16))
    scale = np.maximum(lam[:, 2], 1e-300)
    separated = (lam[:, 1:] - lam[:, :1]) > 1e-2 * scale[:, None]   # (N, 2): e1, e2 well defined
    separated &= lam[:, 2:3] > 1e-20
    for j in (1, 2):
        along = np.abs(np.einsum("ni,ni->n", n, vecs[:, :, j]))
        bad = separated[:, j - 1] & (along > tol.atol)
        if bad.any():
            i = int(np.argmax(np.where(bad, along, -1)))
            fail(fn, case, along[i], (i,), 0.0, tol, f"|n . e{j}|: the normal must be orthogonal to the "
                 f"neighbourhood's principal direction {j}")
    to_view = v - x
    facing = np.einsum("ni,ni->n", n, to_view)
    bad = facing < -tol.atol * np.linalg.norm(to_view, axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        fail(fn, case, facing[i], (i,), abs(float(np.dot(want[i], to_view[i]))), tol,
             "n . (viewpoint - x) < 0: the normal faces away from the viewpoint")
    unique = separated.all(axis=1) & (np.abs(np.einsum("ni,ni->n", want, to_view))
                                      > 10 * tol.atol * np.linalg.norm(to_view, axis=1))
    assert_close(fn, case, n[unique], np.asarray(want)[unique], tol, what="normals whose direction is unique")


def _flow_errors(kwargs: dict):
    """Per valid point: error, relative error (both protocols' rules) and |gt|, as metrics.py."""
    p, g = np.asarray(kwargs["pred"], float), np.asarray(kwargs["gt"], float)
    m = kwargs.get("mask")
    if m is not None:
        p, g = p[m], g[m]
    err, gn = np.linalg.norm(p - g, axis=1), np.linalg.norm(g, axis=1)
    if kwargs.get("protocol", "flownet3d") == "hpl":
        rel = err / (gn + 1e-4)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(gn > 0, err / np.where(gn > 0, gn, 1.0), np.where(err == 0, 0.0, np.inf))
    return err, rel


def compare_metrics(fn, case, got, want, kwargs, tol):
    if not isinstance(got, dict):
        pytest.fail(f"{fn}({case}): got {type(got).__name__}, reference a dict with keys {sorted(want)}", pytrace=False)
    for key in want:
        if key not in got:
            pytest.fail(f"{fn}({case}): output has no key {key!r} (reference keys {sorted(want)})", pytrace=False)
    for key in ("n_points", "n_moving"):
        if int(got[key]) != got[key] or int(got[key]) != want[key]:
            fail(fn, case, got[key], key, want[key], EXACT)
    if not abs(float(got["epe"]) - want["epe"]) <= tol.bound(want["epe"]):
        fail(fn, case, got["epe"], "epe", want["epe"], tol)
    ade_g, ade_w = float(got["ade_deg"]), want["ade_deg"]
    if np.isnan(ade_g) != np.isnan(ade_w):
        fail(fn, case, ade_g, "ade_deg", ade_w, tol, "NaN exactly when n_moving == 0")
    if not np.isnan(ade_w):
        cg, cw = np.cos(np.radians(ade_g)), np.cos(np.radians(ade_w))
        if not abs(cg - cw) <= tol.bound(cw):
            fail(fn, case, ade_g, "ade_deg", ade_w, tol, f"on the mean cosine: got {cg:.9g}, reference {cw:.9g}")
    err, rel = _flow_errors(kwargs)
    n = err.size
    near = lambda values, t: np.abs(values - t) <= THRESHOLD_SLACK * (1 + t)  # noqa: E731
    for key, (t_abs, t_rel) in {"acc05": (0.05, 0.05), "acc10": (0.1, 0.1), "outliers": (0.3, 0.1)}.items():
        ambiguous = int(np.sum(near(err, t_abs) | near(rel, t_rel)))
        if not abs(float(got[key]) - want[key]) <= (ambiguous + 1e-6) / n:
            fail(fn, case, got[key], key, want[key], f"exact up to {ambiguous} point(s) within rounding of a threshold")


# ---------------------------------------------------------------------------------------------- reconstruction
def _nudge_pose(kw, rng, size=1e-7):
    T = np.array(kw["cam_to_world"], dtype=np.float64)
    T[:3, 3] += rng.normal(scale=size, size=3)
    return {**kw, "cam_to_world": T}


#: functions that round to pixels or voxels: how to move their input by a float32-sized amount (a
#: few float32 roundings of coordinates of ~1 m: 1e-7), small enough that the continuous part of the
#: output moves by less than the tolerance
PERTURB = {
    "integrate_tsdf": lambda kw, rng: {**_nudge_pose(kw, rng), "depth": np.asarray(kw["depth"]) * (
        1 + 1e-7 * rng.normal(size=np.shape(kw["depth"])))},
    "project_to_depth": lambda kw, rng: {**kw, "points_world": np.asarray(kw["points_world"]) + rng.normal(
        scale=1e-7, size=np.shape(kw["points_world"]))},
    "raycast": _nudge_pose,
}


def stable_elements(fn: str, kwargs: dict, want, tol: Tol, draws: int = 2) -> np.ndarray:
    """Where the reference's own answer survives perturbations of float32 size (`PERTURB`), per
    output element (voxel, pixel): only there is an answer owed. `want` is the unperturbed output."""
    rng = np.random.default_rng(0)
    parts = want if isinstance(want, tuple) else (want,)
    stable = np.ones(np.shape(parts[0])[: 3 if fn == "integrate_tsdf" else 2], dtype=bool)
    for _ in range(draws):
        again = getattr(reference, fn)(**PERTURB[fn](kwargs, rng))
        for w, a in zip(parts, again if isinstance(again, tuple) else (again,)):
            w, a = np.asarray(w, float), np.asarray(a, float)
            with np.errstate(invalid="ignore"):
                same = (np.abs(w - a) <= tol.bound(w)) | (np.isnan(w) & np.isnan(a))
            stable &= same.reshape(stable.shape + (-1,)).all(axis=-1)
    return stable


def compare_rounded(fn, case, got, want, kwargs, tol, stable=None):
    """Element-wise on the stable elements (the others are set to the reference's value); the
    message says how many were left out. A golden case brings its `stable` mask, computed when the
    case was generated (`conformance.generate`): computed here, it would come from the reference
    under test, and a changed reference would hide its own changes as "unstable"."""
    if stable is None:
        stable = stable_elements(fn, kwargs, want, tol)
    stable = np.asarray(stable, dtype=bool)
    note = f"{int((~stable).sum())} of {stable.size} elements unstable under float32-sized perturbation, not compared"
    if isinstance(want, tuple):
        if not isinstance(got, (tuple, list)) or len(got) != len(want):
            pytest.fail(f"{fn}({case}): got {type(got).__name__}, reference a tuple of {len(want)}", pytrace=False)
        pairs = [(as_array(fn, case, g, w, f"output {i}"), w, f"output {i}; ") for i, (g, w) in enumerate(zip(got, want))]
    else:
        pairs = [(as_array(fn, case, got, want), want, "")]
    for g, w, what in pairs:
        unstable = ~stable.reshape(stable.shape + (1,) * (w.ndim - stable.ndim))
        assert_close(fn, case, np.where(unstable, w, g), w, tol, what=what + note)


def compare_mesh(fn, case, got, want, kwargs, tol):
    """Marching-cubes meshes: the same vertices (as a set: their order is the implementation's), the
    same number of faces and total area, and the faces wound the same way as the reference's."""
    if not isinstance(got, (tuple, list)) or len(got) != 2:
        pytest.fail(f"{fn}({case}): got {type(got).__name__}, reference a tuple (verts, faces)", pytrace=False)
    verts = as_array(fn, case, got[0], want[0], "verts").astype(np.float64)
    faces = np.asarray(got[1])
    if faces.shape != want[1].shape or not np.issubdtype(faces.dtype, np.integer):
        pytest.fail(f"{fn}({case}): got faces of shape {faces.shape} and dtype {faces.dtype}, reference "
                    f"{want[1].shape} {want[1].dtype}", pytrace=False)
    if len(verts) == 0:
        return
    order_g, order_w = np.lexsort(np.round(verts, 6).T[::-1]), np.lexsort(np.round(want[0], 6).T[::-1])
    assert_close(fn, case, verts[order_g], want[0][order_w], tol, what="verts, sorted")
    if faces.min() < 0 or faces.max() >= len(verts):
        pytest.fail(f"{fn}({case}): faces index vertices outside [0, {len(verts)})", pytrace=False)
    area_g, facing_g = _faces(verts, faces, kwargs)
    area_w, facing_w = _faces(np.asarray(want[0], float), want[1], kwargs)
    if abs(facing_g - facing_w) > 0.02:                  # a few faces in saddle cubes may tilt either way
        fail(fn, case, facing_g, "fraction of faces facing positive TSDF", facing_w, "0.02",
             "the faces are oriented the other way round (the winding order decides the normal)")
    if not abs(area_g - area_w) <= tol.bound(area_w) * len(faces):
        fail(fn, case, area_g, "total area", area_w, tol, "the same vertices, triangulated differently")


def _faces(verts, faces, kwargs):
    """Total area, and the fraction of faces whose right-hand normal points up the TSDF gradient."""
    a, b, c = (verts[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    coords = np.clip(((a + b + c) / 3 - kwargs["origin"]) / kwargs["voxel_size"], 0, None)
    grad = reference.trilinear_sample(reference.sdf_gradient(kwargs["tsdf"]), coords)
    return 0.5 * np.linalg.norm(normal, axis=1).sum(), float(np.mean(np.einsum("ij,ij->i", normal, grad) > 0))


COMPARATORS = {
    "knn": compare_knn,
    "estimate_normals": compare_normals,
    "scene_flow_metrics": compare_metrics,
    "integrate_tsdf": compare_rounded,
    "project_to_depth": compare_rounded,
    "raycast": compare_rounded,
    "extract_mesh": compare_mesh,
}


def compare(fn: str, case: str, got, want, kwargs: dict, tol: Tol, stable=None) -> None:
    """The function's comparator; a failure gets the diagnosis of `conformance.diagnose` appended
    (``...; a tie: points 4 and 3 are equally far ...``) where the output follows a known convention.
    `stable`: a golden case's stored mask of the elements its input determines (`PERTURB` functions)."""
    try:
        if stable is not None and fn in PERTURB:
            compare_rounded(fn, case, got, want, kwargs, tol, stable=stable)
        else:
            COMPARATORS.get(fn, compare_any)(fn, case, got, want, kwargs, tol)
    except pytest.fail.Exception as exc:
        from .diagnose import diagnose

        hint = diagnose(fn, got, want, kwargs, tol)
        if not hint:
            raise
        raise pytest.fail.Exception(f"{exc.msg}; {hint}", pytrace=False) from None
