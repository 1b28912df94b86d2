"""LeRobot v3 datasets through torchrl's ``LeRobotExperienceReplay``, converted to the frame table.

:data:`LEROBOT_KEY_MAP` renames LeRobot columns to StemVLA keys (``observation.images.image`` ->
``keys.IMAGE``, ``observation.images.wrist_image`` -> ``keys.WRIST_IMAGE``, ``observation.state`` ->
``keys.STATE``, ``action``, ``task`` -> ``keys.INSTRUCTION``, ``episode_index`` -> ``keys.EPISODE``,
``frame_index`` -> ``keys.FRAME_INDEX``). Images are taken as stored (the LeRobot LIBERO datasets are
already upright); HWC frames are transposed to CHW and float frames in ``[0, 1]`` become uint8.

Example:
    >>> import torch
    >>> columns = {
    ...     "observation.images.image": torch.zeros(6, 3, 8, 8, dtype=torch.uint8),
    ...     "observation.state": torch.zeros(6, 8), "action": torch.zeros(6, 7),
    ...     "episode_index": torch.tensor([0, 0, 0, 1, 1, 1]), "frame_index": torch.tensor([0, 1, 2] * 2),
    ...     "task": ["pick"] * 3 + ["place"] * 3}
    >>> table = frame_table_from_lerobot(lerobot_from_columns(columns))
    >>> table.num_episodes, table.instructions
    (2, ['pick', 'place'])
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data.datasets import LeRobotExperienceReplay

from stemvla import keys
from stemvla.data.errors import data_error
from stemvla.data.frames import Episode, FrameTable

LEROBOT_KEY_MAP: dict[str, Any] = {
    "observation.images.image": keys.IMAGE,
    "observation.images.wrist_image": keys.WRIST_IMAGE,
    "observation.state": keys.STATE,
    "action": keys.ACTION,
    "task": keys.INSTRUCTION,
    "episode_index": keys.EPISODE,
    "frame_index": keys.FRAME_INDEX,
}


def lerobot_from_columns(columns: dict[str, Any], **kwargs: Any) -> LeRobotExperienceReplay:
    """``LeRobotExperienceReplay.from_columns`` with :data:`LEROBOT_KEY_MAP` (no network)."""
    return LeRobotExperienceReplay.from_columns(columns, key_map=LEROBOT_KEY_MAP, **kwargs)


def load_lerobot(
    repo_id: str, *, root: str | Path | None = None, download: bool = False, **kwargs: Any
) -> LeRobotExperienceReplay:
    """Open a LeRobot hub dataset (v2/v3) with :data:`LEROBOT_KEY_MAP`; ``download=True`` fetches it."""
    return LeRobotExperienceReplay(repo_id, root=root, download=download, key_map=LEROBOT_KEY_MAP, **kwargs)


def frame_table_from_lerobot(source: LeRobotExperienceReplay | TensorDictBase) -> FrameTable:
    """Convert a LeRobot replay buffer (or its ``[N]`` TensorDict, keys as in :data:`LEROBOT_KEY_MAP`).

    Frames are sorted by (episode, frame index); episode ids are renumbered 0..E-1 in that order.
    """
    label = f"lerobot:{getattr(source, 'repo_id', 'local')}"
    data = source if is_tensor_collection(source) else source.storage.get(slice(None))
    leaves = set(data.keys(include_nested=True, leaves_only=True))
    for key in (keys.IMAGE, keys.STATE, keys.ACTION, keys.EPISODE):
        if key not in leaves:
            raise data_error(
                label, key, f"missing column (have {sorted(str(k) for k in leaves)}); check the key_map"
            )
    if keys.INSTRUCTION not in data.keys(include_nested=True):
        raise data_error(label, keys.INSTRUCTION, "missing column ('task' in LeRobot)")
    episode = data.get(keys.EPISODE).to(torch.int64).reshape(-1)
    frame = data.get(keys.FRAME_INDEX).to(torch.int64).reshape(-1) if keys.FRAME_INDEX in leaves else None
    order = _sort_order(episode, frame)
    instructions = data.get(keys.INSTRUCTION)
    instructions = instructions.tolist() if hasattr(instructions, "tolist") else list(instructions)
    columns = {
        keys.IMAGE: _as_chw_uint8(data.get(keys.IMAGE), label, keys.IMAGE),
        keys.STATE: data.get(keys.STATE).to(torch.float32),
        keys.ACTION: data.get(keys.ACTION).to(torch.float32),
    }
    if keys.WRIST_IMAGE in leaves:
        columns[keys.WRIST_IMAGE] = _as_chw_uint8(data.get(keys.WRIST_IMAGE), label, keys.WRIST_IMAGE)
    frames = TensorDict(columns, batch_size=[len(episode)])[order]
    episode = episode[order]
    _, lengths = torch.unique_consecutive(episode, return_counts=True)
    episodes, start = [], 0
    for n in lengths.tolist():
        first = int(order[start])
        episodes.append(
            Episode(
                frames[start : start + n], str(instructions[first]), f"{label}:episode_{int(episode[start])}"
            )
        )
        start += n
    return FrameTable.from_episodes(episodes)


def _sort_order(episode: torch.Tensor, frame: torch.Tensor | None) -> torch.Tensor:
    if frame is None:
        return torch.sort(episode, stable=True).indices
    composite = episode * (int(frame.max()) + 1) + frame
    return torch.sort(composite, stable=True).indices


def _as_chw_uint8(images: Any, label: str, key: Any) -> torch.Tensor:
    if not isinstance(images, torch.Tensor):
        raise data_error(
            label, key, f"expected decoded frames, got {type(images).__name__} (video columns need decoding)"
        )
    if images.ndim != 4:
        raise data_error(label, key, f"expected shape (N,3,H,W) or (N,H,W,3), got {tuple(images.shape)}")
    if images.shape[1] != 3 and images.shape[-1] == 3:
        images = images.permute(0, 3, 1, 2)
    if images.shape[1] != 3:
        raise data_error(label, key, f"expected shape (N,3,H,W) or (N,H,W,3), got {tuple(images.shape)}")
    if images.is_floating_point():
        images = (images.clamp(0, 1) * 255).round().to(torch.uint8)
    if images.dtype != torch.uint8:
        raise data_error(label, key, f"expected uint8 or float frames, got {images.dtype}")
    return images.contiguous()
