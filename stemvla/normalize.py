"""Per-dimension statistics and the :class:`Normalizer` built from them (an ``nn.Module`` with buffers).

This module sits below both the policy (which carries normalizers) and the data layer (which computes
the statistics), so neither imports the other.

Modes: ``"mean_std"`` -> ``(x - mean) / std``; ``"min_max"`` -> ``[-1, 1]`` from min/max;
``"quantile"`` -> ``[-1, 1]`` from q01/q99 (values beyond go past +-1, not clipped). Dimensions whose
values are all -1/+1 (the LIBERO gripper action) are left as they are when ``skip_binary`` (default):
they already are in ``[-1, 1]`` and a diffusion/flow head should see the exact +-1 targets.
Constant dimensions get scale 1 (no division by zero). The statistics are buffers, so they travel with
the policy's ``state_dict``.

Example:
    >>> import torch
    >>> x = torch.tensor([[0.0, -1.0], [2.0, 1.0], [4.0, 1.0]])
    >>> norm = Normalizer(FieldStats.compute(x), mode="min_max")
    >>> norm.normalize(x).tolist()
    [[-1.0, -1.0], [0.0, 1.0], [1.0, 1.0]]
    >>> torch.allclose(norm.unnormalize(norm.normalize(x)), x)
    True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

__all__ = ["MODES", "STAT_NAMES", "FieldStats", "Mode", "Normalizer", "identity_normalizer"]

STAT_NAMES = ("mean", "std", "min", "max", "q01", "q99")
Mode = Literal["mean_std", "min_max", "quantile"]
MODES = ("mean_std", "min_max", "quantile")


@dataclass
class FieldStats:
    """Per-dimension statistics of one ``[N, D]`` column (float32 tensors ``[D]``; ``binary`` bool).

    Example:
        >>> s = FieldStats.compute(torch.tensor([[0.0, -1.0], [2.0, 1.0]]))
        >>> s.mean.tolist(), s.binary.tolist()
        ([1.0, 0.0], [False, True])
    """

    mean: torch.Tensor
    std: torch.Tensor
    min: torch.Tensor
    max: torch.Tensor
    q01: torch.Tensor
    q99: torch.Tensor
    binary: torch.Tensor

    @classmethod
    def compute(cls, values: torch.Tensor) -> FieldStats:
        x = values.to(torch.float64).reshape(values.shape[0], -1)
        if len(x) == 0:
            raise ValueError("FieldStats.compute: no frames")
        q = torch.from_numpy(np.quantile(x.numpy(), [0.01, 0.99], axis=0))  # no size limit, unlike torch
        binary = ((x - 1).abs() < 1e-6) | ((x + 1).abs() < 1e-6)
        return cls(
            mean=x.mean(0).float(),
            std=x.std(0, unbiased=False).float(),
            min=x.min(0).values.float(),
            max=x.max(0).values.float(),
            q01=q[0].float(),
            q99=q[1].float(),
            binary=binary.all(0),
        )

    def to_dict(self) -> dict[str, list]:
        return {name: getattr(self, name).tolist() for name in (*STAT_NAMES, "binary")}

    @classmethod
    def from_dict(cls, payload: dict[str, list]) -> FieldStats:
        values = {name: torch.tensor(payload[name], dtype=torch.float32) for name in STAT_NAMES}
        return cls(**values, binary=torch.tensor(payload["binary"], dtype=torch.bool))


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


def identity_normalizer(dim: int) -> Normalizer:
    """A :class:`Normalizer` that changes nothing (until dataset statistics are loaded).

    Example:
        >>> identity_normalizer(3).normalize(torch.tensor([1.0, -2.0, 3.0])).tolist()
        [1.0, -2.0, 3.0]
    """
    zeros, ones = torch.zeros(dim), torch.ones(dim)
    stats = FieldStats(
        mean=zeros,
        std=ones,
        min=-ones,
        max=ones,
        q01=-ones,
        q99=ones,
        binary=torch.zeros(dim, dtype=torch.bool),
    )
    return Normalizer(stats, mode="mean_std")
