"""Action and state statistics, computed once per frame store and saved next to it as JSON.

Per dimension: ``mean``, ``std``, ``min``, ``max``, ``q01``, ``q99`` and ``binary`` (True when every
value is -1 or +1, like LIBERO's gripper action). ``stats.json`` carries the store's fingerprint and
the episode subset, so :func:`load_or_compute_stats` recomputes only when the data changed.
:meth:`DatasetStats.to_metadata` gives torchrl's ``RobotDatasetMetadata`` for ``ActionScaling``.

Example:
    >>> import torch
    >>> s = FieldStats.compute(torch.tensor([[0.0, -1.0], [2.0, 1.0]]))
    >>> s.mean.tolist(), s.binary.tolist()
    ([1.0, 0.0], [False, True])
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.data.vla import RobotDatasetMetadata

from stemvla import keys
from stemvla.data.errors import data_error
from stemvla.data.store import FrameStore, _write_json
from stemvla.normalize import FieldStats

FIELDS = {"action": keys.ACTION, "state": keys.STATE}


@dataclass
class DatasetStats:
    """Statistics of the ``action`` and ``state`` columns plus what data they were computed on."""

    action: FieldStats
    state: FieldStats
    num_frames: int
    data_fingerprint: str
    subset: str = "all"

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        payload = {
            "action": self.action.to_dict(),
            "state": self.state.to_dict(),
            "num_frames": self.num_frames,
            "data_fingerprint": self.data_fingerprint,
            "subset": self.subset,
        }
        _write_json(path, payload)
        return path

    @classmethod
    def load(cls, path: str | Path) -> DatasetStats:
        path = Path(path)
        try:
            payload = json.loads(path.read_text())
            return cls(
                action=FieldStats.from_dict(payload["action"]),
                state=FieldStats.from_dict(payload["state"]),
                num_frames=int(payload["num_frames"]),
                data_fingerprint=str(payload["data_fingerprint"]),
                subset=str(payload.get("subset", "all")),
            )
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
            raise data_error(path, "stats", f"cannot read statistics: {exc!r}") from exc

    def to_metadata(self, dataset_id: str = "libero", **kwargs: Any) -> RobotDatasetMetadata:
        """torchrl ``RobotDatasetMetadata`` with the action mean/std/min/max (``.to_json`` to save)."""
        return RobotDatasetMetadata(
            dataset_id,
            action_dim=int(self.action.mean.numel()),
            action_space=kwargs.pop("action_space", "eef_delta"),
            gripper_mode=kwargs.pop(
                "gripper_mode", "binary" if bool(self.action.binary[-1]) else "continuous"
            ),
            action_mean=self.action.mean,
            action_std=self.action.std,
            action_low=self.action.min,
            action_high=self.action.max,
            **kwargs,
        )


def compute_stats(store: FrameStore, episodes: torch.Tensor | None = None) -> DatasetStats:
    """Statistics over the frames of ``episodes`` (all when ``None``; pass the train split to avoid leakage)."""
    index = store.frame_indices(episodes)
    fields = {name: FieldStats.compute(store.column(key)[index]) for name, key in FIELDS.items()}
    return DatasetStats(
        **fields, num_frames=len(index), data_fingerprint=store.fingerprint, subset=_subset_tag(episodes)
    )


def load_or_compute_stats(
    store: FrameStore, path: str | Path | None = None, *, episodes: torch.Tensor | None = None
) -> DatasetStats:
    """Load ``path`` (default ``<store.root>/stats.json``) if it matches the data, else compute and save."""
    path = Path(path) if path is not None else store.root / "stats.json"
    if path.exists():
        stats = DatasetStats.load(path)
        if stats.data_fingerprint == store.fingerprint and stats.subset == _subset_tag(episodes):
            return stats
    stats = compute_stats(store, episodes)
    stats.save(path)
    return stats


def _subset_tag(episodes: torch.Tensor | None) -> str:
    if episodes is None:
        return "all"
    ids = torch.as_tensor(episodes, dtype=torch.int64).contiguous().numpy().tobytes()
    return "episodes:" + hashlib.blake2b(ids, digest_size=8).hexdigest()
