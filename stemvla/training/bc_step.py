"""The behaviour-cloning policy, its objective and the module one training step runs.

Example:
    >>> from stemvla.configs.train import train_config
    >>> from stemvla.synthetic import synthetic_batch
    >>> cfg = train_config("quick")
    >>> policy = build_policy(cfg)
    >>> loss, losses = TrainStep(make_loss_module(policy, cfg))(synthetic_batch(policy.config, 2))
    >>> loss.requires_grad, losses["loss_action"].requires_grad
    (True, False)
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from stemvla import make_stemvla
from stemvla.configs.train import ConfigError, TrainConfig, geometry_coeff, model_overrides
from stemvla.modules.actors import FlowMatchingActor
from stemvla.objectives import StemVLALoss, default_action_loss, total_loss
from stemvla.training.distributed import DistInfo
from stemvla.training.rng import seed_everything
from stemvla.training.runtime import autocast


def build_policy(cfg: TrainConfig) -> nn.Module:
    """The run's policy, seeded by ``cfg.seed``; a bad model key is a one-line :class:`ConfigError`."""
    seed_everything(cfg.seed)  # every rank builds identical weights (incl. the frozen geometry encoder)
    try:
        return make_stemvla(cfg.model, actor=cfg.actor, **model_overrides(cfg))
    except (KeyError, ValueError) as exc:
        raise ConfigError(" ".join(str(exc).strip("'\"").split())) from exc


def make_loss_module(policy: nn.Module, cfg: TrainConfig) -> StemVLALoss:
    """The training objective of ``cfg.optim``: loss weights, noise draws, the flow time distribution.

    Example:
        >>> from stemvla.configs.train import train_config
        >>> cfg = train_config("quick", actor="flow", **{"optim.flow_time": "beta"})
        >>> make_loss_module(build_policy(cfg), cfg).action_loss.time_sampling
        'beta'
    """
    # only what differs from the losses' defaults: a custom actor's make_loss need not take these
    kwargs: dict[str, Any] = {}
    if cfg.optim.noise_draws != 1:
        kwargs["repeated_diffusion_steps"] = cfg.optim.noise_draws
    if cfg.optim.flow_time != "uniform":
        if not isinstance(policy.actor, FlowMatchingActor):
            raise ConfigError(
                f"optim.flow_time={cfg.optim.flow_time!r} applies to the flow actor only; this run's "
                f"actor is {type(policy.actor).__name__} (set actor=flow or drop optim.flow_time)"
            )
        kwargs["time_sampling"] = cfg.optim.flow_time
    try:
        action_loss = default_action_loss(policy.actor, **kwargs)
    except ValueError as exc:
        raise ConfigError(f"optim (noise_draws / flow_time): {exc}") from exc
    return StemVLALoss(
        policy,
        action_loss,
        action_coeff=cfg.optim.action_coeff,
        geometry_coeff=geometry_coeff(cfg),
        image_coeff=cfg.optim.image_coeff,
    )


class TrainStep(nn.Module):
    """``loss_module(batch)`` -> (total loss, detached loss TensorDict): the module DDP wraps."""

    def __init__(self, loss_module: StemVLALoss) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch: TensorDict) -> tuple[torch.Tensor, TensorDict]:
        losses = self.loss_module(batch)
        return total_loss(losses), losses.detach()


def distributed(step_fn: TrainStep, info: DistInfo) -> nn.Module:
    """``step_fn`` wrapped in DDP when the run has several processes, else ``step_fn`` itself."""
    if not info.distributed:
        return step_fn
    device = info.device
    return nn.parallel.DistributedDataParallel(
        step_fn, device_ids=[device.index] if device.type == "cuda" else None
    )


def evaluate_batches(
    step_fn: nn.Module, buffer: Any, num_batches: int, device: torch.device, amp: bool
) -> dict[str, float]:
    """Mean losses over ``num_batches`` validation batches with a fixed noise seed (comparable over time).

    The global RNG is forked, so evaluating leaves the training draws as they were.
    """
    totals: dict[str, float] = {}
    step_fn.eval()
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(12345)
        for _ in range(num_batches):
            batch = buffer.sample().to(device)
            with autocast(device, amp):
                loss, losses = step_fn(batch)
            totals["loss"] = totals.get("loss", 0.0) + float(loss)
            for k, v in losses.items():
                if isinstance(k, str) and k.startswith("loss_"):
                    totals[k] = totals.get(k, 0.0) + float(v)
    step_fn.train()
    return {k: v / max(num_batches, 1) for k, v in totals.items()}
