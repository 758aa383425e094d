r"""Scene-flow metrics of one sample: EPE, ACC(0.05), ACC(0.10), ADE and outliers.

A data set's figure is the mean of these per-sample values (FlowNet3D's evaluation). Two protocols,
because the literature has two (docs/SPECIFICATION.md, Metrics):

- ``"flownet3d"`` (FlowNet3D, FlowNet3D++): a point is accurate if its absolute **or** relative error
  is at most the threshold, :math:`e_i \le t \lor e_i / \|v_i^{gt}\| \le t`; the relative error of a
  zero ground-truth vector is 0 if the prediction is exact and infinite otherwise.
- ``"hpl"`` (HPLFlowNet, PointPWC-Net, FLOT, PV-RAFT): strict :math:`<`, and the relative error is
  :math:`e_i / (\|v_i^{gt}\| + 10^{-4})`.

Outliers (the KITTI figure): :math:`e_i > 0.3 \lor \mathrm{rel}_i > 0.1` under either protocol's
relative error.
"""
from __future__ import annotations

import numpy as np

from ._checks import as_matching_points, as_nonempty_mask, as_points

PROTOCOLS = ("flownet3d", "hpl")
EPS = 1e-8


def relative_error(err: np.ndarray, gt_norm: np.ndarray, protocol: str) -> np.ndarray:
    r"""``flownet3d``: :math:`e / \|v^{gt}\|` with :math:`0/0 := 0`, :math:`e/0 := \infty`;
    ``hpl``: :math:`e / (\|v^{gt}\| + 10^{-4})`."""
    if protocol == "hpl":
        return err / (gt_norm + 1e-4)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err / gt_norm
    rel[gt_norm == 0] = np.where(err[gt_norm == 0] == 0, 0.0, np.inf)
    return rel


def scene_flow_metrics(pred, gt, mask=None, protocol: str = "flownet3d") -> dict:
    r"""Metrics of one predicted flow field against its ground truth, over the valid points `V`.

    .. math::
        e_i = \|v_i - v_i^{gt}\|, \qquad
        \mathrm{EPE} = \frac{1}{|V|}\sum_{i\in V} e_i, \qquad
        \mathrm{ACC}(t) = \frac{1}{|V|}\,\big|\{i \in V : e_i \le t \,\lor\, \mathrm{rel}_i \le t\}\big|,

    .. math::
        \mathrm{ADE} = \arccos\Big(\frac{1}{|V'|} \sum_{i \in V'}
        \frac{v_i \cdot v_i^{gt}}{\max(\|v_i\|\|v_i^{gt}\|, \epsilon)}\Big) \;\text{(degrees)},
        \qquad V' = \{ i \in V : \|v_i^{gt}\| > \epsilon \}

    ADE is the paper's "angle of the mean cosine" (the mean is taken before the arccos), not a mean
    of angles. It is NaN when no valid point moves (``n_moving == 0``): undefined, and said so by the
    count beside it.

    Returns a dict: ``epe``, ``acc05``, ``acc10``, ``ade_deg``, ``outliers`` (floats) and ``n_points``
    (|V|), ``n_moving`` (|V'|).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    p = as_points(pred, "pred")
    g = as_matching_points(gt, p, "gt", "pred")
    m = as_nonempty_mask(mask, p.shape[0])
    p, g = p[m], g[m]
    err = np.linalg.norm(p - g, axis=1)                     # e_i
    g_norm = np.linalg.norm(g, axis=1)
    rel = relative_error(err, g_norm, protocol)
    if protocol == "hpl":
        acc = lambda t: np.mean((err < t) | (rel < t))      # noqa: E731
    else:
        acc = lambda t: np.mean((err <= t) | (rel <= t))    # noqa: E731
    moving = g_norm > EPS                                   # V'
    if moving.any():
        cos = np.einsum("ij,ij->i", p, g) / np.maximum(np.linalg.norm(p, axis=1) * g_norm, EPS)
        ade = float(np.degrees(np.arccos(np.clip(cos[moving].mean(), -1.0, 1.0))))
    else:
        ade = float("nan")
    return {
        "epe": float(err.mean()),
        "acc05": float(acc(0.05)),
        "acc10": float(acc(0.10)),
        "ade_deg": ade,
        "outliers": float(np.mean((err > 0.3) | (rel > 0.1))),
        "n_points": int(m.sum()),
        "n_moving": int(moving.sum()),
    }
