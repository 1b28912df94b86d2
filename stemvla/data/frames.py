"""The internal frame-table format that every data source (LIBERO HDF5, LeRobot) is converted to.

An :class:`Episode` holds the per-frame columns of one demonstration. A :class:`FrameTable` is the
flat ``[N]`` TensorDict of all frames, episodes stored back to back, with bookkeeping columns:

======================  ===============  ==========================================================
key                     dtype / shape    meaning
======================  ===============  ==========================================================
``keys.IMAGE``          uint8 [3,H,W]    agent-view camera, upright (the ``LiberoEnv`` convention)
``keys.WRIST_IMAGE``    uint8 [3,H,W]    wrist camera (optional column)
``keys.STATE``          float32 [S]      8-D LIBERO state (eef pos, axis-angle, gripper qpos)
``keys.ACTION``         float32 [A]      7-D action (delta pose, gripper -1 open / +1 close)
``keys.EPISODE``        int64 []         episode id, 0..E-1 in storage order
``keys.FRAME_INDEX``    int64 []         index of the frame inside its episode
``keys.TASK_ID``        int64 []         index into :attr:`FrameTable.instructions`
``keys.DONE``           bool [1]         True on the last frame of each episode
======================  ===============  ==========================================================

Instructions are kept once per task (a list of strings), not per frame.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> def ep(n):
    ...     return Episode(TensorDict({keys.IMAGE: torch.zeros(n, 3, 4, 4, dtype=torch.uint8),
    ...                                keys.STATE: torch.zeros(n, 8), keys.ACTION: torch.zeros(n, 7)}, [n]),
    ...                    instruction="pick", source="demo")
    >>> table = FrameTable.from_episodes([ep(3), ep(2)])
    >>> table.frames[keys.EPISODE].tolist(), table.frames[keys.FRAME_INDEX].tolist()
    ([0, 0, 0, 1, 1], [0, 1, 2, 0, 1])
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from stemvla import keys
from stemvla.data.errors import data_error

#: columns an episode must carry; WRIST_IMAGE is optional
EPISODE_KEYS: tuple = (keys.IMAGE, keys.STATE, keys.ACTION)
OPTIONAL_EPISODE_KEYS: tuple = (keys.WRIST_IMAGE,)
#: bookkeeping columns added by the frame table
BOOKKEEPING_KEYS: tuple = (keys.EPISODE, keys.FRAME_INDEX, keys.TASK_ID, keys.DONE)


@dataclass
class Episode:
    """One demonstration: per-frame columns ``[T]`` plus its instruction and where it came from.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from stemvla import keys
        >>> e = Episode(TensorDict({keys.ACTION: torch.zeros(5, 7)}, [5]), "open the drawer", "x.hdf5:data/demo_0")
        >>> len(e)
        5
    """

    frames: TensorDictBase
    instruction: str
    source: str
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.frames.batch_size[0])


def validate_episode(episode: Episode, *, wrist: bool | None = None) -> None:
    """Check the columns, dtypes and shapes of an episode; raise ``StemVLADataError`` naming the key."""
    frames = episode.frames
    if frames.batch_dims != 1 or len(episode) == 0:
        raise data_error(
            episode.source, "frames", f"expected a non-empty [T] episode, got batch {frames.batch_size}"
        )
    present = set(frames.keys(include_nested=True, leaves_only=True))
    required = EPISODE_KEYS + ((keys.WRIST_IMAGE,) if wrist else ())
    for key in required:
        if key not in present:
            raise data_error(episode.source, key, "missing column")
    image_keys = (keys.IMAGE, keys.WRIST_IMAGE) if keys.WRIST_IMAGE in present else (keys.IMAGE,)
    for key in image_keys:
        img = frames.get(key)
        if img.dtype != torch.uint8 or img.ndim != 4 or img.shape[1] != 3:
            raise data_error(
                episode.source, key, f"expected shape (T,3,H,W) uint8, got {tuple(img.shape)} {img.dtype}"
            )
    for key in (keys.STATE, keys.ACTION):
        value = frames.get(key)
        if value.ndim != 2 or not value.is_floating_point():
            raise data_error(
                episode.source, key, f"expected shape (T,D) float, got {tuple(value.shape)} {value.dtype}"
            )


@dataclass
class FrameTable:
    """All frames of a dataset as one flat ``[N]`` TensorDict, episodes contiguous (see module docstring).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from stemvla import keys
        >>> e = Episode(TensorDict({keys.IMAGE: torch.zeros(2, 3, 4, 4, dtype=torch.uint8),
        ...     keys.STATE: torch.zeros(2, 8), keys.ACTION: torch.zeros(2, 7)}, [2]), "pick", "demo")
        >>> t = FrameTable.from_episodes([e, e])
        >>> t.num_frames, t.num_episodes, t.instructions
        (4, 2, ['pick'])
    """

    frames: TensorDictBase
    instructions: list[str]
    sources: list[str]

    @property
    def num_frames(self) -> int:
        return int(self.frames.batch_size[0])

    @property
    def num_episodes(self) -> int:
        return len(self.sources)

    @classmethod
    def from_episodes(cls, episodes: Iterable[Episode]) -> FrameTable:
        """Concatenate episodes; task ids enumerate distinct instructions in order of first appearance."""
        parts, sources = [], []
        tasks = TaskIndex()
        for episode_id, episode in enumerate(episodes):
            parts.append(with_bookkeeping(episode, episode_id, tasks.id(episode.instruction)))
            sources.append(episode.source)
        if not parts:
            raise data_error("<frame table>", "episodes", "no episodes (empty dataset)")
        return cls(torch.cat(parts, 0), tasks.instructions, sources)

    def episode_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(offsets, lengths)`` int64 ``[E]``: where each episode starts in the table and its length."""
        return episode_bounds(self.frames.get(keys.EPISODE), source="<frame table>")

    def iter_episodes(self) -> Iterator[Episode]:
        """Yield the episodes back (views of :attr:`frames` without the bookkeeping columns)."""
        offsets, lengths = self.episode_bounds()
        task = self.frames.get(keys.TASK_ID)
        payload = self.frames.exclude(*BOOKKEEPING_KEYS)
        for e, (o, n) in enumerate(zip(offsets.tolist(), lengths.tolist())):
            yield Episode(payload[o : o + n], self.instructions[int(task[o])], self.sources[e])


