"""The behaviour-cloning optimizer (two-group AdamW) and its learning-rate schedule.

Example:
    >>> from stemvla import make_stemvla
    >>> from stemvla.configs.train import train_config
    >>> cfg = train_config("quick")
    >>> optimizer = make_optimizer(make_stemvla("tiny"), cfg)
    >>> [g["name"] for g in optimizer.param_groups]
    ['backbone', 'action_head']
    >>> scheduler = make_scheduler(optimizer, total_steps=100, cfg=cfg)
"""

from __future__ import annotations

import math

import torch
from torch import nn

from stemvla.configs.train import TrainConfig
from stemvla.training.runtime import fused_adamw_ok


def make_optimizer(policy: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with two groups: backbone + trainable encoders + foresight heads (``lr``), action head (``head_lr``)."""
    head = {id(p) for p in policy.actor.parameters()}
    trainable = [p for p in policy.parameters() if p.requires_grad]
    groups = [
        {"params": [p for p in trainable if id(p) not in head], "lr": cfg.optim.lr, "name": "backbone"},
        {"params": [p for p in trainable if id(p) in head], "lr": cfg.optim.head_lr, "name": "action_head"},
    ]
    return torch.optim.AdamW(
        groups, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay, fused=fused_adamw_ok(trainable)
    )


def make_scheduler(
    optimizer: torch.optim.Optimizer, total_steps: int, cfg: TrainConfig
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup_fraction`` of the steps, then cosine to ``min_lr_fraction``."""
    warm = max(1, int(round(cfg.optim.warmup_fraction * total_steps)))
    floor = cfg.optim.min_lr_fraction

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = min(1.0, (step - warm) / max(1, total_steps - warm))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
