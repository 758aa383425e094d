"""Rigid point-to-plane ICP (paper Eq. 1), linearised Gauss-Newton in 6 unknowns per iteration."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ._checks import as_float_array, as_int, as_points, as_positive, same_length
from .camera import check_pose

MIN_MATCHES = 6  # fewer matches cannot constrain 6 unknowns


def rodrigues(omega) -> np.ndarray:
    r"""Rotation matrix :math:`\exp([\boldsymbol\omega]_\times)` of an axis-angle vector (Rodrigues' formula).

    .. math:: R = I + \frac{\sin\theta}{\theta} [\boldsymbol\omega]_\times
                  + \frac{1 - \cos\theta}{\theta^2} [\boldsymbol\omega]_\times^2, \quad \theta = \|\boldsymbol\omega\|
    """
    w = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(w)
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:  # second-order Taylor expansion; exact to float64 precision here
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(theta) / theta * W + (1 - np.cos(theta)) / theta ** 2 * W @ W


def point_to_plane_step(p, q, n) -> np.ndarray:
    r"""One Gauss-Newton step of the point-to-plane energy for matched pairs (p_i, q_i, n_i).

    Residual :math:`r_i = \mathbf n_i^\top (\mathbf p_i - \mathbf q_i)`; for the update
    :math:`\mathbf p \mapsto \mathbf p + \boldsymbol\omega \times \mathbf p + \mathbf t` its Jacobian row is
    :math:`J_i = [(\mathbf p_i \times \mathbf n_i)^\top, \mathbf n_i^\top]`, and

    .. math:: \boldsymbol\xi = (\boldsymbol\omega, \mathbf t) = -\Big(\sum_i J_i^\top J_i\Big)^{+} \sum_i J_i^\top r_i

    (the pseudo-inverse gives the minimum-norm step when the geometry leaves a motion unconstrained,
    e.g. sliding along a plane).
    """
    r = np.einsum("ij,ij->i", n, p - q)               # (M,)
    J = np.concatenate([np.cross(p, n), n], axis=1)   # (M, 6)
    return -np.linalg.pinv(J.T @ J) @ (J.T @ r)


def point_to_plane_icp(src, dst, dst_normals, init=None, iterations=20, max_distance=0.05,
                       tolerance=1e-10, return_info=False):
    r"""Rigid transform aligning `src` to the surface sampled by (`dst`, `dst_normals`): paper Eq. 1.

    .. math:: T = \arg\min_T \sum_i \big(\mathbf n_{j(i)}^\top (T \mathbf x_i - \mathbf y_{j(i)})\big)^2

    with :math:`j(i)` the nearest neighbour of :math:`T\mathbf x_i` in `dst`, recomputed every iteration;
    pairs farther apart than `max_distance` (units of the points; 5 cm for metric scene data) are
    rejected. Each iteration solves the linearised 6x6 system (`point_to_plane_step`) and composes
    :math:`T \leftarrow \exp(\boldsymbol\xi) T`. Stops after `iterations` or when
    :math:`\|\boldsymbol\xi\| <` `tolerance`. Fewer than 6 matches is a `ValueError` (never a silent identity).

    Returns the 4x4 `src -> dst` transform; with `return_info`, also a dict with `iterations` (run),
    `matches`, `fitness` (matched fraction) and `rmse` (point-to-plane, of the final matches).
    """
    src = as_points(src, "src")
    dst = as_points(dst, "dst")
    dst_normals = as_points(dst_normals, "dst_normals")
    same_length(dst, dst_normals, "dst", "dst_normals")
    init = np.eye(4) if init is None else init
    T = check_pose(as_float_array(init, "init", shape=(4, 4)), "init").copy()
    iterations = as_int(iterations, "iterations", low=1)
    max_distance = as_positive(max_distance, "max_distance")
    tolerance = as_positive(tolerance, "tolerance", allow_zero=True)
    tree = cKDTree(dst)
    info = {}
    for it in range(1, iterations + 1):
        p = src @ T[:3, :3].T + T[:3, 3]
        dist, j = tree.query(p, k=1)
        keep = dist <= max_distance
        if keep.sum() < MIN_MATCHES:
            raise ValueError(
                f"point_to_plane_icp: only {int(keep.sum())} of {len(src)} src points have a dst point within "
                f"max_distance={max_distance} at iteration {it} (need {MIN_MATCHES}); increase max_distance "
                "or give a better init")
        xi = point_to_plane_step(p[keep], dst[j[keep]], dst_normals[j[keep]])
        step = np.eye(4)
        step[:3, :3] = rodrigues(xi[:3])
        step[:3, 3] = xi[3:]
        T = step @ T
        info = {"iterations": it, "matches": int(keep.sum())}
        if np.linalg.norm(xi) < tolerance:
            break
    if return_info:
        p = src @ T[:3, :3].T + T[:3, 3]
        dist, j = tree.query(p, k=1)
        keep = dist <= max_distance
        r = np.einsum("ij,ij->i", dst_normals[j[keep]], p[keep] - dst[j[keep]])
        info.update(fitness=float(keep.mean()), rmse=float(np.sqrt(np.mean(r ** 2))) if keep.any() else float("nan"))
        return T, info
    return T