class TaskIndex:
    """Map instruction strings to task ids in order of first appearance.

    Example:
        >>> t = TaskIndex()
        >>> t.id("a"), t.id("b"), t.id("a"), t.instructions
        (0, 1, 0, ['a', 'b'])
    """

    def __init__(self) -> None:
        self.instructions: list[str] = []
        self._ids: dict[str, int] = {}

    def id(self, instruction: str) -> int:
        if instruction not in self._ids:
            self._ids[instruction] = len(self.instructions)
            self.instructions.append(instruction)
        return self._ids[instruction]


def with_bookkeeping(episode: Episode, episode_id: int, task_id: int) -> TensorDict:
    """Return the episode's frames plus EPISODE, FRAME_INDEX, TASK_ID and DONE columns (validated)."""
    validate_episode(episode)
    n = len(episode)
    frames = episode.frames.select(
        *EPISODE_KEYS, *_present(episode.frames, OPTIONAL_EPISODE_KEYS)
    ).to_tensordict()
    frames.set(keys.STATE, frames.get(keys.STATE).to(torch.float32))
    frames.set(keys.ACTION, frames.get(keys.ACTION).to(torch.float32))
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = True
    frames.set(keys.EPISODE, torch.full((n,), episode_id, dtype=torch.int64))
    frames.set(keys.FRAME_INDEX, torch.arange(n, dtype=torch.int64))
    frames.set(keys.TASK_ID, torch.full((n,), task_id, dtype=torch.int64))
    frames.set(keys.DONE, done)
    return frames


def episode_bounds(
    episode_ids: torch.Tensor, *, source: str = "<frames>"
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(offsets, lengths)`` of episodes 0..E-1 stored contiguously in order; raise if they are not."""
    ids = torch.as_tensor(episode_ids).to(torch.int64)
    values, lengths = torch.unique_consecutive(ids, return_counts=True)
    if not torch.equal(values, torch.arange(len(values))):
        raise data_error(
            source, keys.EPISODE, "episodes must be stored contiguously with ids 0..E-1 in order"
        )
    offsets = torch.cumsum(lengths, 0) - lengths
    return offsets, lengths


def frame_indices(
    offsets: torch.Tensor, lengths: torch.Tensor, episodes: torch.Tensor | None = None
) -> torch.Tensor:
    """Global indices of every frame of ``episodes`` (all episodes when ``None``), vectorized.

    Example:
        >>> frame_indices(torch.tensor([0, 3, 5]), torch.tensor([3, 2, 4]), torch.tensor([2, 0])).tolist()
        [5, 6, 7, 8, 0, 1, 2]
    """
    if episodes is not None:
        episodes = torch.as_tensor(episodes, dtype=torch.int64)
        offsets, lengths = offsets[episodes], lengths[episodes]
    total = int(lengths.sum())
    shift = torch.repeat_interleave(offsets - (torch.cumsum(lengths, 0) - lengths), lengths)
    return torch.arange(total, dtype=torch.int64) + shift


def _present(td: TensorDictBase, candidates: tuple) -> list:
    leaves = set(td.keys(include_nested=True, leaves_only=True))
    return [k for k in candidates if k in leaves]
