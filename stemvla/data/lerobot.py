"""LeRobot datasets: the v3 on-disk layout with MP4 video columns, and torchrl's ``LeRobotExperienceReplay``.

:class:`LeRobotV3Dataset` reads a LeRobot v3 dataset directory (the released LIBERO datasets, e.g.
downloaded with ``huggingface-cli download --repo-type dataset``) episode by episode:
``meta/info.json`` (fps, features, path templates), ``meta/episodes/*/*.parquet`` (per episode: length,
data file, and per video column its file and ``from_timestamp``/``to_timestamp``),
``meta/tasks.parquet``, ``data/chunk-*/file-*.parquet`` (state, action, indices) and
``videos/<column>/chunk-*/file-*.mp4`` (several episodes back to back per file). Frames are decoded
with imageio's ffmpeg (a dependency already); parquet is read with pyarrow (the ``lerobot`` extra).
:func:`~stemvla.data.store.build_frame_store` streams it one episode at a time.

:data:`LEROBOT_KEY_MAP` renames LeRobot columns to StemVLA keys (``observation.images.image`` ->
``keys.IMAGE``, ``observation.images.wrist_image`` -> ``keys.WRIST_IMAGE``, ``observation.state`` ->
``keys.STATE``, ``action``, ``task`` -> ``keys.INSTRUCTION``, ``episode_index`` -> ``keys.EPISODE``,
``frame_index`` -> ``keys.FRAME_INDEX``); the config value ``data.lerobot_key_map`` changes entries
(:func:`parse_key_map`). Images are taken as stored (the LeRobot LIBERO datasets are already
upright); HWC frames are transposed to CHW and float frames in ``[0, 1]`` become uint8.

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
    >>> parse_key_map("observation.images.agentview=observation/image")["observation.images.agentview"]
    ('observation', 'image')
    >>> # LeRobotV3Dataset("~/data/libero_10", key_map=parse_key_map(cfg.data.lerobot_key_map))
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data.datasets import LeRobotExperienceReplay

from stemvla import keys
from stemvla.data.errors import data_error
from stemvla.data.frames import Episode, FrameTable

__all__ = [
    "LEROBOT_KEY_MAP",
    "LeRobotV3Dataset",
    "frame_table_from_lerobot",
    "is_lerobot_v3",
    "lerobot_from_columns",
    "load_lerobot",
    "parse_key_map",
]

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
    repo_id: str,
    *,
    root: str | Path | None = None,
    download: bool = False,
    key_map: dict[str, Any] | None = None,
    **kwargs: Any,
) -> LeRobotExperienceReplay:
    """Open a LeRobot hub dataset through torchrl (its memmap cache) with ``key_map`` (default
    :data:`LEROBOT_KEY_MAP`); ``download=True`` fetches it. Video columns need torchcodec there: a
    local v3 directory reads with :class:`LeRobotV3Dataset` instead."""
    return LeRobotExperienceReplay(
        repo_id, root=root, download=download, key_map=key_map or LEROBOT_KEY_MAP, **kwargs
    )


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


# ------------------------------------------------------------------------------------------------ v3 files
def parse_key_map(text: str = "", base: dict[str, Any] | None = None) -> dict[str, Any]:
    """``base`` (default :data:`LEROBOT_KEY_MAP`) with ``"column=key,column=key"`` entries changed; a
    key is written ``/``-nested (``observation/image``). A key mapped from a new column drops the
    column that mapped to it before.

    Example:
        >>> m = parse_key_map("observation.images.agentview=observation/image")
        >>> "observation.images.image" in m, m["observation.images.agentview"]
        (False, ('observation', 'image'))
    """
    out = dict(LEROBOT_KEY_MAP if base is None else base)
    for item in filter(None, (part.strip() for part in text.split(","))):
        column, sep, key = item.partition("=")
        if not sep or not column.strip() or not key.strip():
            raise data_error(
                "data.lerobot_key_map",
                item,
                "expected 'column=key' entries (key '/'-nested), comma-separated",
            )
        parts = tuple(p for p in key.strip().split("/") if p)
        target = parts[0] if len(parts) == 1 else parts
        out = {c: k for c, k in out.items() if k != target}
        out[column.strip()] = target
    return out


def is_lerobot_v3(root: str | Path) -> bool:
    """Whether ``root`` is a LeRobot v3 dataset directory (``meta/info.json`` of codebase version 3)."""
    info = Path(root).expanduser() / "meta" / "info.json"
    if not info.is_file():
        return False
    try:
        version = str(json.loads(info.read_text()).get("codebase_version", ""))
    except ValueError:
        return False
    return version.lstrip("v").startswith("3")


def _read_parquet(path: Path, columns: list[str] | None = None) -> Any:
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ImportError(
            "reading LeRobot parquet files needs pyarrow: pip install 'stemvla[lerobot]'"
        ) from exc
    try:
        return pq.read_table(path, columns=columns)
    except (OSError, ValueError) as exc:  # pyarrow.ArrowInvalid is a ValueError
        raise data_error(path, "parquet", f"cannot read: {' '.join(str(exc).split())[:200]}") from exc


def _column_array(table: Any, column: str) -> np.ndarray:
    """A numeric (list) parquet column as ``[rows, ...]`` numpy."""
    import pyarrow as pa

    values = table.column(column).combine_chunks()
    if (
        pa.types.is_list(values.type)
        or pa.types.is_large_list(values.type)
        or pa.types.is_fixed_size_list(values.type)
    ):
        flat = values.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(values), -1)
    return values.to_numpy(zero_copy_only=False)


class LeRobotV3Dataset:
    """A LeRobot v3 dataset directory, decoded episode by episode (MP4 video columns included).

    The key map (:data:`LEROBOT_KEY_MAP`, :func:`parse_key_map`) says which columns become
    ``keys.IMAGE``, ``keys.STATE``, ``keys.ACTION`` (required), ``keys.WRIST_IMAGE`` (used when the
    dataset has it) and ``keys.INSTRUCTION`` (a ``task`` column, else ``task_index`` joined with
    ``meta/tasks.parquet``). A missing column raises one line naming the column and the file.

    torchrl 0.15's ``LeRobotExperienceReplay`` reads v3 too, but only as a hub snapshot
    (``snapshot_download`` of a repo id, not a local directory), through ``datasets``, and decodes
    video with ``torchcodec``, which needs FFmpeg's shared libraries installed on the system; this
    reader needs pyarrow and the ffmpeg binary that ``imageio-ffmpeg`` ships, and streams episodes
    instead of holding every frame.

    Example:
        >>> ds = LeRobotV3Dataset("~/data/libero_10_v3")  # doctest: +SKIP
        >>> ds.num_episodes, next(ds.iter_episodes()).frames[keys.IMAGE].shape  # doctest: +SKIP
        (379, torch.Size([263, 3, 256, 256]))
    """

    def __init__(self, root: str | Path, *, key_map: dict[str, Any] | None = None) -> None:
        self.root = Path(root).expanduser()
        self.key_map = dict(LEROBOT_KEY_MAP if key_map is None else key_map)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise data_error(self.root, "meta/info.json", "missing: not a LeRobot dataset directory")
        try:
            self.info = json.loads(info_path.read_text())
        except ValueError as exc:
            raise data_error(info_path, "info", f"not JSON: {exc}") from exc
        version = str(self.info.get("codebase_version", "?"))
        if not version.lstrip("v").startswith("3"):
            raise data_error(info_path, "codebase_version", f"expected a v3 dataset, got {version!r}")
        for field in ("fps", "features", "data_path"):
            if field not in self.info:
                raise data_error(info_path, field, "missing entry")
        self.fps = float(self.info["fps"])
        features = self.info["features"]
        self.columns: dict[Any, str] = {}  # our key -> dataset column
        for key in (keys.IMAGE, keys.STATE, keys.ACTION, keys.WRIST_IMAGE):
            column = self._column_for(key)
            if column is not None and column in features:
                self.columns[key] = column
            elif key != keys.WRIST_IMAGE:
                raise data_error(
                    info_path,
                    column or "<none>",
                    f"missing column (key_map -> {_key_text(key)}); the dataset has {sorted(features)}",
                )
        self.video_columns = {k: c for k, c in self.columns.items() if features[c].get("dtype") == "video"}
        if self.video_columns and "video_path" not in self.info:
            raise data_error(info_path, "video_path", "missing entry (the dataset has video columns)")
        self.episodes = self._read_episodes()
        self.tasks = self._read_tasks()

    def _column_for(self, key: Any) -> str | None:
        return next((c for c, k in self.key_map.items() if k == key), None)

    def _read_episodes(self) -> list[dict[str, Any]]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise data_error(self.root / "meta" / "episodes", "episodes", "no chunk-*/file-*.parquet files")
        rows: list[dict[str, Any]] = []
        for path in files:
            table = _read_parquet(path)
            needed = ["episode_index", "length", "data/chunk_index", "data/file_index"]
            for column in self.video_columns.values():
                needed += [f"videos/{column}/{f}" for f in ("chunk_index", "file_index", "from_timestamp")]
            for name in needed:
                if name not in table.column_names:
                    raise data_error(path, name, f"missing column (have {table.column_names})")
            rows += table.select(needed).to_pylist()
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def _read_tasks(self) -> dict[int, str]:
        path = self.root / "meta" / "tasks.parquet"
        if not path.is_file():
            return {}
        out = {}
        for row in _read_parquet(path).to_pylist():
            text = row.get("task", row.get("__index_level_0__"))  # pandas writes the index as a column
            if "task_index" in row and isinstance(text, str):
                out[int(row["task_index"])] = text
        return out

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return sum(int(r["length"]) for r in self.episodes)

    @property
    def instructions(self) -> list[str]:
        return [self.tasks[i] for i in sorted(self.tasks)]

    def _path(self, template_key: str, row: dict[str, Any], prefix: str, **fmt: Any) -> Path:
        template = self.info[template_key]
        return self.root / template.format(
            chunk_index=int(row[f"{prefix}/chunk_index"]), file_index=int(row[f"{prefix}/file_index"]), **fmt
        )

    def iter_episodes(self) -> Iterator[Episode]:
        """Yield episodes in ``episode_index`` order, frames in ``frame_index`` order."""
        tables: dict[Path, Any] = {}
        videos = _VideoFrames()
        try:
            for row in self.episodes:
                data_path = self._path("data_path", row, "data")
                if data_path not in tables:
                    tables.clear()  # one data file in memory at a time; episodes come in file order
                    tables[data_path] = self._read_data(data_path)
                yield self._episode(row, data_path, tables[data_path], videos)
        finally:
            videos.close()

    def _read_data(self, path: Path) -> Any:
        if not path.is_file():
            raise data_error(path, "data", "missing data file")
        table = _read_parquet(path)
        wanted = [c for k, c in self.columns.items() if k not in self.video_columns]
        wanted += ["episode_index"]
        for column in wanted:
            if column not in table.column_names:
                raise data_error(path, column, f"missing column (have {table.column_names})")
        return table

    def _episode(self, row: dict[str, Any], data_path: Path, table: Any, videos: _VideoFrames) -> Episode:
        index = int(row["episode_index"])
        length = int(row["length"])
        rows = np.flatnonzero(_column_array(table, "episode_index") == index)
        if "frame_index" in table.column_names:
            rows = rows[np.argsort(_column_array(table, "frame_index")[rows], kind="stable")]
        if len(rows) != length:
            raise data_error(
                data_path, "episode_index", f"episode {index} has {len(rows)} rows, meta says {length}"
            )
        part = table.take(rows)
        columns: dict[Any, torch.Tensor] = {}
        for key, column in self.columns.items():
            if key in self.video_columns:
                path = self._path("video_path", row, f"videos/{column}", video_key=column)
                start = round(float(row[f"videos/{column}/from_timestamp"]) * self.fps)
                frames = videos.read(path, start, length, column)
                columns[key] = _as_chw_uint8(torch.from_numpy(frames), str(path), column)
            elif key in (keys.IMAGE, keys.WRIST_IMAGE):
                columns[key] = _as_chw_uint8(_decode_images(part, column, data_path), str(data_path), column)
            else:
                columns[key] = torch.from_numpy(_column_array(part, column).astype(np.float32))
        return Episode(
            TensorDict(columns, batch_size=[length]),
            self._instruction(part, data_path, index),
            f"{self.root}:episode_{index}",
        )

    def _instruction(self, part: Any, data_path: Path, index: int) -> str:
        column = self._column_for(keys.INSTRUCTION) or "task"
        if column in part.column_names:
            return str(part.column(column)[0].as_py())
        if "task_index" not in part.column_names:
            raise data_error(data_path, column, "missing column (and no task_index to look it up)")
        task = int(part.column("task_index")[0].as_py())
        if task not in self.tasks:
            raise data_error(
                self.root / "meta" / "tasks.parquet", "task_index", f"no task {task} (episode {index})"
            )
        return self.tasks[task]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.root}, episodes={self.num_episodes}, frames={self.num_frames})"


def _decode_images(part: Any, column: str, path: Path) -> torch.Tensor:
    """An ``image``-dtype column (PNG/JPEG bytes per row, LeRobot's ``{"bytes", "path"}`` struct)."""
    import imageio.v3 as iio

    frames = []
    for value in part.column(column).to_pylist():
        data = value.get("bytes") if isinstance(value, dict) else value
        if not data:
            raise data_error(path, column, "an image cell without bytes")
        frames.append(iio.imread(data))
    return torch.from_numpy(np.stack(frames))


class _VideoFrames:
    """Frames ``[start, start + n)`` of MP4 files, one open ffmpeg reader per file: episodes follow each
    other inside a file, so reading them in order decodes each file once."""

    def __init__(self) -> None:
        self._readers: dict[Path, Any] = {}

    def read(self, path: Path, start: int, n: int, column: str) -> np.ndarray:
        import imageio.v2 as imageio

        if path not in self._readers:
            if not path.is_file():
                raise data_error(path, column, "missing video file")
            self.close()  # the previous file is done with
            self._readers[path] = imageio.get_reader(path, format="FFMPEG")
        reader = self._readers[path]
        try:
            return np.stack([reader.get_data(i) for i in range(start, start + n)])
        except (IndexError, RuntimeError, StopIteration) as exc:  # past the end, by metadata or by decoding
            raise data_error(
                path, column, f"frames {start}..{start + n - 1} asked, the video ends before"
            ) from exc

    def close(self) -> None:
        for reader in self._readers.values():
            reader.close()
        self._readers.clear()


def _key_text(key: Any) -> str:
    return "/".join(key) if isinstance(key, tuple) else str(key)
