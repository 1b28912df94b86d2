"""The two-group AdamW and its warm-up + cosine schedule."""

from __future__ import annotations

import pytest
import torch

from stemvla import make_stemvla
from stemvla.configs.train import train_config
from stemvla.training import fused_adamw_ok
from stemvla.training.optim import make_optimizer, make_scheduler


def test_optimizer_is_the_fused_two_group_adamw():
    policy = make_stemvla("tiny")
    opt = make_optimizer(policy, train_config("quick"))
    assert opt.defaults["fused"] is True
    assert [g["name"] for g in opt.param_groups] == ["backbone", "action_head"]
    assert not fused_adamw_ok([torch.zeros(2, device="meta", requires_grad=True)])
    assert not fused_adamw_ok([])


def test_schedule_warms_up_linearly_then_follows_a_cosine_to_the_floor() -> None:
    cfg = train_config("quick", **{"optim.warmup_fraction": "0.1", "optim.min_lr_fraction": "0.1"})
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([param], lr=1.0)
    scheduler = make_scheduler(optimizer, total_steps=20, cfg=cfg)
    lrs = []
    for _ in range(20):
        lrs.append(scheduler.get_last_lr()[0])
        optimizer.step()
        scheduler.step()
    assert lrs[:3] == pytest.approx([0.5, 1.0, 1.0])  # 2 warm-up steps
    assert all(a >= b for a, b in zip(lrs[2:], lrs[3:]))
    assert scheduler.get_last_lr()[0] == pytest.approx(0.1)
