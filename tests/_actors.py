"""Test helper: an action head whose chunks depend on its condition.

The actors start adaLN-zero (zero output and modulation layers): an untrained head's chunk does not
depend on the condition at all, and after the 3 training steps of a test run it moves with it by
~1e-10, below what a test can tell from float32 rounding. With the weights re-drawn here the shift
is ~1e-5.
"""

from __future__ import annotations

import torch


def condition_sensitive(policy: torch.nn.Module, *, std: float = 0.05, seed: int = 0) -> torch.nn.Module:
    """Re-draw every ``Linear`` weight of ``policy.actor`` from ``N(0, std^2)`` (seeded), in place.

    Example:
        >>> from stemvla import make_stemvla
        >>> policy = condition_sensitive(make_stemvla("tiny", actor="flow"))
        >>> bool(policy.actor.net.out.weight.abs().sum() > 0)
        True
    """
    torch.manual_seed(seed)
    for module in policy.actor.modules():
        if isinstance(module, torch.nn.Linear):
            torch.nn.init.normal_(module.weight, std=std)
    return policy
