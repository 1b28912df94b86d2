"""Exponential moving average (EMA) of a policy's trainable weights, for evaluation and checkpoints.

Diffusion policies are usually evaluated with EMA weights (Diffusion Policy, Chi et al. 2023): the
average over the last few hundred steps is smoother than the last iterate. torchrl's ``SoftUpdate``
updates a loss module's *target* networks, and ``torch.optim.swa_utils.AveragedModel`` keeps a second
deep copy of the whole module (the frozen VGGT encoder included); this keeps one shadow tensor per
trainable parameter and swaps it in place, so DDP, the optimizer and the loss module keep pointing
at the same parameters.

Example:
    >>> import torch
    >>> net = torch.nn.Linear(2, 1)
    >>> ema = WeightEMA(net, decay=0.9)
    >>> with torch.no_grad():
    ...     _ = net.weight.add_(1.0)
    >>> ema.update(net)
    >>> with ema.swapped_in(net):
    ...     bool((net.weight < ema.shadow["weight"] + 1e-6).all())
    True
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


class WeightEMA:
    """EMA of ``module``'s trainable parameters with the usual warm-up.

    The decay at update ``t`` is ``min(decay, (1 + t) / (10 + t))``, so early averages are not
    dominated by the random initialisation (0.999 is reached after ~9,000 updates; a 2,500-step run
    averages over roughly its last few hundred steps).

    Args:
        module: the module whose ``requires_grad`` parameters are averaged (frozen ones are left alone).
        decay: the largest decay, in ``(0, 1)``.
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.num_updates = 0
        self.shadow = {n: p.detach().clone() for n, p in module.named_parameters() if p.requires_grad}

    def _params(self, module: nn.Module) -> list[torch.Tensor]:
        params = dict(module.named_parameters())
        missing = [n for n in self.shadow if n not in params]
        if missing:
            raise KeyError(
                f"WeightEMA: the module has no parameter {missing[0]!r} (built for another module?)"
            )
        return [params[n] for n in self.shadow]

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.num_updates) / (10.0 + self.num_updates))

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        """Move the averages toward ``module``'s current weights (call after each optimizer step)."""
        self.num_updates += 1
        weight = 1.0 - self.current_decay()
        shadows = list(self.shadow.values())
        torch._foreach_lerp_(
            shadows, [p.detach().to(s.dtype) for p, s in zip(self._params(module), shadows)], weight
        )

    @contextmanager
    def swapped_in(self, module: nn.Module) -> Iterator[nn.Module]:
        """Within the block ``module`` holds the averaged weights; its own come back afterwards."""
        params = self._params(module)
        with torch.no_grad():
            backup = [p.detach().clone() for p in params]
            for p, s in zip(params, self.shadow.values()):
                p.copy_(s)
        try:
            yield module
        finally:
            with torch.no_grad():
                for p, b in zip(params, backup):
                    p.copy_(b)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The shadow weights (keys are parameter names), for a safetensors file."""
        return {n: s.contiguous() for n, s in self.shadow.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor], num_updates: int) -> None:
        missing = [n for n in self.shadow if n not in state]
        if missing:
            raise KeyError(f"WeightEMA: saved EMA weights lack {missing[0]!r}")
        for n, s in self.shadow.items():
            s.copy_(state[n])
        self.num_updates = int(num_updates)
