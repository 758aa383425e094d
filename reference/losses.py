r"""The training losses of FlowNet3D++ and their hand-written gradients with respect to `pred`.

Each loss is a mean over the valid points :math:`V = \{i : \text{mask}_i\}` (docs/SPECIFICATION.md, Losses). Its
gradient `*_grad` sits directly below it, written out by hand (micrograd style) and checked by the
tests against central finite differences; the fast path's autograd is checked against these.

A mask that selects no point is an error: a mean over nothing is undefined and would otherwise
come back as a silent NaN.
"""
from __future__ import annotations

import numpy as np
from ._checks import as_matching_points, as_nonempty_mask, as_points, as_positive
from .neighbours import knn


def _flow_pair(pred, gt, mask):
    p = as_points(pred, "pred")
    return p, as_matching_points(gt, p, "gt", "pred"), as_nonempty_mask(mask, p.shape[0])


# ----------------------------------------------------------------------------------------------
def l2_loss(pred, gt, mask=None) -> float:
    r"""The paper's :math:`\mathcal L_2` (Sec. 3.1): the mean Euclidean norm, not its square.

    .. math::
        \mathcal L_2 = \frac{1}{|V|} \sum_{i \in V} \|v_i - v_i^{gt}\|_2
    """
    p, g, m = _flow_pair(pred, gt, mask)
    return float(np.linalg.norm(p[m] - g[m], axis=1).mean())


def l2_loss_grad(pred, gt, mask=None) -> np.ndarray:
    r""":math:`\partial \mathcal L_2 / \partial v_i = \frac{1}{|V|} \frac{v_i - v_i^{gt}}{\|v_i - v_i^{gt}\|}`.

    Where :math:`v_i = v_i^{gt}` the norm is not differentiable; the subgradient 0 is taken.
    """
    p, g, m = _flow_pair(pred, gt, mask)
    r = p - g
    norm = np.linalg.norm(r, axis=1, keepdims=True)
    safe = np.where(norm > 0, norm, 1.0)
    grad = np.where(norm > 0, r / safe, 0.0) / m.sum()
    grad[~m] = 0.0
    return grad


# ----------------------------------------------------------------------------------------------
def squared_l2_loss(pred, gt, mask=None) -> float:
    r"""FlowNet3D's loss term, the named variant: half the squared norm, a mean over the valid points.

    .. math::
        \mathcal L_{2}^{\mathrm{sq}} = \frac{1}{|V|} \sum_{i \in V} \tfrac12 \|v_i - v_i^{gt}\|_2^2

    (TF FlowNet3D's ``reduce_mean(mask * ...)`` divides by all ``B N`` points, masked or not; here the
    mean is over valid points, as every loss of this package: docs/SPECIFICATION.md, "Deviations from
    the originals".)
    """
    p, g, m = _flow_pair(pred, gt, mask)
    return float(0.5 * np.sum((p[m] - g[m]) ** 2, axis=1).mean())


def squared_l2_loss_grad(pred, gt, mask=None) -> np.ndarray:
    r""":math:`\partial \mathcal L_{2}^{\mathrm{sq}} / \partial v_i = (v_i - v_i^{gt}) / |V|`."""
    p, g, m = _flow_pair(pred, gt, mask)
    grad = (p - g) / m.sum()
    grad[~m] = 0.0
    return grad


# ----------------------------------------------------------------------------------------------
def _point_to_plane_terms(pc1, pred, pc2, normals2, mask, anchor, gt):
    """Validated inputs and, per point, the warped source `w_i`, its match `j` and the normal `n_j`."""
    x1 = as_points(pc1, "pc1")
    p = as_matching_points(pred, x1, "pred", "pc1")
    x2 = as_points(pc2, "pc2")
    n2 = as_matching_points(normals2, x2, "normals2", "pc2")
    m = as_nonempty_mask(mask, x1.shape[0])
    w = x1 + p                                             # w_i = x_i + v_i, the warped source
    if anchor == "pred":
        a = w
    elif anchor == "gt":
        if gt is None:
            raise ValueError("gt is required when anchor='gt'")
        a = x1 + as_matching_points(gt, x1, "gt", "pc1")
    else:
        raise ValueError(f"anchor must be 'pred' or 'gt', got {anchor!r}")
    # j(i): the nearest neighbour in pc2 of the anchor (ties: lower index); a selection, no gradient
    j = knn(x2, a, 1)[1][:, 0]
    r = np.einsum("ij,ij->i", n2[j], w - x2[j])            # n_j^T (w_i - x_j), point-to-plane residual
    return r, n2[j], m


def point_to_plane_loss(pc1, pred, pc2, normals2, mask=None, anchor="pred", gt=None) -> float:
    r"""Point-to-plane loss, paper Eq. 2, applied to the warped source :math:`w_i = x_i + v_i`.

    .. math::
        \mathcal L_{pp} = \frac{1}{|V|} \sum_{i \in V} \left( n(x_j)^\top (w_i - x_j) \right)^2,
        \qquad j = \arg\min_{j'} \|a_i - x^{(2)}_{j'}\|

    Decisions (the paper writes a sum over an unspecified source set): the mean over valid points,
    as the other terms; the source set is frame 1 warped by the predicted flow; `n` are frame-2
    normals; the anchor :math:`a_i` of the nearest-neighbour match is :math:`w_i` (``anchor="pred"``,
    the paper's "closest point to the source") or :math:`x_i + v_i^{gt}` (``anchor="gt"``, a fixed
    match that does not move with the prediction).
    """
    r, _, m = _point_to_plane_terms(pc1, pred, pc2, normals2, mask, anchor, gt)
    return float(np.mean(r[m] ** 2))


