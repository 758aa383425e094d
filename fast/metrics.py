"""Scene-flow evaluation metrics in PyTorch, per sample (torch twin of `reference/metrics.py`)."""
from __future__ import annotations

import math

import torch

from ._checks import as_batched, as_batched_mask, same_shape

_EPS = 1e-8  # |gt| above this: a moving point, with a direction (ADE)
_PROTOCOLS = ("flownet3d", "hpl")


@torch.no_grad()
def scene_flow_metrics(pred, gt, mask=None, protocol="flownet3d"):
    r"""EPE, ACC(0.05), ACC(0.10), outliers and ADE of one sample per cloud, over the masked points.

    With `err_i = ||pred_i - gt_i||` and `rel_i` the relative error:

    - `epe = mean err_i`;
    - `acc05`, `acc10`: fraction with `err_i <= t` or `rel_i <= t`, `t` = 0.05, 0.10;
    - `outliers`: fraction with `err_i > 0.3` or `rel_i > 0.1` (the KITTI outlier figure);
    - `ade_deg = degrees(arccos(clip(mean cos_i, -1, 1)))`, `cos_i = pred_i . gt_i /
      max(|pred_i||gt_i|, 1e-8)`, the mean over the masked points with `|gt_i| > 1e-8`
      (NaN when a sample has none: the angle of no vector is undefined);
    - `n_points` (masked points), `n_moving` (masked points with `|gt_i| > 1e-8`).

    `protocol="flownet3d"`: `rel_i = err_i / |gt_i|` with `0 / 0 := 0`, `x / 0 := inf`.
    `protocol="hpl"` (HPLFlowNet and later papers): strict `<` for the accuracies and
    `rel_i = err_i / (|gt_i| + 1e-4)` for accuracies and outliers (outliers still `>`).

    Computed in float64. Batched `(B, N, 3)` input returns a `(B,)` float64 tensor per key
    (counts included); unbatched `(N, 3)` returns Python floats (ints for the counts). Every
    sample needs at least one masked point.
    """
    if protocol not in _PROTOCOLS:
        raise ValueError(f"protocol must be one of {_PROTOCOLS}, got {protocol!r}")
    pred, unbatched = as_batched(pred, "pred")
    gt, _ = as_batched(gt, "gt")
    same_shape(pred, gt, "pred", "gt")
    pred = pred.to(torch.float64)
    gt = gt.to(device=pred.device, dtype=torch.float64)
    mask = as_batched_mask(mask, pred.shape, "mask", device=pred.device)
    n_points = mask.sum(dim=1).to(torch.float64)  # (B,)
    if bool((n_points == 0).any()):
        empty = torch.nonzero(n_points == 0)[0].item()
        raise ValueError(f"mask selects no point in sample {empty}; its metrics are undefined")

    err = torch.linalg.vector_norm(pred - gt, dim=-1)  # (B, N)
    gt_norm = torch.linalg.vector_norm(gt, dim=-1)  # (B, N)
    pred_norm = torch.linalg.vector_norm(pred, dim=-1)  # (B, N)
    if protocol == "flownet3d":
        rel = torch.where(gt_norm > 0, err / torch.where(gt_norm > 0, gt_norm, 1.0),
                          torch.where(err > 0, math.inf, 0.0))  # (B, N): 0/0 := 0, x/0 := inf
        acc05 = (err <= 0.05) | (rel <= 0.05)
        acc10 = (err <= 0.10) | (rel <= 0.10)
    else:
        rel = err / (gt_norm + 1e-4)  # (B, N)
        acc05 = (err < 0.05) | (rel < 0.05)
        acc10 = (err < 0.10) | (rel < 0.10)
    outlier = (err > 0.3) | (rel > 0.1)

    def frac(flags):  # (B, N) bool -> (B,) fraction over the masked points
        return (flags & mask).sum(dim=1).to(torch.float64) / n_points

    moving = mask & (gt_norm > _EPS)  # (B, N)
    n_moving = moving.sum(dim=1).to(torch.float64)  # (B,)
    cos = (pred * gt).sum(dim=-1) / (pred_norm * gt_norm).clamp_min(_EPS)  # (B, N)
    mean_cos = torch.where(moving, cos, 0.0).sum(dim=1) / n_moving  # (B,): NaN where n_moving == 0
    ade = torch.rad2deg(torch.arccos(mean_cos.clamp(-1.0, 1.0)))  # clamp keeps NaN as NaN

    out = {
        "epe": torch.where(mask, err, 0.0).sum(dim=1) / n_points,
        "acc05": frac(acc05),
        "acc10": frac(acc10),
        "outliers": frac(outlier),
        "ade_deg": ade,
        "n_points": n_points,
        "n_moving": n_moving,
    }
    if unbatched:
        return {key: (int(v[0].item()) if key.startswith("n_") else float(v[0].item())) for key, v in out.items()}
    return out
