"""Truncated signed distance volumes: KinectFusion integration, ray casting, interpolation, meshing.

Conventions (docs/SPECIFICATION.md, Dynamic reconstruction):
- Voxel (i, j, k) has its centre at `origin + (i, j, k) * voxel_size`; arrays are indexed [i, j, k]
  and the voxel axes are the world axes.
- TSDF values are normalised to [-1, 1] (positive in front of the surface, seen from the camera);
  the truncation is mu = trunc_voxels * voxel_size.
- A voxel no depth measurement has reached has weight 0; its TSDF value is 1 by convention
  (`empty_volume`), so unobserved space reads as "far in front of any surface".
- Voxel coordinates are continuous indices: the point `origin + c * voxel_size` has voxel coordinates c.
"""
from __future__ import annotations

import numpy as np
import skimage.measure
import trimesh

from ._checks import as_float_array, as_int, as_points, as_positive
from .camera import check_depth, check_intrinsics, check_pose, project_points


def empty_volume(shape) -> tuple[np.ndarray, np.ndarray]:
    """An unobserved volume: TSDF 1 and weight 0 everywhere, float64, of `shape` (X, Y, Z)."""
    shape = tuple(as_int(s, "shape", low=2) for s in shape)
    if len(shape) != 3:
        raise ValueError(f"shape must have three entries (X, Y, Z), got {shape}")
    return np.ones(shape), np.zeros(shape)


def check_volume(volume, name: str, channels: bool = False) -> np.ndarray:
    """A finite float64 `(X, Y, Z)` volume (`(X, Y, Z, C)` with `channels`), every side at least 2."""
    vol = as_float_array(volume, name, shape=(None,) * (4 if channels else 3))
    if min(vol.shape[:3]) < 2:
        raise ValueError(f"{name} must be at least 2 voxels along each axis, got shape {vol.shape}")
    return vol


def check_tsdf(tsdf, weight) -> tuple[np.ndarray, np.ndarray]:
    """A TSDF volume with values in [-1, 1] and a non-negative weight volume of the same shape."""
    tsdf = check_volume(tsdf, "tsdf")
    weight = check_volume(weight, "weight")
    if weight.shape != tsdf.shape:
        raise ValueError(f"weight has shape {weight.shape} but tsdf has {tsdf.shape}; they must match")
    if np.abs(tsdf).max() > 1:
        raise ValueError(f"tsdf must be normalised to [-1, 1], got values up to {np.abs(tsdf).max():.6g} in magnitude")
    if weight.min() < 0:
        raise ValueError(f"weight must be >= 0, got {weight.min():.6g}")
    return tsdf, weight


def check_grid(origin, voxel_size) -> tuple[np.ndarray, float]:
    return as_float_array(origin, "origin", shape=(3,)), as_positive(voxel_size, "voxel_size")


def check_max_weight(max_weight) -> float:
    """A weight cap >= 1 (one frame has weight 1); inf means no cap."""
    if isinstance(max_weight, bool) or not isinstance(max_weight, (int, float, np.integer, np.floating)) \
            or not max_weight >= 1:
        raise ValueError(f"max_weight must be a number >= 1 (inf for no cap), got {max_weight!r}")
    return float(max_weight)


def voxel_centres(shape, origin, voxel_size) -> np.ndarray:
    """World coordinates of every voxel centre, `(X, Y, Z, 3)`."""
    i, j, k = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    return origin + np.stack([i, j, k], axis=-1) * voxel_size


# --- integration -----------------------------------------------------------------------------------

def integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, voxel_size, trunc_voxels=4, max_weight=np.inf):
    r"""KinectFusion's projective TSDF update with Curless and Levoy's running average.

    For every voxel centre :math:`\mathbf x`, with :math:`\mathbf p = R^\top(\mathbf x - \mathbf t)` in the camera
    and :math:`(u, v)` its nearest pixel:

    .. math::
        \eta = D(u, v) - p_z, \qquad d = \min\!\left(1, \frac{\eta}{\mu}\right), \qquad
        F \leftarrow \frac{W F + d}{W + 1}, \qquad W \leftarrow \min(W + 1, W_{\max})

    Voxels off the image, behind the camera (:math:`p_z \le 0`), on pixels without depth, or more than
    :math:`\mu` behind the surface (:math:`\eta < -\mu`) are left unchanged. :math:`\eta` is measured along
    the optical axis (as KinectFusion's implementation does), not along the ray. (Open3D's legacy
    `UniformTSDFVolume` scales it to the distance along the ray, so its TSDF differs from this one
    away from the image centre; the tests compare meshes, whose zero level is the same.)
    Returns new `(tsdf, weight)` arrays; the inputs are not modified.
    """
    tsdf, weight = check_tsdf(tsdf, weight)
    depth = check_depth(depth)
    K = check_intrinsics(K)
    T = check_pose(cam_to_world)
    origin, voxel_size = check_grid(origin, voxel_size)
    mu = as_positive(trunc_voxels, "trunc_voxels") * voxel_size
    max_weight = check_max_weight(max_weight)
    height, width = depth.shape
    tsdf, weight = tsdf.copy(), weight.copy()
    ny, nz = tsdf.shape[1:]
    j, k = np.meshgrid(np.arange(ny), np.arange(nz), indexing="ij")
    for i in range(tsdf.shape[0]):  # one (Y, Z) slab at a time keeps memory at O(Y Z)
        x = origin + np.stack([np.full_like(j, i), j, k], axis=-1).reshape(-1, 3) * voxel_size
        z, u, v = project_points(x, K, T)
        col = np.floor(u + 0.5)
        row = np.floor(v + 0.5)
        on_image = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        measured = np.zeros_like(z)
        measured[on_image] = depth[row[on_image].astype(np.int64), col[on_image].astype(np.int64)]
        eta = measured - z
        update = on_image & (measured > 0) & (eta >= -mu)
        d = np.minimum(1.0, eta[update] / mu)
        F = tsdf[i].reshape(-1)
        W = weight[i].reshape(-1)
        F[update] = (W[update] * F[update] + d) / (W[update] + 1.0)
        W[update] = np.minimum(W[update] + 1.0, max_weight)
        tsdf[i], weight[i] = F.reshape(ny, nz), W.reshape(ny, nz)
    return tsdf, weight


# --- interpolation and gradients -------------------------------------------------------------------

def _cells(shape, coords):
    """Lower corner index (N, 3), fraction (N, 3) and 'not clamped' flags (N, 3) of voxel coordinates."""
    size = np.asarray(shape[:3], dtype=np.float64)
    clamped = np.clip(coords, 0.0, size - 1.0)
    inside = (coords >= 0.0) & (coords <= size - 1.0)
    lower = np.minimum(np.floor(clamped), size - 2.0).astype(np.int64)
    return lower, clamped - lower, inside


def trilinear_sample(volume, coords_vox) -> np.ndarray:
    r"""Trilinear interpolation of `volume` at continuous voxel coordinates `coords_vox` (N, 3).

    .. math:: f(\mathbf c) = \sum_{a,b,c \in \{0,1\}} w_a(f_x)\, w_b(f_y)\, w_c(f_z)\, V[i_0{+}a,\, j_0{+}b,\, k_0{+}c],
              \quad w_0(f) = 1 - f,\ w_1(f) = f

    Coordinates are clamped to [0, n - 1] per axis (the border value extends outwards). `volume` is
    `(X, Y, Z)` (returns `(N,)`) or `(X, Y, Z, C)` (returns `(N, C)`).
    """
    vol = as_float_array(volume, "volume")
    if vol.ndim not in (3, 4) or min(vol.shape[:3]) < 2:
        raise ValueError(f"volume must have shape (X, Y, Z) or (X, Y, Z, C) with sides >= 2, got {vol.shape}")
    coords = as_points(coords_vox, "coords_vox")
    lower, f, _ = _cells(vol.shape, coords)
    out = 0.0
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                w = (f[:, 0] if a else 1 - f[:, 0]) * (f[:, 1] if b else 1 - f[:, 1]) * (f[:, 2] if c else 1 - f[:, 2])
                corner = vol[lower[:, 0] + a, lower[:, 1] + b, lower[:, 2] + c]
                out = out + (w[:, None] * corner if vol.ndim == 4 else w * corner)
    return out


def trilinear_derivative(volume, coords_vox) -> np.ndarray:
    r"""Exact derivative of `trilinear_sample(volume, c)` with respect to c, `(N, 3)` (or `(N, C, 3)`).

    .. math:: \frac{\partial f}{\partial c_x} = \sum_{a,b,c} (2a - 1)\, w_b(f_y)\, w_c(f_z)\, V[i_0{+}a, j_0{+}b, k_0{+}c]

    and likewise for y and z; zero along an axis where the coordinate is clamped (outside [0, n - 1]).
    This is the gradient of the interpolant, used where an energy must be differentiated exactly.
    """
    vol = as_float_array(volume, "volume")
    if vol.ndim not in (3, 4) or min(vol.shape[:3]) < 2:
        raise ValueError(f"volume must have shape (X, Y, Z) or (X, Y, Z, C) with sides >= 2, got {vol.shape}")
    coords = as_points(coords_vox, "coords_vox")
    lower, f, inside = _cells(vol.shape, coords)
    deriv = []
    for axis in range(3):
        total = 0.0
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    bits = (a, b, c)
                    w = np.ones(len(coords))
                    for ax in range(3):
                        if ax == axis:
                            w = w * (1.0 if bits[ax] else -1.0)
                        else:
                            w = w * (f[:, ax] if bits[ax] else 1 - f[:, ax])
                    corner = vol[lower[:, 0] + a, lower[:, 1] + b, lower[:, 2] + c]
                    total = total + (w[:, None] * corner if vol.ndim == 4 else w * corner)
        mask = inside[:, axis]
        deriv.append(total * (mask[:, None] if vol.ndim == 4 else mask))
    return np.stack(deriv, axis=-1)


