"""The training loss of ``--loss``: its terms (`loss_terms`: L2 or FlowNet3D's squared L2, point-to-plane,
cosine distance) and the names they are logged under (`loss_names`)."""
from __future__ import annotations

import torch

from ..losses import cosine_loss, l2_loss, point_to_plane_loss, squared_l2_loss
from .config import TrainConfig


def loss_terms(cfg: TrainConfig, batch: dict, pred: torch.Tensor) -> dict[str, torch.Tensor]:
    r"""The loss and its terms: `{"loss": total, "l2" | "sql2": ..., "pp": ..., "cos": ...}`,
    $\mathcal{L} = \mathcal{L}_2 + \lambda_{pp} \mathcal{L}_{pp} + \lambda_{\cos} \mathcal{L}_{\cos}$
    (the paper's Eq. 3, its cosine term as the distance `1 - cos`, docs/SPECIFICATION.md, Losses)."""
    gt, mask = batch["flow"], batch["mask"]  # (B, N, 3), (B, N)
    base, *extra = cfg.loss.split("+")
    terms = {base: (l2_loss if base == "l2" else squared_l2_loss)(pred, gt, mask)}
    if "pp" in extra:
        terms["pp"] = point_to_plane_loss(batch["pc1"], pred, batch["pc2"], batch["normals2"], mask)
    if "cos" in extra:
        terms["cos"] = cosine_loss(pred, gt, mask)
    total = terms[base] + cfg.lambda_pp * terms.get("pp", 0.0) + cfg.lambda_cos * terms.get("cos", 0.0)
    return {"loss": total, **terms}


def loss_names(cfg: TrainConfig) -> list[str]:
    """The logged loss values: the total, then each term of --loss (`l2` or `sql2`, `pp`, `cos`)."""
    return ["loss", *cfg.loss.split("+")]
