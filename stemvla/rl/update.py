"""The learner's step of an RL iteration: ``train.epochs`` shuffled passes of the PPO loss over the
collected decisions (GAE or GRPO advantages alike), in minibatches, with an early stop on the KL.

Example:
    >>> from tensordict import TensorDict
    >>> from stemvla.configs.rl import rl_config
    >>> class Quadratic(torch.nn.Module):  # a stand-in loss: one parameter, critic-free
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.w = torch.nn.Parameter(torch.ones(()))
    ...     def actor_parameters(self):
    ...         return iter([self.w])
    ...     def forward(self, mb):
    ...         loss = (self.w * mb["x"]).pow(2).mean()
    ...         return TensorDict(loss_objective=loss, loss_entropy=0 * loss, approx_kl=0 * loss.detach())
    >>> loss = Quadratic()
    >>> cfg = rl_config("quick", **{"train.epochs": 2, "train.minibatch": 2})
    >>> opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    >>> data = TensorDict(x=torch.ones(4), batch_size=[4])
    >>> stats = ppo_update(loss, data, opt, None, cfg, actor_step=True, generator=torch.Generator())
    >>> sorted(stats), float(loss.w) < 1
    (['train/actor_step', 'train/approx_kl', 'train/loss_entropy', 'train/loss_objective'], True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from stemvla.configs.rl import RLConfig

__all__ = ["ppo_update"]


def ppo_update(
    loss: nn.Module,
    data: TensorDictBase,
    opt_actor: torch.optim.Optimizer,
    opt_critic: torch.optim.Optimizer | None,
    cfg: RLConfig,
    *,
    actor_step: bool,
    generator: torch.Generator,
) -> dict[str, float]:
    """Minimise ``loss`` (a :class:`~stemvla.objectives.rl.DenoisingPPOLoss`) over ``data`` (flat
    decisions with advantages); returns the loss outputs averaged over the minibatches, as ``train/*``,
    and ``train/actor_step`` (1: the actor was trained, 0: critic warm-up).

    Args:
        loss: its outputs are ``loss_objective``, ``loss_entropy``, ``approx_kl`` and, with a critic,
            ``loss_critic`` (any other ``loss_*`` term, e.g. ``loss_kl_ref``, trains the actor); ``actor_parameters()`` (and ``critic_parameters()``) are what it trains.
        data: ``[N]`` decisions; shuffled per epoch with ``generator`` (a resume restores its state).
        opt_actor, opt_critic: the optimizers (``opt_critic`` ``None``: critic-free, GRPO).
        cfg: ``train.epochs``, ``train.minibatch``, ``train.grad_clip`` and ``train.target_kl`` (the
            epochs stop once a minibatch's approximate KL exceeds it).
        actor_step: ``False`` during the critic warm-up: only the critic learns.
        generator: the minibatch order.
    """
    t = cfg.train
    sums: dict[str, float] = {}
    count = 0
    n = data.shape[0]
    for _ in range(t.epochs):
        perm = torch.randperm(n, generator=generator)
        kl_stop = False
        for start in range(0, n, t.minibatch):
            mb = data[perm[start : start + t.minibatch]]
            out = loss(mb)
            total = out["loss_critic"] if "loss_critic" in out.keys() else 0.0
            if actor_step:  # every actor term: objective, entropy and, when on, the KL anchor
                total = total + sum(v for k, v in out.items() if k.startswith("loss_") and k != "loss_critic")
            opt_actor.zero_grad(set_to_none=True)
            if opt_critic is not None:
                opt_critic.zero_grad(set_to_none=True)
            if torch.is_tensor(total) and total.requires_grad:
                total.backward()
                if actor_step:
                    nn.utils.clip_grad_norm_(loss.actor_parameters(), t.grad_clip)
                    opt_actor.step()
                if opt_critic is not None:
                    nn.utils.clip_grad_norm_(loss.critic_parameters(), t.grad_clip)
                    opt_critic.step()
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            count += 1
            if actor_step and t.target_kl is not None and float(out["approx_kl"]) > t.target_kl:
                kl_stop = True
                break
        if kl_stop:
            break
    stats = {f"train/{k}": v / max(count, 1) for k, v in sums.items()}
    stats["train/actor_step"] = float(actor_step)
    return stats
