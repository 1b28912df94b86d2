"""The torchrl toy task (``ToyVLAEnv``, tracking mode) from the policy's side: the model overrides that
make a StemVLA read its keys, a suboptimal demonstrator and a short behaviour cloning on its demos
(the imperfect start that RL fine-tuning improves on). The env itself is built in :mod:`stemvla.rl.envs`.

Example:
    >>> from stemvla.configs.rl import rl_config
    >>> toy_demos(rl_config("quick"), 2, torch.Generator().manual_seed(0)).batch_size
    torch.Size([2])
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torch import nn

from stemvla import keys
from stemvla.configs.rl import RLConfig
from stemvla.training import fused_adamw_ok

__all__ = ["TOY_INSTRUCTION", "model_chunk_size", "toy_behaviour_cloning", "toy_demos", "toy_model_overrides"]

TOY_INSTRUCTION = "push the T-shaped block onto the target"


def toy_model_overrides(action_dim: int) -> dict[str, Any]:
    """:func:`~stemvla.make_stemvla` overrides that make a policy read ``ToyVLAEnv``'s keys.

    The toy env writes ``("observation","image")`` uint8 ``[3,16,16]`` (the image encoder resizes it
    to its input size), ``("observation","state")`` ``[2 A]`` (last action, target) and the
    instruction; it has no wrist camera and no history, so those are switched off.

    Example:
        >>> toy_model_overrides(2)["state_dim"]
        4
    """
    return {
        "action_dim": action_dim,
        "state_dim": 2 * action_dim,
        "use_history": False,
        "use_fsgwp": False,
        "use_pixel_head": False,
        "image.use_wrist": False,
    }


def model_chunk_size(cfg: RLConfig) -> int:
    """The action chunk length of ``cfg.model``'s preset with its overrides.

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> model_chunk_size(rl_config("quick"))
        4
    """
    from stemvla.policy import model_config

    return model_config(cfg.model.preset, **cfg.model.overrides).chunk_size


def toy_demos(cfg: RLConfig, batch: int, generator: torch.Generator) -> TensorDictBase:
    """Demonstrations for ``ToyVLAEnv`` (tracking mode): the chunk repeats the target, shifted by
    ``model.toy_demo_bias`` (a suboptimal demonstrator, so BC alone stays imperfect).

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> td = toy_demos(rl_config("quick"), 3, torch.Generator().manual_seed(0))
        >>> bias = rl_config("quick").model.toy_demo_bias
        >>> bool(torch.allclose(td["vla_action", "chunk"][:, 0], td["observation", "state"][:, 2:] + bias))
        True
    """
    a = cfg.env.toy_action_dim
    n = model_chunk_size(cfg)
    target = torch.rand(batch, a, generator=generator) - 0.5
    last = torch.where(
        torch.rand(batch, 1, generator=generator) < 0.5,
        torch.zeros(batch, a),
        target + 0.3 * torch.randn(batch, a, generator=generator),
    )
    image = torch.randint(0, 256, (batch, 3, 16, 16), generator=generator, dtype=torch.uint8)
    return TensorDict(
        {
            keys.IMAGE: image,
            keys.STATE: torch.cat([last, target], -1),
            keys.INSTRUCTION: NonTensorStack(*[TOY_INSTRUCTION] * batch),
            keys.ACTION_CHUNK: (target + cfg.model.toy_demo_bias)[:, None, :].expand(batch, n, a).clone(),
        },
        batch_size=[batch],
    )


def toy_behaviour_cloning(policy: nn.Module, cfg: RLConfig, *, steps: int, batch: int = 64) -> list[float]:
    """A short BC stand-in for offline_bc on the toy env: ``steps`` Adam steps on oracle demos; returns
    the action losses.

    Few steps leave an imperfect policy (the fine-tuning starting point DPPO is designed for).

    Example:
        >>> from stemvla import make_stemvla
        >>> from stemvla.configs.rl import rl_config
        >>> cfg = rl_config("quick")
        >>> policy = make_stemvla("tiny", **toy_model_overrides(cfg.env.toy_action_dim))
        >>> len(toy_behaviour_cloning(policy, cfg, steps=2, batch=4))
        2
    """
    from stemvla.objectives.stemvla_loss import StemVLALoss

    gen = torch.Generator().manual_seed(cfg.run.seed + 123)
    loss_fn = StemVLALoss(policy)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.model.toy_bc_lr, fused=fused_adamw_ok(params))
    losses = []
    policy.train()
    for _ in range(int(steps)):
        out = loss_fn(toy_demos(cfg, batch, gen))
        opt.zero_grad(set_to_none=True)
        out["loss_action"].backward()
        opt.step()
        losses.append(float(out["loss_action"].detach()))
    return losses
