"""Seeded train/validation split by episode (never by frame), optionally stratified by task.

Example:
    >>> s = split_episodes(10, val_fraction=0.2, seed=0)
    >>> len(s.train), len(s.val), set(s.train.tolist()).isdisjoint(s.val.tolist())
    (8, 2, True)
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class EpisodeSplit(NamedTuple):
    train: torch.Tensor  # int64 episode ids, sorted
    val: torch.Tensor


def split_episodes(
    num_episodes: int, *, val_fraction: float = 0.1, seed: int = 0, tasks: torch.Tensor | None = None
) -> EpisodeSplit:
    """Hold out ``round(val_fraction * n)`` episodes; with ``tasks`` (task id per episode) per task.

    Stratified: every task with at least 2 episodes gives at least one validation episode when
    ``val_fraction > 0``, so validation covers all tasks.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"split_episodes: val_fraction must be in [0, 1), got {val_fraction}")
    generator = torch.Generator().manual_seed(seed)
    groups = (
        [torch.arange(num_episodes)]
        if tasks is None
        else [torch.nonzero(tasks == t).flatten() for t in torch.unique(tasks)]
    )
    val = []
    for group in groups:
        n_val = int(round(val_fraction * len(group)))
        if tasks is not None and val_fraction > 0 and len(group) >= 2:
            n_val = max(n_val, 1)
        n_val = min(n_val, len(group) - 1) if len(group) > 1 else 0
        val.append(group[torch.randperm(len(group), generator=generator)[:n_val]])
    val_ids = torch.sort(torch.cat(val)).values if val else torch.empty(0, dtype=torch.int64)
    is_val = torch.zeros(num_episodes, dtype=torch.bool)
    is_val[val_ids] = True
    return EpisodeSplit(train=torch.nonzero(~is_val).flatten(), val=val_ids)
