"""Diagnoses: when a port fails, say which known convention its answer follows, if any.

Real libraries differ from the protocol in a handful of well-known ways (tie order, ``<`` or ``<=`` at
the radius, nearest-first or index order in a ball, the sampling order of FPS, the centre of a normal's
PCA, the TSDF measured along the ray, voxel-corner or voxel-centre origins, meshing unobserved cubes
or the cubes next to the observed ones, the faces' winding). `diagnose` looks at a failing output and
returns one sentence naming the difference and the protocol's rule, or None; `compare.compare`
appends it to the failure message, so
``ball_query(at_radius): got 3 at index (0, 0), reference 0, tolerance exact; point 3 lies exactly at
the radius ...``. A diagnosis only explains: it never turns a failure into a pass.
"""
from __future__ import annotations

import numpy as np

import reference


def _rows(got, want):
    """The first row where two index arrays differ, or None."""
    g, w = np.asarray(got), np.asarray(want)
    if g.shape != w.shape:
        return None
    bad = np.flatnonzero((g != w).reshape(len(w), -1).any(axis=1)) if w.ndim > 1 else ([0] if (g != w).any() else [])
    return int(bad[0]) if len(bad) else None


def _indices(a) -> np.ndarray:
    """Indices as int64 (a library's unsigned indices would wrap around in differences)."""
    return np.asarray(a).astype(np.int64)


def _d2(points, query):
    return np.sum((np.asarray(points, np.float64) - np.asarray(query, np.float64)) ** 2, axis=1)


def knn(got, want, kw):
    idx, widx = _indices(got[1]), _indices(want[1])
    m = _rows(idx, widx)
    if m is None or idx.min() < 0 or idx.max() >= len(kw["points"]):
        return None
    d2 = _d2(kw["points"], kw["queries"][m])
    k = widx.shape[1]
    kth = np.sort(d2)[k - 1]
    far = [j for j in idx[m] if d2[j] > kth]
    if far:
        return (f"point {far[0]} (d^2 = {d2[far[0]]:.9g}) is not among the {k} nearest of query {m} (the "
                f"{k}-th nearest is at d^2 = {kth:.9g}): the neighbours are wrong, not merely ordered otherwise")
    if len(set(idx[m])) < k:
        return f"query {m}'s neighbours repeat an index ({idx[m].tolist()}): the k neighbours are distinct points"
    p = int(np.flatnonzero(idx[m] != widx[m])[0])
    a, b = int(idx[m, p]), int(widx[m, p])
    if np.array_equal(np.sort(d2[idx[m]]), np.sort(d2[widx[m]])) and d2[a] == d2[b]:
        return (f"a tie: points {a} and {b} are equally far from query {m} (d^2 = {d2[a]:.9g}); the protocol "
                f"breaks ties towards the lower index (it ranks by squared distance, then index)")
    if np.any(np.diff(d2[idx[m]]) < 0):
        return f"query {m}'s neighbours are not sorted by distance (d^2 = {d2[idx[m]].round(9).tolist()})"
    return None


def ball_query(got, want, kw):
    g, w = _indices(got), _indices(want)
    m = _rows(g, w)
    if m is None or g.min() < 0 or g.max() >= len(kw["points"]):
        return None
    d2 = _d2(kw["points"], kw["centers"][m])
    r2 = float(kw["radius"]) ** 2
    inside = np.flatnonzero(d2 < r2)
    at = [j for j in g[m] if d2[j] == r2]
    if at:
        return (f"point {at[0]} lies exactly at the radius (|x - c|^2 = r^2 = {r2:.9g}) and the port counts "
                f"it inside; the protocol compares strictly, d^2 < r^2 (FlowNet3D's CUDA kernel), so a point "
                f"at the radius is outside")
    if inside.size == 0:
        nearest = int(np.argmin(d2))
        tied = np.flatnonzero(d2 == d2[nearest]).tolist()
        if len(tied) > 1 and int(g[m, 0]) in tied:
            return (f"the ball around center {m} is empty and points {tied[:6]} are equally near it (d^2 = "
                    f"{d2[nearest]:.9g}): the protocol fills every slot with the lower index ({nearest}), the port "
                    f"with {int(g[m, 0])}")
        return (f"the ball around center {m} is empty: the protocol fills every slot with the nearest point "
                f"({nearest}, the lower index on ties), the port gave {g[m].tolist()}")
    outside = [j for j in g[m] if d2[j] > r2]
    if outside:
        return f"point {outside[0]} (d^2 = {d2[outside[0]]:.9g}) is outside the ball (r^2 = {r2:.9g})"
    found = list(dict.fromkeys(g[m].tolist()))          # distinct, in the port's order
    by_distance = sorted(inside.tolist(), key=lambda j: (d2[j], j))
    if found == by_distance[: len(found)] and found != inside[: len(found)].tolist():
        return (f"the port lists the points in the ball nearest first ({found[:6]}...); the protocol takes the "
                f"first nsample in increasing index order ({w[m][:6].tolist()}...), as FlowNet3D's CUDA kernel "
                f"does, and pads with the first found")
    if found == inside[: len(found)].tolist():
        return (f"the same points in the ball, padded otherwise: the protocol repeats the first index found "
                f"({w[m, 0]}) in the remaining slots, the port gave {g[m].tolist()}")
    return None