def point_to_plane_loss_grad(pc1, pred, pc2, normals2, mask=None, anchor="pred", gt=None) -> np.ndarray:
    r""":math:`\partial \mathcal L_{pp} / \partial v_i = \frac{2}{|V|} \left(n_j^\top (w_i - x_j)\right) n_j`
    (the match `j` held fixed: piecewise-smooth, exact away from changes of the nearest neighbour)."""
    r, n_j, m = _point_to_plane_terms(pc1, pred, pc2, normals2, mask, anchor, gt)
    grad = 2.0 * r[:, None] * n_j / m.sum()
    grad[~m] = 0.0
    return grad


# ----------------------------------------------------------------------------------------------
def _cosine_terms(pred, gt, mask, eps):
    p, g, m = _flow_pair(pred, gt, mask)
    eps = as_positive(eps, "eps")
    g_norm = np.linalg.norm(g, axis=1)
    use = m & (g_norm > eps)                               # points whose ground truth has a direction
    s = np.maximum(np.linalg.norm(p, axis=1) * g_norm, eps)  # max(|v| |v_gt|, eps)
    return p, g, use, s


def cosine_loss(pred, gt, mask=None, eps: float = 1e-8) -> float:
    r"""Cosine *distance* loss (Sec. 3.1), over valid points whose ground truth is not zero.

    .. math::
        \mathcal L_{\cos} = \frac{1}{|V'|} \sum_{i \in V'} \left(1 - \frac{v_i \cdot v_i^{gt}}
        {\max(\|v_i\| \|v_i^{gt}\|, \epsilon)}\right), \qquad V' = \{i \in V : \|v_i^{gt}\| > \epsilon\}

    The paper writes the cosine *similarity*; minimising that would turn every vector around, so the
    distance :math:`1 - \cos` is meant (it is 0 for aligned vectors, 2 for opposite ones). With no
    point in :math:`V'` (a static scene) the loss is 0: there is no direction to match.
    """
    p, g, use, s = _cosine_terms(pred, gt, mask, eps)
    if not use.any():
        return 0.0
    cos = np.einsum("ij,ij->i", p, g) / s
    return float(np.mean(1.0 - cos[use]))


def cosine_loss_grad(pred, gt, mask=None, eps: float = 1e-8) -> np.ndarray:
    r"""Gradient of :math:`\mathcal L_{\cos}`.

    Where :math:`\|v\|\|v^{gt}\| > \epsilon`, with :math:`c = v \cdot v^{gt} / (\|v\| \|v^{gt}\|)`:
    :math:`\partial \mathcal L_{\cos} / \partial v = -\frac{1}{|V'|} \left( \frac{v^{gt}}{\|v\|\|v^{gt}\|}
    - c \frac{v}{\|v\|^2} \right)`; where the product is clamped at :math:`\epsilon`:
    :math:`-\frac{1}{|V'|} v^{gt} / \epsilon`.
    """
    p, g, use, s = _cosine_terms(pred, gt, mask, eps)
    grad = np.zeros_like(p)
    if not use.any():
        return grad
    p_norm2 = np.sum(p**2, axis=1)
    unclamped = np.linalg.norm(p, axis=1) * np.linalg.norm(g, axis=1) > eps
    cos = np.einsum("ij,ij->i", p, g) / s
    dcos = g / s[:, None]                                      # d(v.g / eps)/dv when clamped
    safe_p2 = np.where(unclamped, p_norm2, 1.0)
    dcos = np.where(unclamped[:, None], dcos - (cos / safe_p2)[:, None] * p, dcos)
    grad[use] = -dcos[use] / use.sum()
    return grad


# ----------------------------------------------------------------------------------------------
def combined_loss(pc1, pred, gt, pc2, normals2, mask=None, lambda_pp: float = 1.3, lambda_cos: float = 0.9) -> float:
    r"""The FlowNet3D++ training loss (Sec. 3.1), with the paper's best weights.

    .. math::
        \mathcal L = \mathcal L_2 + \lambda_{p} \mathcal L_{pp} + \lambda_{\cos} \mathcal L_{\cos},
        \qquad \lambda_p = 1.3, \; \lambda_{\cos} = 0.9
    """
    lp = as_positive(lambda_pp, "lambda_pp", allow_zero=True)
    lc = as_positive(lambda_cos, "lambda_cos", allow_zero=True)
    return (l2_loss(pred, gt, mask)
            + lp * point_to_plane_loss(pc1, pred, pc2, normals2, mask)
            + lc * cosine_loss(pred, gt, mask))


def combined_loss_grad(pc1, pred, gt, pc2, normals2, mask=None, lambda_pp: float = 1.3, lambda_cos: float = 0.9) -> np.ndarray:
    r""":math:`\nabla \mathcal L = \nabla \mathcal L_2 + \lambda_p \nabla \mathcal L_{pp}
    + \lambda_{\cos} \nabla \mathcal L_{\cos}`."""
    lp = as_positive(lambda_pp, "lambda_pp", allow_zero=True)
    lc = as_positive(lambda_cos, "lambda_cos", allow_zero=True)
    return (l2_loss_grad(pred, gt, mask)
            + lp * point_to_plane_loss_grad(pc1, pred, pc2, normals2, mask)
            + lc * cosine_loss_grad(pred, gt, mask))
