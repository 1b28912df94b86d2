"""Normalize actions or states with saved dataset statistics (an ``nn.Module`` with buffers).

Modes: ``"mean_std"`` -> ``(x - mean) / std``; ``"min_max"`` -> ``[-1, 1]`` from min/max;
``"quantile"`` -> ``[-1, 1]`` from q01/q99 (values beyond go past +-1, not clipped). Dimensions whose
values are all -1/+1 (the LIBERO gripper action) are left as they are when ``skip_binary`` (default):
they already are in ``[-1, 1]`` and a diffusion/flow head should see the exact +-1 targets.
Constant dimensions get scale 1 (no division by zero). The statistics are buffers, so they travel with
the policy's ``state_dict``.

Example:
    >>> import torch
    >>> from stemvla.data.stats import FieldStats
    >>> x = torch.tensor([[0.0, -1.0], [2.0, 1.0], [4.0, 1.0]])
    >>> norm = Normalizer(FieldStats.compute(x), mode="min_max")
    >>> norm.normalize(x).tolist()
    [[-1.0, -1.0], [0.0, 1.0], [1.0, 1.0]]
    >>> torch.allclose(norm.unnormalize(norm.normalize(x)), x)
    True
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from stemvla.data.stats import FieldStats

Mode = Literal["mean_std", "min_max", "quantile"]


class Normalizer(nn.Module):
    """``normalize``/``unnormalize`` the last dimension with ``loc``/``scale`` buffers (``forward`` = normalize)."""

    def __init__(
        self, stats: FieldStats, mode: Mode = "mean_std", *, skip_binary: bool = True, eps: float = 1e-6
    ) -> None:
        super().__init__()
        if mode == "mean_std":
            loc, scale = stats.mean, stats.std
        elif mode == "min_max":
            loc, scale = (stats.max + stats.min) / 2, (stats.max - stats.min) / 2
        elif mode == "quantile":
            loc, scale = (stats.q99 + stats.q01) / 2, (stats.q99 - stats.q01) / 2
        else:
            raise ValueError(f"Normalizer: mode must be 'mean_std', 'min_max' or 'quantile', got {mode!r}")
        self.mode = mode
        scale = torch.where(scale.abs() < eps, torch.ones_like(scale), scale)
        active = ~stats.binary if skip_binary else torch.ones_like(stats.binary)
        self.register_buffer("loc", torch.where(active, loc, torch.zeros_like(loc)).float())
        self.register_buffer("scale", torch.where(active, scale, torch.ones_like(scale)).float())

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc.to(x.dtype)) / self.scale.to(x.dtype)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.scale.to(y.dtype) + self.loc.to(y.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, dim={self.loc.numel()}"