def farthest_point_sample(got, want, kw):
    g, w = _indices(got).reshape(-1), _indices(want).reshape(-1)
    if len(g) < len(w) and len(g) == len(set(g.tolist())):
        return (f"the port returned {len(g)} distinct indices for npoint = {len(w)}: the protocol returns npoint "
                f"distinct indices even where the cloud holds duplicate points (points at distance 0 from those "
                f"chosen are taken too, lower index first)")
    if g.shape != w.shape or g.min() < 0 or g.max() >= len(kw["points"]):
        return None
    if len(set(g.tolist())) < len(g):
        j = next(j for j in g.tolist() if g.tolist().count(j) > 1)
        return (f"index {j} is chosen twice: the protocol excludes points already chosen, so the indices are "
                f"distinct even when the cloud holds duplicate points")
    if set(g.tolist()) == set(w.tolist()) and np.all(np.diff(g) > 0):
        return ("the same points in another order: the protocol returns them in the order they are chosen "
                "(index 0 first, then each time the farthest from those chosen), not sorted")
    x = np.asarray(kw["points"], np.float64)
    p = int(np.flatnonzero(g != w)[0])
    if p == 0:
        return f"the first index is {g[0]}: the protocol starts at index 0"
    dmin = np.min([_d2(x, x[s]) for s in w[:p]], axis=0)
    if dmin[g[p]] == dmin[w[p]]:
        return (f"a tie at step {p}: points {g[p]} and {w[p]} are equally far from those chosen "
                f"(d^2 = {dmin[w[p]]:.9g}); the protocol takes the lower index")
    return None


def _pca_normals(x, k, viewpoint, about_point: bool):
    _, idx = reference.knn(x, x, k)
    nbrs = x[idx]
    centre = x[:, None] if about_point else nbrs.mean(axis=1, keepdims=True)
    c = np.einsum("nki,nkj->nij", nbrs - centre, nbrs - centre)
    n = np.linalg.eigh(c)[1][:, :, 0]
    return np.where((np.einsum("ni,ni->n", n, viewpoint - x) < 0)[:, None], -n, n)


def estimate_normals(got, want, kw):
    x = np.asarray(kw["points"], np.float64)
    n = np.asarray(got, np.float64)
    if n.shape != x.shape or not np.isfinite(n).all():
        return None
    v = np.asarray(kw.get("viewpoint", (0.0, 0.0, 0.0)), np.float64)
    k = int(kw.get("k", 16))
    alt = _pca_normals(x, k, v, about_point=True)
    if np.abs(np.abs(np.einsum("ni,ni->n", n, alt)) - 1).max() < 1e-6 < np.abs(
            np.abs(np.einsum("ni,ni->n", np.asarray(want), alt)) - 1).max():
        return ("the port's normals are the PCA of each neighbourhood about the point itself; the protocol's PCA "
                "is about the neighbourhood's mean, C = sum (x_j - mean)(x_j - mean)^T / k")
    return None


# ---------------------------------------------------------------------------------------------- volumes
def _agreement(got, alt, tol) -> float:
    g, a = np.asarray(got, np.float64), np.asarray(alt, np.float64)
    return float(np.mean(np.abs(g - a) <= tol.bound(a))) if g.shape == a.shape else 0.0


def _integrate_along_ray(kw, want):
    """The reference's integration with eta measured along the ray through the voxel's pixel (eta
    times the pixel's ray length per unit depth), derived from the reference's own update."""
    from reference.camera import project_points
    from reference.tsdf import voxel_centres

    f_in, w_in = np.asarray(kw["tsdf"], np.float64), np.asarray(kw["weight"], np.float64)
    f_out, w_out = (np.asarray(a, np.float64) for a in want)
    K = np.asarray(kw["K"], np.float64)
    _, u, v = project_points(voxel_centres(f_in.shape, np.asarray(kw["origin"], np.float64), kw["voxel_size"]).reshape(-1, 3),
                             K, np.asarray(kw["cam_to_world"], np.float64))
    with np.errstate(invalid="ignore"):
        ray = np.sqrt(1 + ((np.floor(u + 0.5) - K[0, 2]) / K[0, 0]) ** 2
                      + ((np.floor(v + 0.5) - K[1, 2]) / K[1, 1]) ** 2).reshape(f_in.shape)
    updated = (w_out != w_in) | (f_out != f_in)                       # F' = (W F + d) / (W + 1)
    d = np.where(updated, f_out * (w_in + 1) - w_in * f_in, np.nan)
    keep = updated & (d * ray >= -1)
    cap = float(kw.get("max_weight", np.inf))
    f_alt = np.where(keep, (w_in * f_in + np.minimum(1.0, d * ray)) / (w_in + 1), f_in)
    w_alt = np.where(keep, np.minimum(w_in + 1, cap), w_in)
    return f_alt, w_alt