def sdf_gradient(volume) -> np.ndarray:
    r"""Per-voxel spatial gradient, `(X, Y, Z, 3)`, in TSDF units per voxel.

    Central differences inside, one-sided at the border (along each axis):

    .. math:: \partial_x \phi[i] = \tfrac12 (\phi[i+1] - \phi[i-1]), \quad
              \partial_x \phi[0] = \phi[1] - \phi[0], \quad \partial_x \phi[n-1] = \phi[n-1] - \phi[n-2]
    """
    phi = check_volume(volume, "volume")
    grad = np.zeros(phi.shape + (3,))
    for axis in range(3):
        p = np.moveaxis(phi, axis, 0)
        g = np.zeros_like(p)
        g[1:-1] = 0.5 * (p[2:] - p[:-2])  # central
        g[0] = p[1] - p[0]                # forward at the first voxel
        g[-1] = p[-1] - p[-2]             # backward at the last voxel
        grad[..., axis] = np.moveaxis(g, 0, axis)
    return grad


# --- ray casting ------------------------------------------------------------------------------------

def _observed_everywhere(weight, coords) -> np.ndarray:
    """True where all 8 voxels around each voxel coordinate have weight > 0."""
    lower, _, _ = _cells(weight.shape, coords)
    ok = np.ones(len(coords), dtype=bool)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                ok &= weight[lower[:, 0] + a, lower[:, 1] + b, lower[:, 2] + c] > 0
    return ok


