"""Stopping a training loop cleanly on SIGINT / SIGTERM: at a step boundary, on every rank at once."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import torch
import torch.distributed as dist

if TYPE_CHECKING:
    from stemvla.training.distributed import DistInfo


class StopRequested(Exception):
    """A run stopped on SIGINT / SIGTERM at a step boundary, after writing a checkpoint of that step.

    The message is the one line a user needs (where the checkpoint is, how to resume);
    :attr:`exit_code` is ``128 + signal number``, the shell's convention (130 SIGINT, 143 SIGTERM).
    """

    def __init__(self, message: str, signal_name: str) -> None:
        super().__init__(message)
        self.signal_name = signal_name
        self.exit_code = 128 + int(getattr(signal, signal_name, signal.SIGINT))


@contextmanager
def stop_on_signal(recipe: str) -> Iterator[Any]:
    """torchrl's :class:`~torchrl.checkpoint.StopOnSignal` for a recipe's loop: the first SIGINT or
    SIGTERM sets ``.requested``, which the loop reads between two steps (never inside one, so the
    optimizer, the scheduler and the step counter cannot disagree); a second one raises
    ``KeyboardInterrupt`` at once.

    Example:
        >>> with stop_on_signal("demo") as stop:
        ...     stop.requested
        False
    """
    from torchrl.checkpoint import StopOnSignal

    def note(name: str) -> None:  # inside the signal handler: os.write, not print (not reentrant)
        text = f"\n[{recipe}] {name}: stopping after this step (send it again to stop at once)\n"
        try:
            os.write(2, text.encode())
        except OSError:
            pass

    with StopOnSignal(on_request=note) as stop:
        yield stop


def stop_requested_anywhere(stop: Any, info: DistInfo | None = None) -> bool:
    """``stop.requested`` on any rank (an all-reduce under torchrun, so every rank stops at the same
    step: torchrun forwards a signal to each rank, and they need not see it at the same step)."""
    if info is None or not info.distributed:
        return stop.requested
    flag = torch.tensor([float(stop.requested)], device=info.device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())
