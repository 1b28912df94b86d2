"""What every actor shares outside the class: its tensordict keys and the Gaussian log-density.

Example:
    >>> ActorKeys().condition
    ('latent', 'action')
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict.utils import NestedKey

from stemvla import keys as K

Steps = slice | Sequence[int] | None
Grid = dict[str, torch.Tensor]

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_log_prob(x: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Elementwise ``log N(x; loc, scale^2)`` (the one formula used for sampling and re-evaluation).

    Example:
        >>> round(float(gaussian_log_prob(torch.zeros(()), torch.zeros(()), torch.ones(()))), 4)
        -0.9189
    """
    return -((x - loc) ** 2) / (2 * scale**2) - torch.log(scale) - _LOG_SQRT_2PI


@dataclass
class ActorKeys:
    """Tensordict keys of an actor; pass an instance or a dict of overrides as ``keys=``.

    Attributes:
        condition: the action latents the actor reads, ``[..., q, D]``.
        chunk: the sampled, normalized action chunk it writes, ``[..., n, A]``.
        chain: the denoising chain ``x_K, ..., x_0`` (RL mode), ``[..., K+1, n, A]``.
        chain_log_prob: per-step, per-chunk-step log-densities of the chain (RL mode), ``[..., K, n]``.
        noise: the initial noise ``x_K`` (RL mode), ``[..., n, A]``.

    Example:
        >>> ActorKeys(condition="cond").chunk
        ('vla_action', 'chunk')
    """

    condition: NestedKey = K.LATENT_ACTION
    chunk: NestedKey = K.ACTION_CHUNK
    chain: NestedKey = K.ACTION_CHAIN
    chain_log_prob: NestedKey = K.ACTION_CHAIN_LOG_PROB
    noise: NestedKey = K.ACTION_NOISE
