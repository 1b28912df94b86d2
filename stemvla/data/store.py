"""Write a dataset's frames once into a torchrl ``LazyMemmapStorage`` under a scratch directory.

:func:`build_frame_store` streams episodes (from a :class:`LiberoHDF5Dataset`, a :class:`FrameTable`,
a LeRobot replay buffer or a path) into a :class:`FrameStorage` and returns a :class:`FrameStore`: the
storage plus the per-episode index (offsets, lengths, tasks), the instructions and a content
fingerprint that feature caches and statistics are keyed by.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> from stemvla.data.frames import Episode, FrameTable
    >>> ep = Episode(TensorDict({keys.IMAGE: torch.zeros(4, 3, 8, 8, dtype=torch.uint8),
    ...     keys.STATE: torch.zeros(4, 8), keys.ACTION: torch.zeros(4, 7)}, [4]), "pick", "demo")
    >>> store = build_frame_store(FrameTable.from_episodes([ep, ep]))
    >>> store.num_frames, store.num_episodes, store.episode_offsets.tolist()
    (8, 2, [0, 4])
"""

from __future__ import annotations

import atexit
import hashlib
import json
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase, is_tensor_collection
from torchrl.data import LazyMemmapStorage

from stemvla import keys
from stemvla._io import atomic_write_text
from stemvla.data.errors import data_error
from stemvla.data.frames import Episode, FrameTable, TaskIndex, frame_indices, with_bookkeeping
from stemvla.data.libero_hdf5 import LiberoHDF5Dataset