def integrate_tsdf(got, want, kw, tol):
    if not isinstance(got, (tuple, list)) or len(got) != 2:
        return None
    candidates = {
        "the TSDF measured along the ray (eta times the ray length per unit depth at the voxel's pixel, as "
        "Open3D's legacy UniformTSDFVolume does); the protocol measures eta = D(u, v) - z along the optical "
        "axis (KinectFusion)": lambda: _integrate_along_ray(kw, want),
        "voxel centres half a voxel off (a voxel-corner origin: centres at origin + (i + 1/2) voxel_size); the "
        "protocol's voxel (i, j, k) has its centre at origin + (i, j, k) voxel_size": lambda: reference.integrate_tsdf(
            **{**kw, "origin": np.asarray(kw["origin"], np.float64) + 0.5 * kw["voxel_size"]}),
    }
    base = min(_agreement(got[0], want[0], tol), _agreement(got[1], want[1], tol))
    best = None
    for text, alt in candidates.items():
        a = alt()
        score = min(_agreement(got[0], a[0], tol), _agreement(got[1], a[1], tol))
        if score > max(base, 0.98) and (best is None or score > best[0]):
            best = (score, text)
    if best is None:
        return None
    n = np.size(got[0])
    miss = int(round((1 - best[0]) * n))
    return f"it matches {best[1]}" + (f" (on all but {miss} of {n} voxels)" if miss else " (on every voxel)")


def _same_vertex_set(verts, alt_verts, scale) -> bool:
    from scipy.spatial import cKDTree

    v, a = np.asarray(verts, np.float64), np.asarray(alt_verts, np.float64)
    if len(v) != len(a) or len(v) == 0:
        return False
    d1, _ = cKDTree(a).query(v)
    d2, _ = cKDTree(v).query(a)
    return max(d1.max(), d2.max()) <= 1e-4 * scale


def extract_mesh(got, want, kw):
    if not isinstance(got, (tuple, list)) or len(got) != 2:
        return None
    s = float(kw["voxel_size"])
    candidates = {
        "the vertices of every cube meshed, observed or not (no mask): the protocol meshes only the cubes whose "
        "8 voxels are observed (weight > 0)": lambda: _unmasked_vertices(kw),
        "vertices half a voxel off (a voxel-corner origin): the protocol's voxel (i, j, k) has its centre at "
        "origin + (i, j, k) voxel_size": lambda: reference.extract_mesh(kw["tsdf"], kw["weight"], np.asarray(
            kw["origin"], np.float64) + 0.5 * s, s)[0],
        "those of the cubes one voxel below the observed ones (scikit-image's mask set at each observed cube's "
        "lower corner; scikit-image reads a cube's mask at its upper corner, (i+1, j+1, k+1) for the cube "
        "(i..i+1, j..j+1, k..k+1))": lambda: _lower_corner_mask_vertices(kw),
    }
    for text, alt in candidates.items():
        verts = alt()
        if _same_vertex_set(got[0], verts, s) and not _same_vertex_set(want[0], verts, s):
            return f"the port's vertices are {text}"
    return None


def _lower_corner_mask_vertices(kw):
    import skimage.measure

    tsdf, observed = np.asarray(kw["tsdf"], np.float64), np.asarray(kw["weight"]) > 0
    nx, ny, nz = observed.shape
    mask = np.zeros_like(observed)
    mask[:-1, :-1, :-1] = np.logical_and.reduce([observed[a:nx - 1 + a, b:ny - 1 + b, c:nz - 1 + c]
                                                 for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    try:
        verts = skimage.measure.marching_cubes(tsdf, level=0.0, mask=mask)[0]
    except (ValueError, RuntimeError):                  # nothing to mesh
        return np.zeros((0, 3))
    return np.asarray(kw["origin"], np.float64) + verts * float(kw["voxel_size"])


def _unmasked_vertices(kw):
    import skimage.measure

    tsdf = np.asarray(kw["tsdf"], np.float64)
    if tsdf.min() > 0 or tsdf.max() < 0:
        return np.zeros((0, 3))
    verts = skimage.measure.marching_cubes(tsdf, level=0.0)[0]
    return np.asarray(kw["origin"], np.float64) + verts * float(kw["voxel_size"])


DIAGNOSES = {
    "knn": knn,
    "ball_query": ball_query,
    "farthest_point_sample": farthest_point_sample,
    "estimate_normals": estimate_normals,
    "extract_mesh": extract_mesh,
}
WITH_TOLERANCE = {"integrate_tsdf": integrate_tsdf}


def diagnose(fn: str, got, want, kwargs: dict, tol) -> str | None:
    """One sentence on the known convention the failing output follows, or None (never raises)."""
    try:
        if fn in WITH_TOLERANCE:
            return WITH_TOLERANCE[fn](got, want, kwargs, tol)
        if fn in DIAGNOSES:
            return DIAGNOSES[fn](got, want, kwargs)
    except Exception:  # a diagnosis must never hide the failure it explains
        return None
    return None
