"""The network of a training run at its initial weights, its optimiser and learning-rate schedule (`build_model`)."""
from __future__ import annotations

import torch

from ..flownet3d import FlowNet3D
from .config import TrainConfig, lr_factor


def build_model(cfg: TrainConfig, device: torch.device):
    """FlowNet3D at its initial weights (`--embedding-init`), its Adam optimiser and the staircase
    learning-rate schedule (`lr_factor`, stepped once an epoch)."""
    model = FlowNet3D(cfg.model_config()).to(device)
    if cfg.embedding_init == "zero-features":
        model.zero_embedding_feature_weights()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda e: lr_factor(cfg, e))
    return model, optimizer, scheduler
