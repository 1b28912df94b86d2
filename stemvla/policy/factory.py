"""``make_stemvla``: a :class:`~stemvla.policy.modeling.StemVLAPolicy` from a preset or config, with overrides.

Example:
    >>> policy = make_stemvla("tiny", actor="flow", use_fsgwp=False)
    >>> type(policy.actor).__name__, policy.geometry_head is None
    ('FlowMatchingActor', True)
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase

from stemvla.policy.config import StemVLAConfig, model_config
from stemvla.policy.modeling import StemVLAPolicy, build_stemvla

__all__ = ["build_stemvla", "make_stemvla"]


def make_stemvla(
    preset: str | StemVLAConfig = "tiny",
    *,
    actor: str | TensorDictModuleBase | None = None,
    device: torch.device | str | None = None,
    **overrides: Any,
) -> StemVLAPolicy:
    """Build a StemVLA policy from a preset (``tiny``, ``small``, ``paper``) with overrides.

    ``actor`` is ``"dit"``, ``"flow"``, any module with the actor's keys (then used as is), or
    ``None``: the config's own (``actor.kind``; ``"dit"`` in every preset).
    Ablations: ``use_history=False``, ``use_fsgwp=False``, ``use_pixel_head=False``.
    Dotted overrides reach any field: ``make_stemvla("small", **{"backbone.num_layers": 2})``.
    A config passed as ``preset`` is copied, never modified.

    Example:
        >>> policy = make_stemvla("tiny", use_history=False)
        >>> policy.geometry_head is not None, any("history" in str(k) for k in policy.in_keys)
        (True, False)
    """
    custom_actor = None
    if isinstance(actor, str):
        overrides["actor"] = actor
    elif actor is not None:
        custom_actor = actor
    cfg = model_config(preset, **overrides)
    policy = build_stemvla(cfg, device=device)
    if custom_actor is not None:
        policy = policy.with_actor(custom_actor)
    return policy
