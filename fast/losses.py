r"""The FlowNet3D++ training losses in PyTorch (torch twins of `reference/losses.py`).

Each loss is a scalar tensor, differentiable with respect to `pred` by autograd. Batched inputs
`(B, N, 3)` pool every valid point of the batch into one mean (for B = 1 this is the reference's
per-cloud mean); unbatched `(N, 3)` inputs are one cloud. `mask` is `(B, N)` or `(N,)` bool, True
where a point counts; a mask selecting no point is an error (the mean would be 0 / 0).

Norms go through `_safe_norm`, whose gradient is 0 (not NaN) at the zero vector.
"""
from __future__ import annotations

import torch

from ._checks import as_batched, as_batched_mask, as_positive, same_batch, same_shape
from .neighbours import knn_unchecked


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    """`||v||_2` over the last axis with gradient 0 where `v == 0` (the double-`where` trick)."""
    sq = (v * v).sum(dim=-1)  # (B, N)
    pos = sq > 0
    return torch.where(pos, torch.where(pos, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))


def _flows(pred, gt, mask):
    """Validated `pred`, `gt` `(B, N, 3)` (gt cast to pred's dtype and device) and mask `(B, N)`."""
    pred, _ = as_batched(pred, "pred")
    gt, _ = as_batched(gt, "gt")
    same_shape(pred, gt, "pred", "gt")
    gt = gt.to(device=pred.device, dtype=pred.dtype)
    mask = _nonempty(as_batched_mask(mask, pred.shape, "mask", device=pred.device))
    return pred, gt, mask


def _nonempty(mask: torch.Tensor) -> torch.Tensor:
    if not bool(mask.any()):
        raise ValueError("mask selects no point; the mean over valid points is undefined")
    return mask


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of `values (B, N)` over the True entries of `mask (B, N)`, pooled over the batch."""
    return torch.where(mask, values, torch.zeros_like(values)).sum() / mask.sum()


def l2_loss(pred, gt, mask=None):
    r"""The paper's L2 loss, the mean Euclidean norm: `\frac{1}{|V|} \sum_i ||v_i - v_i^{gt}||_2`."""
    pred, gt, mask = _flows(pred, gt, mask)
    return _masked_mean(_safe_norm(pred - gt), mask)


def squared_l2_loss(pred, gt, mask=None):
    r"""FlowNet3D's loss term, half the squared norm, as a mean over the valid points:
    `\frac{1}{|V|} \sum_{i \in V} ||v_i - v_i^{gt}||_2^2 / 2`.

    Not TF FlowNet3D's normalisation: its `get_loss` (`model_concat_upsa.py`) takes
    `reduce_mean(mask * ||.||^2 / 2)`, dividing by all `B N` points, valid or not; the two differ by the
    batch's valid fraction `|V| / (B N)` (docs/SPECIFICATION.md, "Deviations from the originals")."""
    pred, gt, mask = _flows(pred, gt, mask)
    diff = pred - gt  # (B, N, 3)
    return _masked_mean((diff * diff).sum(dim=-1) / 2, mask)


def point_to_plane_loss(pc1, pred, pc2, normals2, mask=None, anchor="pred", gt=None):
    r"""Point-to-plane loss, Eq. 2 with the warped source `w_i = pc1_i + pred_i`:

    `L_pp = \frac{1}{|V|} \sum_i ( n_j . (w_i - pc2_j) )^2`, `n_j = normals2_j`,

    `j` the nearest neighbour in `pc2` of `w_i` (`anchor="pred"`) or of `pc1_i + gt_i`
    (`anchor="gt"`, which needs `gt`). `j` is a selection made under `no_grad`; the gradient
    flows through `w_i` only. `pc2` may have another point count than `pc1`.
    """
    pc1, _ = as_batched(pc1, "pc1")
    pred, _ = as_batched(pred, "pred")
    same_shape(pc1, pred, "pc1", "pred")
    pc2, _ = as_batched(pc2, "pc2")
    normals2, _ = as_batched(normals2, "normals2")
    same_batch(pc1, pc2, "pc1", "pc2")
    same_shape(pc2, normals2, "pc2", "normals2")
    if anchor not in ("pred", "gt"):
        raise ValueError(f"anchor must be 'pred' or 'gt', got {anchor!r}")
    like = dict(device=pred.device, dtype=pred.dtype)
    pc1, pc2, normals2 = pc1.to(**like), pc2.to(**like), normals2.to(**like)
    mask = _nonempty(as_batched_mask(mask, pred.shape, "mask", device=pred.device))
    w = pc1 + pred  # (B, N, 3): warped source
    with torch.no_grad():
        if anchor == "gt":
            if gt is None:
                raise ValueError("gt is required when anchor='gt'")
            gt, _ = as_batched(gt, "gt")
            same_shape(pred, gt, "pred", "gt")
            query = pc1 + gt.to(**like)  # (B, N, 3)
        else:
            query = w.detach()
        _, j = knn_unchecked(pc2, query, 1)  # (B, N, 1)
    b, n, _ = pred.shape
    gather = j.expand(b, n, 3)  # (B, N, 3)
    q = torch.gather(pc2, 1, gather)  # (B, N, 3): pc2_j
    nj = torch.gather(normals2, 1, gather)  # (B, N, 3): n_j
    r = (nj * (w - q)).sum(dim=-1)  # (B, N): point-to-plane residual
    return _masked_mean(r * r, mask)


def cosine_loss(pred, gt, mask=None, eps=1e-8):
    r"""Cosine distance `\frac{1}{|V'|} \sum_i 1 - \frac{v_i . v_i^{gt}}{\max(||v_i|| ||v_i^{gt}||, eps)}`.

    Over `V'`, the masked points with `||v_i^{gt}|| > eps` (a static point has no direction). The
    paper writes the similarity; minimising that would reverse every vector, so this is its
    distance. With no such point the loss is 0, kept in the graph (`(pred * 0).sum()`).
    """
    pred, gt, mask = _flows(pred, gt, mask)
    eps = as_positive(eps, "eps")
    gt_norm = _safe_norm(gt)  # (B, N)
    valid = mask & (gt_norm > eps)
    if not bool(valid.any()):
        return (pred * 0).sum()
    cos = (pred * gt).sum(dim=-1) / (_safe_norm(pred) * gt_norm).clamp_min(eps)  # (B, N)
    return _masked_mean(1 - cos, valid)


def combined_loss(pc1, pred, gt, pc2, normals2, mask=None, lambda_pp=1.3, lambda_cos=0.9):
    r"""`L = L_2 + \lambda_{pp} L_{pp} + \lambda_{cos} L_{cos}` (Eq. 3; the paper's best weights 1.3, 0.9).

    `L_pp` is anchored at the prediction (`anchor="pred"`).
    """
    lambda_pp = as_positive(lambda_pp, "lambda_pp", allow_zero=True)
    lambda_cos = as_positive(lambda_cos, "lambda_cos", allow_zero=True)
    return (l2_loss(pred, gt, mask)
            + lambda_pp * point_to_plane_loss(pc1, pred, pc2, normals2, mask)
            + lambda_cos * cosine_loss(pred, gt, mask))