def pixel_rays(K, cam_to_world, height, width) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and unit world ray directions (H * W, 3) through every pixel centre, row-major."""
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(height * width)], axis=1)
    rays = np.linalg.solve(K, pixels.T).T @ cam_to_world[:3, :3].T
    return cam_to_world[:3, 3], rays / np.linalg.norm(rays, axis=1, keepdims=True)


def raycast(tsdf, weight, K, cam_to_world, height, width, origin, voxel_size):
    r"""First zero crossing of the TSDF along each pixel's ray: the surface as the camera sees it.

    Each ray :math:`\mathbf o + t \mathbf d` (unit :math:`\mathbf d`) is sampled every half voxel,
    :math:`t_n = t_0 + n\,s`, :math:`s = \tfrac12` voxel_size, between its entry into and exit from the box of
    voxel centres (from the camera when it is inside). The hit is the first :math:`n` with both samples
    observed (all 8 surrounding voxels have weight > 0) and :math:`F(t_n) > 0 \ge F(t_{n+1})`, refined linearly:

    .. math:: t^* = t_n + s \frac{F(t_n)}{F(t_n) - F(t_{n+1})}

    Normals are the trilinearly interpolated central-difference gradient (`sdf_gradient`), normalised
    (where it vanishes, the normal faces the camera: :math:`-\mathbf d`).
    Returns `points` and `normals`, each `(height, width, 3)` in world coordinates; misses are NaN.
    """
    tsdf, weight = check_tsdf(tsdf, weight)
    K = check_intrinsics(K)
    T = check_pose(cam_to_world)
    height = as_int(height, "height", low=1)
    width = as_int(width, "width", low=1)
    origin, voxel_size = check_grid(origin, voxel_size)
    o, d = pixel_rays(K, T, height, width)
    # slab intersection of every ray with the box [origin, origin + (n - 1) voxel_size]
    lo, hi = origin, origin + (np.asarray(tsdf.shape) - 1) * voxel_size
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    t_near = np.nanmax(np.where(d != 0, np.minimum(t1, t2), -np.inf), axis=1)
    t_far = np.nanmin(np.where(d != 0, np.maximum(t1, t2), np.inf), axis=1)
    inside_slab = np.all((d != 0) | ((o >= lo) & (o <= hi)), axis=1)
    t_near = np.maximum(t_near, 0.0)
    step = 0.5 * voxel_size
    t_hit = np.full(len(d), np.nan)
    active = inside_slab & (t_near + step <= t_far)

    def sample(idx, t):
        coords = (o + t[:, None] * d[idx] - origin) / voxel_size
        return trilinear_sample(tsdf, coords), _observed_everywhere(weight, coords)

    n = 0
    while active.any():
        idx = np.nonzero(active)[0]
        t_a = t_near[idx] + n * step
        f_a, ok_a = sample(idx, t_a)
        f_b, ok_b = sample(idx, t_a + step)
        crossing = ok_a & ok_b & (f_a > 0) & (f_b <= 0)
        t_hit[idx[crossing]] = t_a[crossing] + step * f_a[crossing] / (f_a[crossing] - f_b[crossing])
        active[idx[crossing]] = False
        active[idx[t_a + 2 * step > t_far[idx]]] = False  # the next pair would leave the box
        n += 1
    points = np.full((len(d), 3), np.nan)
    normals = np.full((len(d), 3), np.nan)
    hit = np.isfinite(t_hit)
    if hit.any():
        points[hit] = o + t_hit[hit, None] * d[hit]
        g = trilinear_sample(sdf_gradient(tsdf), (points[hit] - origin) / voxel_size)
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        normals[hit] = np.where(norm > 1e-12, g / np.maximum(norm, 1e-12), -d[hit])
    return points.reshape(height, width, 3), normals.reshape(height, width, 3)


# --- meshes -----------------------------------------------------------------------------------------

def extract_mesh(tsdf, weight, origin, voxel_size) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes (Lewiner, scikit-image) at level 0 over the cubes whose 8 voxels are all observed.

    Returns `verts (V, 3)` float64 in world units (`origin + voxel coordinates * voxel_size`) and
    `faces (F, 3)` int64, oriented so that face normals point towards positive TSDF (outwards).
    A volume without a zero crossing in its observed cubes gives an empty mesh.
    """
    tsdf, weight = check_tsdf(tsdf, weight)
    origin, voxel_size = check_grid(origin, voxel_size)
    observed = weight > 0
    # scikit-image reads a cube's mask at its upper corner: the cube spanning voxels (i..i+1, j..j+1,
    # k..k+1) is meshed where cube[i+1, j+1, k+1]; mark it there when its 8 voxels are observed
    cube = np.zeros_like(observed)
    cube[1:, 1:, 1:] = np.logical_and.reduce([
        observed[a:observed.shape[0] - 1 + a, b:observed.shape[1] - 1 + b, c:observed.shape[2] - 1 + c]
        for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    values = tsdf[observed]  # no crossing among the observed voxels: none in an observed cube
    if values.size == 0 or values.min() > 0 or values.max() < 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    try:
        verts, faces, _, _ = skimage.measure.marching_cubes(tsdf, level=0.0, mask=cube, method="lewiner",
                                                            gradient_direction="descent")  # outward normals (positive volume)
    except RuntimeError:  # "No surface found": the crossings lie outside the observed cubes
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return origin + verts.astype(np.float64) * voxel_size, faces.astype(np.int64)


def mesh_error(verts, faces, gt_verts, gt_faces) -> dict:
    r"""Distances from the reconstructed vertices to the ground-truth surface (trimesh, exact point-triangle).

    With :math:`d_i = \min_{\mathbf y \in S_{gt}} \|\mathbf v_i - \mathbf y\|`: `mean`, `median` and
    `rmse` :math:`= \sqrt{\operatorname{mean} d_i^2}`; `symmetric_mean` is
    :math:`\tfrac12(\operatorname{mean}_i d(\mathbf v_i, S_{gt}) + \operatorname{mean}_j d(\mathbf g_j, S))`.
    """
    verts = as_points(verts, "verts")
    gt_verts = as_points(gt_verts, "gt_verts")
    faces = _check_faces(faces, len(verts), "faces")
    gt_faces = _check_faces(gt_faces, len(gt_verts), "gt_faces")
    mesh = trimesh.Trimesh(verts, faces, process=False)
    gt_mesh = trimesh.Trimesh(gt_verts, gt_faces, process=False)
    _, d_rec, _ = trimesh.proximity.closest_point(gt_mesh, verts)
    _, d_gt, _ = trimesh.proximity.closest_point(mesh, gt_verts)
    return {"mean": float(np.mean(d_rec)), "median": float(np.median(d_rec)),
            "rmse": float(np.sqrt(np.mean(d_rec ** 2))),
            "symmetric_mean": float(0.5 * (np.mean(d_rec) + np.mean(d_gt)))}


def _check_faces(faces, n_verts: int, name: str) -> np.ndarray:
    arr = np.asarray(faces)
    if not np.issubdtype(arr.dtype, np.integer) or arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise ValueError(f"{name} must be a non-empty (F, 3) integer array, got dtype {arr.dtype}, shape {arr.shape}")
    if arr.min() < 0 or arr.max() >= n_verts:
        raise ValueError(f"{name} indexes vertices outside [0, {n_verts}): range [{arr.min()}, {arr.max()}]")
    return arr.astype(np.int64)