def index_rows(column: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Gather rows ``column[index]`` for any index shape; works directly on memory-mapped columns.

    The gather is a NumPy fancy index over the rows viewed as bytes: one ``memcpy`` per row, single
    threaded, so it neither competes for OpenMP threads with the model nor collapses when the cores
    are shared (``torch.index_select`` on uint8 images was 3-30x slower here under load).

    Example:
        >>> index_rows(torch.arange(10).view(5, 2), torch.tensor([[4, 0]])).tolist()
        [[[8, 9], [0, 1]]]
    """
    rows = column.as_subclass(torch.Tensor).reshape(column.shape[0], -1)
    raw = rows if rows.dtype == torch.uint8 else rows.view(torch.uint8)
    out = torch.from_numpy(raw.numpy()[index.reshape(-1).numpy()])
    if column.dtype != torch.uint8:
        out = out.view(column.dtype)
    return out.view(*index.shape, *column.shape[1:])


class FrameStorage(LazyMemmapStorage):
    """``LazyMemmapStorage`` whose ``get`` with a 1-D index tensor gathers rows with :func:`index_rows`.

    Everything else (lazy memmap init under ``scratch_dir``, ``set``, checkpointing) is torchrl's.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = FrameStorage(4)
        >>> s.set(torch.arange(4), TensorDict({"x": torch.arange(4.0)}, [4]))
        >>> s.get(torch.tensor([3, 1]))["x"].tolist()
        [3.0, 1.0]
    """

    def get(self, index: Any) -> Any:
        if (
            isinstance(index, torch.Tensor)
            and index.ndim == 1
            and not index.dtype == torch.bool
            and self.initialized
            and is_tensor_collection(self._storage)
            and len(self) == self.max_size
        ):
            return self._storage.apply(lambda x: index_rows(x, index), batch_size=[index.numel()])
        return super().get(index)


@dataclass
class FrameStore:
    """A dataset written into a :class:`FrameStorage`, with its episode index and fingerprint.

    Attributes:
        storage: the filled torchrl storage (frame-table columns, see :mod:`stemvla.data.frames`).
        instructions: instruction string per task id.
        episode_offsets / episode_lengths / episode_tasks: int64 ``[E]``.
        episode_sources: where each episode came from (``"file.hdf5:data/demo_3"``).
        fingerprint: content hash of the frames (actions, states, episode layout, end frames).
        root: the scratch directory (memmap files, ``store.json``, default place of ``stats.json``).
    """

    storage: FrameStorage
    instructions: list[str]
    episode_offsets: torch.Tensor
    episode_lengths: torch.Tensor
    episode_tasks: torch.Tensor
    episode_sources: list[str]
    fingerprint: str
    root: Path
    _columns: TensorDictBase | None = field(default=None, repr=False)

    @property
    def num_frames(self) -> int:
        return len(self.storage)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_offsets)

    @property
    def columns(self) -> TensorDictBase:
        """All frames as a ``[N]`` TensorDict of memory-mapped columns (no copy)."""
        if self._columns is None:
            self._columns = self.storage.get(slice(None))
        return self._columns

    def column(self, key: Any) -> torch.Tensor:
        if key not in self.columns.keys(include_nested=True, leaves_only=True):
            raise data_error(self.root, key, "column not in the frame store")
        return self.columns.get(key)

    def has(self, key: Any) -> bool:
        return key in self.columns.keys(include_nested=True, leaves_only=True)

    def frame_indices(self, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """Global frame indices of the given episodes (all when ``None``)."""
        return frame_indices(self.episode_offsets, self.episode_lengths, episodes)


def build_frame_store(
    source: Any,
    scratch_dir: str | Path | None = None,
    *,
    flip: bool | None = None,
) -> FrameStore:
    """Write ``source`` into a :class:`FrameStorage` under ``scratch_dir`` (a temp dir when ``None``).

    ``source`` is a :class:`LiberoHDF5Dataset`, a path (file or directory of LIBERO HDF5), a
    :class:`FrameTable`, a :class:`~stemvla.data.lerobot.LeRobotV3Dataset` or a torchrl
    ``LeRobotExperienceReplay`` (see :mod:`stemvla.data.lerobot`).
    Files under ``<scratch_dir>/frames`` are overwritten.
    """
    num_frames, episodes, label = _episode_stream(source, flip=flip)
    temp = scratch_dir is None
    root = Path(tempfile.mkdtemp(prefix="stemvla-frames-")) if temp else Path(scratch_dir)
    if temp:
        atexit.register(shutil.rmtree, root, True)
    root.mkdir(parents=True, exist_ok=True)
    storage = FrameStorage(num_frames, scratch_dir=root / "frames", existsok=True, auto_cleanup=False)
    tasks = TaskIndex()
    offsets, lengths, task_ids, sources = [], [], [], []
    digest = hashlib.blake2b(digest_size=16)
    cursor, columns = 0, None
    for episode_id, episode in enumerate(episodes):
        frames = with_bookkeeping(episode, episode_id, tasks.id(episode.instruction))
        names = sorted(str(k) for k in frames.keys(include_nested=True, leaves_only=True))
        if columns is None:
            columns = names
        elif names != columns:
            raise data_error(
                episode.source, "frames", f"columns {names} differ from the first episode's {columns}"
            )
        n = len(episode)
        if cursor + n > num_frames:
            raise data_error(label, "frames", f"more frames than the {num_frames} announced")
        storage.set(torch.arange(cursor, cursor + n), frames)
        _update_digest(digest, frames, episode.instruction)
        offsets.append(cursor)
        lengths.append(n)
        task_ids.append(int(frames.get(keys.TASK_ID)[0]))
        sources.append(episode.source)
        cursor += n
    if not offsets:
        raise data_error(label, "episodes", "no episodes (empty dataset)")
    if cursor != num_frames:
        raise data_error(label, "frames", f"expected {num_frames} frames, got {cursor}")
    store = FrameStore(
        storage=storage,
        instructions=tasks.instructions,
        episode_offsets=torch.tensor(offsets, dtype=torch.int64),
        episode_lengths=torch.tensor(lengths, dtype=torch.int64),
        episode_tasks=torch.tensor(task_ids, dtype=torch.int64),
        episode_sources=sources,
        fingerprint=digest.hexdigest(),
        root=root,
    )
    _write_json(root / "store.json", _store_metadata(store))
    return store


def _episode_stream(source: Any, *, flip: bool | None) -> tuple[int, Iterator[Episode], str]:
    if isinstance(source, str | Path):
        source = LiberoHDF5Dataset(source, flip=flip)
    if isinstance(source, LiberoHDF5Dataset):
        label = str(source.files[0].parent if len(source.files) > 1 else source.files[0])
        return source.num_frames, source.iter_episodes(), label
    from stemvla.data.lerobot import LeRobotV3Dataset, frame_table_from_lerobot

    if isinstance(source, LeRobotV3Dataset):  # streamed: one decoded episode in memory at a time
        return source.num_frames, source.iter_episodes(), str(source.root)
    if isinstance(source, FrameTable):
        return source.num_frames, source.iter_episodes(), "<frame table>"
    if hasattr(source, "storage") or is_tensor_collection(source):
        table = frame_table_from_lerobot(source)
        return table.num_frames, table.iter_episodes(), "<lerobot>"
    if isinstance(source, Iterable):
        episodes = list(source)
        return sum(len(e) for e in episodes), iter(episodes), "<episodes>"
    raise TypeError(f"build_frame_store: unsupported source {type(source).__name__}")


def _update_digest(digest: Any, frames: TensorDictBase, instruction: str) -> None:
    digest.update(instruction.encode())
    digest.update(str(int(frames.batch_size[0])).encode())
    for key in (keys.ACTION, keys.STATE):
        digest.update(frames.get(key).contiguous().numpy().tobytes())
    for key in (keys.IMAGE, keys.WRIST_IMAGE):
        if key in frames.keys(include_nested=True):
            img = frames.get(key)
            digest.update(img[0].contiguous().numpy().tobytes())
            digest.update(img[-1].contiguous().numpy().tobytes())


def _store_metadata(store: FrameStore) -> dict:
    return {
        "fingerprint": store.fingerprint,
        "num_frames": store.num_frames,
        "instructions": store.instructions,
        "episode_offsets": store.episode_offsets.tolist(),
        "episode_lengths": store.episode_lengths.tolist(),
        "episode_tasks": store.episode_tasks.tolist(),
        "episode_sources": store.episode_sources,
    }


def _write_json(path: Path, payload: dict) -> None:
    """Write JSON atomically (see ``atomic_write_text``)."""
    atomic_write_text(path, json.dumps(payload, indent=1))
