"""Where and how a run computes: its device, bf16 autocast, torch threads, the fused optimizer and
the module inside a DDP / compiled wrapper."""

from __future__ import annotations

import os
import time
from contextlib import nullcontext
from typing import Any

import torch
from torch import nn

from stemvla.training.errors import RunError


def resolve_device(name: str = "auto") -> torch.device:
    """``"auto"`` -> ``cuda:<LOCAL_RANK>`` when a GPU exists, else ``cpu``.

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cpu")
    return torch.device(name)


def resolve_eval_device(name: str, trained_on: str | None = None) -> torch.device:
    """The evaluation device: ``"auto"`` -> ``trained_on`` (the device the policy was trained on) when
    this machine has it, else the CPU; an explicit ``cpu`` / ``cuda`` / ``cuda:1`` as given.

    A ``cuda:k`` this machine lacks (a run trained on another GPU) falls back to ``cuda:0``; a
    ``trained_on`` of ``"auto"`` (a checkpoint that recorded only the setting) resolves as training
    would here.

    Example:
        >>> resolve_eval_device("cpu", "cuda:0"), resolve_eval_device("auto", None)
        (device(type='cpu'), device(type='cpu'))
    """
    try:
        if name != "auto":
            return torch.device(name)
        if trained_on is None:
            return torch.device("cpu")
        if trained_on == "auto":
            return resolve_device("auto")
        dev = torch.device(trained_on)
    except RuntimeError as exc:  # torch.device's own message is several lines long
        bad = trained_on if name == "auto" else name
        raise RunError(
            f"eval.device={name!r}: expected 'auto', 'cpu', 'cuda' or 'cuda:<index>', cannot read {bad!r}"
        ) from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        index = dev.index if dev.index is not None else 0
        return torch.device("cuda", index if index < torch.cuda.device_count() else 0)
    return dev if dev.type == "cpu" else torch.device("cpu")


def autocast(device: torch.device, enabled: bool) -> Any:
    """bf16 autocast on CPU (AMX) or GPU when ``enabled``, else a no-op context."""
    if not enabled:
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def configure_threads(threads: int = 0, *, world_size: int = 1) -> int:
    """Set torch's intra-op threads; ``0`` = auto: the cores free right now, shared by the processes.

    OpenMP threads spin-wait for each other, so on shared cores one thread per process trains several
    times faster than two (measured here: 2.6 vs 0.3 samples/s), while on an idle machine two threads
    train 1.4x faster than one. "Free" is measured over a short window (:func:`busy_cores`), not the
    1-minute load average, which still counts the demo generation that just finished.

    Example:
        >>> configure_threads(1)
        1
    """
    if threads <= 0:
        cores = os.cpu_count() or 1
        free = max(1.0, cores - busy_cores())
        threads = max(1, int(free + 0.5) // max(world_size, 1))
    torch.set_num_threads(threads)
    return threads


def busy_cores(window_s: float = 0.5) -> float:
    """Cores busy with other work, from two ``/proc/stat`` reads ``window_s`` apart (load average
    where ``/proc/stat`` is missing).

    Example:
        >>> 0.0 <= busy_cores(0.05) <= (os.cpu_count() or 1)
        True
    """

    def read() -> tuple[int, int] | None:
        try:
            with open("/proc/stat") as f:
                fields = [int(x) for x in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
        return sum(fields), idle

    cores = os.cpu_count() or 1
    first = read()
    if first is None:
        return min(float(cores), os.getloadavg()[0])
    time.sleep(window_s)
    second = read()
    total, idle = second[0] - first[0], second[1] - first[1]
    if total <= 0:
        return 0.0
    return cores * (total - idle) / total


def fused_adamw_ok(params: list[torch.Tensor]) -> bool:
    """Whether ``AdamW(fused=True)`` applies: every parameter a float tensor on CPU or CUDA.

    The fused kernel updates all parameters in one call instead of ~10 ops per tensor (330 tensors
    in `small`): 3x faster optimizer steps on 2 CPU cores (bench/train_throughput.py).

    Example:
        >>> fused_adamw_ok([torch.zeros(2, requires_grad=True)])
        True
    """
    return bool(params) and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a DDP / compiled wrapper."""
    while (
        hasattr(module, "module") and isinstance(module.module, nn.Module) and not hasattr(module, "config")
    ):
        module = module.module
    return getattr(module, "_orig_mod", module)
