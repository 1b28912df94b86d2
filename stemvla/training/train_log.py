"""What the training loop logs each ``log.log_every`` steps, and its throughput meter.

Example:
    >>> meter = SampleRate()
    >>> meter.add(8)
    >>> meter.rate() > 0
    True
"""

from __future__ import annotations

import time
from typing import Any

import torch
from tensordict import TensorDictBase


class SampleRate:
    """Samples per second since the last :meth:`rate` (or since construction)."""

    def __init__(self) -> None:
        self._start, self._count = time.time(), 0

    def add(self, samples: int) -> None:
        self._count += samples

    def rate(self) -> float:
        """The rate over the window now ending; starts the next window."""
        rate = self._count / max(time.time() - self._start, 1e-9)
        self._start, self._count = time.time(), 0
        return rate


def log_train_step(
    logger: Any,
    step: int,
    loss: torch.Tensor,
    losses: TensorDictBase,
    *,
    grad_norm: torch.Tensor,
    lr: float,
    samples_per_s: float,
) -> None:
    """``train_loss``, each ``train_loss_*`` term, the gradient norm, the learning rate and the throughput."""
    logger.log_scalar("train_loss", loss.item(), step=step)
    for k, v in losses.items():
        if isinstance(k, str) and k.startswith("loss_"):
            logger.log_scalar(f"train_{k}", float(v), step=step)
    logger.log_scalar("train_grad_norm", float(grad_norm), step=step)
    logger.log_scalar("train_lr", lr, step=step)
    logger.log_scalar("train_samples_per_s", samples_per_s, step=step)
