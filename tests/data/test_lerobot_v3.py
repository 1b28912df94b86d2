"""LeRobot v3 datasets on disk: parquet + MP4 video columns, made here with pyarrow and imageio."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from stemvla import keys
from stemvla.data.errors import StemVLADataError
from stemvla.data.lerobot import LeRobotV3Dataset, is_lerobot_v3, parse_key_map
from stemvla.data.store import build_frame_store

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

FPS, SIZE = 10, 32
LENGTHS = [4, 3, 5]  # episodes 0 and 1 share video file-000, episode 2 is in file-001
TASKS = ["put the bowl on the plate", "open the drawer"]
EPISODE_TASK = [0, 1, 0]
VIDEO_FILE = [0, 0, 1]
IMAGE, WRIST = "observation.images.image", "observation.images.wrist_image"


def level(g: int) -> int:
    """The grey level of global frame ``g`` (solid frames survive H.264 within a few levels)."""
    return 16 + 12 * g


def write_v3(root: Path, image: str = IMAGE, drop_data_column: str | None = None) -> Path:
    """A 3-episode LeRobot v3 dataset: meta/info.json, meta/tasks.parquet, meta/episodes, data, videos."""
    import imageio.v2 as imageio

    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    features = {
        image: {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channel"]},
        WRIST: {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": [8]},
        "action": {"dtype": "float32", "shape": [7]},
        **{
            name: {"dtype": "int64", "shape": [1]}
            for name in ("episode_index", "frame_index", "index", "task_index")
        },
        "timestamp": {"dtype": "float32", "shape": [1]},
    }
    info = {
        "codebase_version": "v3.0",
        "fps": FPS,
        "features": features,
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(
        pa.table({"task_index": [0, 1], "__index_level_0__": TASKS}), root / "meta" / "tasks.parquet"
    )
    starts = np.cumsum([0, *LENGTHS])
    episodes: dict[str, list] = {
        "episode_index": [],
        "length": [],
        "data/chunk_index": [],
        "data/file_index": [],
    }
    for name in (image, WRIST):
        for field in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            episodes[f"videos/{name}/{field}"] = []
    for name, invert in ((image, False), (WRIST, True)):
        for file in sorted(set(VIDEO_FILE)):
            path = root / "videos" / name / "chunk-000" / f"file-{file:03d}.mp4"
            path.parent.mkdir(parents=True, exist_ok=True)
            eps = [e for e in range(len(LENGTHS)) if VIDEO_FILE[e] == file]
            frames = [
                np.full((SIZE, SIZE, 3), 255 - level(g) if invert else level(g), np.uint8)
                for e in eps
                for g in range(starts[e], starts[e + 1])
            ]
            imageio.mimwrite(path, frames, fps=FPS, macro_block_size=1)
    for e, n in enumerate(LENGTHS):
        episodes["episode_index"].append(e)
        episodes["length"].append(n)
        episodes["data/chunk_index"].append(0)
        episodes["data/file_index"].append(0)
        before = sum(LENGTHS[i] for i in range(e) if VIDEO_FILE[i] == VIDEO_FILE[e])
        for name in (image, WRIST):
            episodes[f"videos/{name}/chunk_index"].append(0)
            episodes[f"videos/{name}/file_index"].append(VIDEO_FILE[e])
            episodes[f"videos/{name}/from_timestamp"].append(before / FPS)
            episodes[f"videos/{name}/to_timestamp"].append((before + n) / FPS)
    pq.write_table(pa.table(episodes), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    g = np.arange(sum(LENGTHS))
    episode = np.repeat(np.arange(len(LENGTHS)), LENGTHS)
    order = np.random.default_rng(0).permutation(len(g))  # rows need not be stored in order
    data = {
        "observation.state": pa.array([[float(v)] * 8 for v in g[order]], pa.list_(pa.float32())),
        "action": pa.array([[float(v)] * 7 for v in g[order]], pa.list_(pa.float32())),
        "episode_index": episode[order],
        "frame_index": (g - starts[episode])[order],
        "index": g[order],
        "task_index": np.array(EPISODE_TASK)[episode][order],
        "timestamp": ((g - starts[episode]) / FPS)[order].astype(np.float32),
    }
    if drop_data_column:
        del data[drop_data_column]
    pq.write_table(pa.table(data), root / "data" / "chunk-000" / "file-000.parquet")
    return root


def test_v3_episodes_decode_the_mp4_columns_in_episode_order(tmp_path: Path) -> None:
    ds = LeRobotV3Dataset(write_v3(tmp_path / "ds"))
    assert is_lerobot_v3(ds.root) and not is_lerobot_v3(tmp_path)
    assert (ds.num_episodes, ds.num_frames, ds.instructions) == (3, 12, TASKS)
    episodes = list(ds.iter_episodes())
    assert [len(e) for e in episodes] == LENGTHS
    assert [e.instruction for e in episodes] == [TASKS[t] for t in EPISODE_TASK]
    g = 0
    for e in episodes:
        image, wrist = e.frames[keys.IMAGE], e.frames[keys.WRIST_IMAGE]
        assert image.shape == (len(e), 3, SIZE, SIZE) and image.dtype == torch.uint8
        expected = torch.tensor([level(k) for k in range(g, g + len(e))], dtype=torch.float32)
        # each frame is its own (the from_timestamp of episodes sharing a file is honoured)
        assert (image.float().mean(dim=(1, 2, 3)) - expected).abs().max() < 4
        assert (wrist.float().mean(dim=(1, 2, 3)) - (255 - expected)).abs().max() < 4
        assert e.frames[keys.STATE][:, 0].tolist() == list(range(g, g + len(e)))  # frame_index order
        assert e.frames[keys.ACTION].shape == (len(e), 7)
        g += len(e)


def test_v3_dataset_builds_a_frame_store(tmp_path: Path) -> None:
    store = build_frame_store(LeRobotV3Dataset(write_v3(tmp_path / "ds")), tmp_path / "scratch")
    assert (store.num_frames, store.num_episodes, store.instructions) == (12, 3, TASKS)
    assert store.column(keys.ACTION)[:, 0].tolist() == [float(v) for v in range(12)]


def test_key_map_is_a_config_value_and_a_missing_column_names_the_file(tmp_path: Path) -> None:
    root = write_v3(tmp_path / "ds", image="observation.images.agentview")
    with pytest.raises(StemVLADataError) as err:
        LeRobotV3Dataset(root)
    message = str(err.value)
    assert message.startswith(f"{root / 'meta' / 'info.json'}: observation.images.image: missing column")
    assert "key_map -> observation/image" in message and "\n" not in message
    key_map = parse_key_map("observation.images.agentview=observation/image")
    assert "observation.images.image" not in key_map
    ds = LeRobotV3Dataset(root, key_map=key_map)
    assert next(ds.iter_episodes()).frames[keys.IMAGE].shape == (4, 3, SIZE, SIZE)
    with pytest.raises(StemVLADataError, match="expected 'column=key' entries"):
        parse_key_map("observation.images.agentview")


def test_a_column_missing_from_the_parquet_or_a_missing_video_is_one_line(tmp_path: Path) -> None:
    root = write_v3(tmp_path / "a", drop_data_column="action")
    with pytest.raises(StemVLADataError) as err:
        next(LeRobotV3Dataset(root).iter_episodes())
    assert str(err.value).startswith(
        f"{root / 'data' / 'chunk-000' / 'file-000.parquet'}: action: missing column"
    )
    root = write_v3(tmp_path / "b")
    video = root / "videos" / WRIST / "chunk-000" / "file-001.mp4"
    video.unlink()
    episodes = LeRobotV3Dataset(root).iter_episodes()
    next(episodes), next(episodes)  # file-000 holds episodes 0 and 1
    with pytest.raises(StemVLADataError, match=rf"^{video}: {WRIST}: missing video file$"):
        next(episodes)


def test_offline_bc_reads_a_v3_directory_with_the_configured_key_map(tmp_path: Path) -> None:
    from stemvla.configs.train import train_config
    from stemvla.training.bc_data import resolve_source

    root = write_v3(tmp_path / "ds", image="observation.images.agentview")
    overrides = {
        "data.source": f"lerobot:{root}",
        "data.lerobot_key_map": "observation.images.agentview=observation/image",
    }
    source = resolve_source(train_config("quick", **overrides), None, SIZE)
    assert isinstance(source, LeRobotV3Dataset)
    assert source.columns[keys.IMAGE] == "observation.images.agentview" and source.num_frames == 12
