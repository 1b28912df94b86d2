"""The policy as rollouts call it, and the actor settings an evaluation reports or changes.

Example:
    >>> from stemvla import make_stemvla
    >>> policy = make_stemvla("tiny")
    >>> InferencePolicy(policy, amp=False).out_keys
    [('vla_action', 'chunk')]
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from stemvla import keys
from stemvla.configs import cli
from stemvla.configs.train import ConfigError
from stemvla.training.runtime import autocast

__all__ = ["InferencePolicy", "actor_settings", "policy_variant", "still_history", "with_actor_settings"]


def still_history(td: TensorDictBase) -> TensorDictBase:
    """A copy of ``td`` whose history frames are all its current (last) one, every one marked real.

    The diagnostic behind ``still_history=true`` (evaluation) and ``bench/action_error.py
    --still-history``: a policy that reads motion from its past frames acts differently on it, one
    without the history encoder exactly the same. Applies to ``history/geometry`` and
    ``history/image`` (``[*batch, T, ...]``, the current frame last) and ``history/mask``.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({keys.HISTORY_GEOMETRY: torch.arange(6.0).view(1, 3, 1, 2)}, [1])
        >>> still_history(td)[keys.HISTORY_GEOMETRY].flatten().tolist()
        [4.0, 5.0, 4.0, 5.0, 4.0, 5.0]
    """
    out = td.clone(False)  # new containers, shared tensors: the caller's entries stay as they are
    time_dim = td.batch_dims
    for key in (keys.HISTORY_GEOMETRY, keys.HISTORY_IMAGE):
        frames = td.get(key, None)
        if frames is not None:
            current = frames.narrow(time_dim, frames.shape[time_dim] - 1, 1)
            out.set(key, current.expand_as(frames).clone())
    mask = td.get(keys.HISTORY_MASK, None)
    if mask is not None:
        out.set(keys.HISTORY_MASK, torch.ones_like(mask))
    return out


class InferencePolicy(TensorDictModuleBase):
    """The policy's inference path for rollouts: no grad, eval mode, optional bf16 autocast, float32 chunk.

    ``still_history=True`` shows the policy :func:`still_history` of its inputs (a diagnostic).

    Example:
        >>> from stemvla import make_stemvla
        >>> from stemvla.synthetic import synthetic_batch
        >>> p = make_stemvla("tiny")
        >>> InferencePolicy(p, amp=False)(synthetic_batch(p.config, 1))["vla_action", "chunk"].shape
        torch.Size([1, 4, 7])
    """

    def __init__(self, policy: torch.nn.Module, *, amp: bool = True, still_history: bool = False) -> None:
        super().__init__()
        self.policy = policy.eval()
        self.amp = amp
        self.still_history = still_history
        self.in_keys = list(policy.in_keys)
        self.out_keys = [keys.ACTION_CHUNK]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        device = next(self.policy.parameters()).device
        inputs = td.select(*self.in_keys, strict=False)
        if self.still_history:
            inputs = still_history(inputs)
        if inputs.device != device:  # env on the CPU, policy on a GPU: move the inputs, not the env
            inputs = inputs.to(device)
        with torch.no_grad(), autocast(device, self.amp):
            self.policy(inputs)
        chunk = inputs.get(keys.ACTION_CHUNK).float()
        td.set(keys.ACTION_CHUNK, chunk if td.device is None else chunk.to(td.device))
        return td


def policy_variant(policy: torch.nn.Module) -> dict[str, Any]:
    """What a results file needs to place a policy in the ablation table: actor kind, 4D history, FSGWP.

    Example:
        >>> from stemvla import make_stemvla
        >>> policy_variant(make_stemvla("tiny", use_fsgwp=False))
        {'actor': 'dit', 'use_history': True, 'use_fsgwp': False}
    """
    config = getattr(policy, "config", None)
    if config is None:
        return {}
    return {"actor": config.actor.kind, "use_history": config.use_history, "use_fsgwp": config.use_fsgwp}


def actor_settings(policy: torch.nn.Module) -> dict[str, Any] | None:
    """The sampler settings of ``policy.actor`` that change its actions (reported with every result).

    Example:
        >>> from stemvla import make_stemvla
        >>> actor_settings(make_stemvla("tiny", actor="flow"))
        {'class': 'FlowMatchingActor', 'num_inference_steps': 10, 'clip_sample': 1.5}
    """
    actor = getattr(policy, "actor", None)
    if actor is None:
        return None
    names = ("num_inference_steps", "eta", "timestep_spacing", "clip_sample")
    found = {name: getattr(actor, name) for name in names if getattr(actor, name, None) is not None}
    return {"class": type(actor).__name__, **found}


def with_actor_settings(policy: torch.nn.Module, settings: dict[str, str]) -> torch.nn.Module:
    """``policy`` with its actor's runtime settings changed (``actor.num_inference_steps=20`` ...).

    Example:
        >>> from stemvla import make_stemvla
        >>> p = with_actor_settings(make_stemvla("tiny"), {"num_inference_steps": "4", "eta": "1.0"})
        >>> p.actor.num_inference_steps, p.actor.eta
        (4, 1.0)
    """
    if not settings:
        return policy
    values = {name: cli.coerce(f"actor.{name}", value, Any) for name, value in settings.items()}
    try:
        return policy.with_actor(policy.actor.get_new_version(**values))
    except ValueError as exc:
        raise ConfigError(f"actor settings {values}: {exc}") from exc
