"""Demonstrations for behaviour cloning: where they come from, and the replay buffers over them.

``data.source`` names the frames (``generated`` scripted demos, ``synthetic``, ``lerobot:<path>``
or LIBERO HDF5 files); :func:`prepare_data` splits them into train / validation episodes, sets the
policy's normalizers from the training episodes and caches the frozen frame features;
:func:`make_bc_buffers` builds the buffers the training loop samples.

Example:
    >>> from stemvla.configs.train import train_config
    >>> table = synthetic_source(train_config("quick"), image_size=16, num_episodes=2, length=5)
    >>> table.num_episodes
    2
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from stemvla import keys
from stemvla.configs.train import ConfigError, TrainConfig
from stemvla.data.augment import RandomShift
from stemvla.data.feature_cache import FeatureCache
from stemvla.data.replay_buffer import make_replay_buffer, make_train_val_buffers
from stemvla.data.stats import DatasetStats, load_or_compute_stats
from stemvla.training.distributed import DistInfo, barrier
from stemvla.training.errors import RunError
from stemvla.training.features import feature_kwargs, frame_features
from stemvla.training.policy_loading import make_normalizers


def demo_dir(cfg: TrainConfig, image_size: int) -> Path:
    """Where the generated demos of this config live (one directory per suite / count / image size).

    Example:
        >>> from stemvla.configs.train import train_config
        >>> demo_dir(train_config("default"), 128).name
        'libero_object-n50-128px-lowpoly-noise0.2'
    """
    d = cfg.data
    suffix = "" if d.render_mode == "default" else f"-{d.render_mode}"
    suffix += f"-noise{d.action_noise:g}" if d.action_noise > 0 else ""
    suffix += f"-drop{d.drop_height:g}" if d.drop_height > 0 else ""
    return Path(d.cache_dir).expanduser() / "demos" / f"{d.suite}-n{d.num_demos}-{image_size}px{suffix}"


def short_demo_files(files: list[Path], num_demos: int) -> list[Path]:
    """The files that are missing or hold fewer than ``num_demos`` demos (a copied or older file is
    extended by the generator, not trained on as if it were complete).

    Example:
        >>> short_demo_files([Path("/nonexistent_demo.hdf5")], 20)
        [PosixPath('/nonexistent_demo.hdf5')]
    """
    from stemvla.data.hdf5_writer import count_demos

    return [f for f in files if (count_demos(f) or 0) < num_demos]


def generate_demos(cfg: TrainConfig, image_size: int, *, progress: bool = True) -> list[Path]:
    """Run ``stemvla.recipes.generate_demos`` (it skips finished tasks: a second run reuses the cache)."""
    from stemvla.envs.libero import task_names

    out = demo_dir(cfg, image_size)
    names = task_names(cfg.data.suite)
    files = [out / f"{names[t]}_demo.hdf5" for t in cfg.data.tasks]
    if not short_demo_files(files, cfg.data.num_demos):
        return files
    cmd = [
        sys.executable, "-m", "stemvla.recipes.generate_demos", "--suite", cfg.data.suite,
        "--tasks", *map(str, cfg.data.tasks), "--num-demos", str(cfg.data.num_demos),
        "--out", str(out), "--image-size", str(image_size), "--render-mode", cfg.data.render_mode,
        "--action-noise", str(cfg.data.action_noise), "--drop-height", str(cfg.data.drop_height),
    ]  # fmt: skip
    if not progress:
        cmd.append("--no-progress")
    print(f"[stemvla] generating demos: {' '.join(cmd[1:])}", flush=True)
    done = subprocess.run(cmd, check=False)
    return check_generated(files, cfg.data.num_demos, done.returncode)


def check_generated(files: list[Path], num_demos: int, returncode: int) -> list[Path]:
    """The demo files after a generator run: a failed run or a task without any demo is a
    :class:`RunError`; a task the expert solved fewer than ``num_demos`` times within its attempts
    (``generate_demos --max-attempts``) is trained on as it is, with one warning line naming it.

    Example:
        >>> check_generated([Path("/nonexistent_demo.hdf5")], 20, 0)
        Traceback (most recent call last):
        ...
        stemvla.training.errors.RunError: demo generation wrote no demos for ['/nonexistent_demo.hdf5']
    """
    from stemvla.data.hdf5_writer import count_demos

    if returncode != 0:
        raise RunError(f"demo generation failed (exit {returncode}); see its output above")
    empty = [str(f) for f in files if not count_demos(f)]
    if empty:
        raise RunError(f"demo generation wrote no demos for {empty}")
    for f in short_demo_files(files, num_demos):
        print(
            f"[stemvla] {f.name}: {count_demos(f)} of {num_demos} demos (the expert's attempts ran out); "
            "training on them",
            flush=True,
        )
    return files


def synthetic_source(cfg: TrainConfig, image_size: int, num_episodes: int = 10, length: int = 12) -> Any:
    """A small learnable frame table (no simulator): tests, DDP checks, benchmarks."""
    from stemvla.data.frames import Episode, FrameTable

    g = torch.Generator().manual_seed(cfg.seed)
    episodes = []
    for e in range(num_episodes):
        image = torch.randint(0, 256, (length, 3, image_size, image_size), generator=g, dtype=torch.uint8)
        level = image.float().mean(dim=(1, 2, 3)) / 127.5 - 1.0
        action = level[:, None] * torch.linspace(-1, 1, 7)[None, :]
        action[:, -1] = torch.where(level > 0, 1.0, -1.0)
        frames = TensorDict(
            {
                keys.IMAGE: image,
                keys.WRIST_IMAGE: image.flip(-1),
                keys.STATE: torch.randn(length, 8, generator=g),
                keys.ACTION: action,
            },
            [length],
        )
        episodes.append(Episode(frames, f"synthetic task {e % 2}", f"synthetic:{e}"))
    return FrameTable.from_episodes(episodes)


def resolve_source(cfg: TrainConfig, info: DistInfo | None, image_size: int) -> Any:
    """``data.source`` -> something :func:`~stemvla.data.store.build_frame_store` reads (one-line errors).

    ``info`` may be ``None`` for every source but ``generated`` (rank 0 generates, the others wait).
    """
    source = cfg.data.source
    if source == "generated":
        if info.is_main:
            generate_demos(cfg, image_size, progress=cfg.log.progress)
        barrier(info)
        from stemvla.data.libero_hdf5 import LiberoHDF5Dataset
        from stemvla.envs.libero import task_names

        names = task_names(cfg.data.suite)
        return LiberoHDF5Dataset(
            [demo_dir(cfg, image_size) / f"{names[t]}_demo.hdf5" for t in cfg.data.tasks]
        )
    if source == "synthetic":
        return synthetic_source(cfg, image_size)
    if source.startswith("lerobot:"):
        return _lerobot_source(cfg, source)
    path = Path(source).expanduser()
    if not path.exists():
        raise RunError(
            f"data.source: {path} does not exist (give a file or directory of LIBERO HDF5 files, "
            f"'generated', 'synthetic' or 'lerobot:<path>')"
        )
    return path


def _lerobot_source(cfg: TrainConfig, source: str) -> Any:
    from stemvla.data.lerobot import LeRobotV3Dataset, is_lerobot_v3, load_lerobot, parse_key_map

    target = source.removeprefix("lerobot:")
    path = Path(target).expanduser()
    if target.startswith(("/", ".", "~")) and not path.exists():
        raise RunError(
            f"data.source={source!r}: {path} does not exist (a LeRobot v3 dataset directory or a "
            f"torchrl LeRobot memmap dataset)"
        )
    key_map = parse_key_map(cfg.data.lerobot_key_map)
    if is_lerobot_v3(path):  # the released layout: parquet + MP4, decoded here
        return LeRobotV3Dataset(path, key_map=key_map)
    try:
        if path.exists():  # <root>/<repo_id with '/' -> '_'>, torchrl's LeRobot cache layout
            return load_lerobot(path.name, root=path.parent, key_map=key_map)
        return load_lerobot(target, key_map=key_map)  # a repo id already in torchrl's cache (no download)
    except Exception as exc:  # torchrl raises many types for a bad dataset
        first = " ".join(str(exc).split())[:300]
        raise RunError(f"data.source={source!r}: cannot open the LeRobot dataset: {first}") from exc


@dataclasses.dataclass
class BCData:
    """The frames of a run: the store with its episode split, the training statistics, the features."""

    split: Any
    stats: DatasetStats
    features: FeatureCache | None

    @property
    def store(self) -> Any:
        return self.split.store

    @property
    def num_train_frames(self) -> int:
        return int(self.store.frame_indices(self.split.split.train).numel())

    def provenance(self) -> dict[str, Any]:
        """What was trained on: runs with the same fingerprint saw the same frames."""
        return {
            "fingerprint": self.store.fingerprint,
            "episodes": self.store.num_episodes,
            "train_episodes": len(self.split.split.train),
            "train_frames": self.num_train_frames,
        }


def buffer_sizes(cfg: TrainConfig, policy: nn.Module) -> dict[str, int]:
    """``batch_size``, ``history`` and ``chunk`` of the run's replay buffers."""
    return dict(
        batch_size=cfg.optim.batch_size, history=policy.config.history_len, chunk=policy.config.chunk_size
    )


def prepare_data(cfg: TrainConfig, policy: nn.Module, source: Any, info: DistInfo) -> BCData:
    """Split ``source`` into episodes, set ``policy``'s normalizers from the training episodes'
    statistics and cache the frozen frame features (rank 0 writes the cache, the others read it)."""
    split = make_train_val_buffers(
        source, val_fraction=cfg.data.val_fraction, seed=cfg.seed, **buffer_sizes(cfg, policy)
    )
    store = split.store
    stats = load_or_compute_stats(
        store, store.root / f"stats-rank{info.rank}.json", episodes=split.split.train
    )
    policy.set_normalizers(*make_normalizers(stats, action_mode=cfg.data.action_norm))
    features = None
    if info.is_main:
        features = frame_features(cfg, policy, store, progress=cfg.log.progress)
    barrier(info)
    if not info.is_main:
        features = frame_features(cfg, policy, store, progress=False)
    return BCData(split, stats, features)


def make_validation_buffer(
    cfg: TrainConfig, store: Any, episodes: Any, *, features: FeatureCache | None, **buffers_kwargs: Any
) -> Any:
    """The validation episodes' buffer: drawn without replacement from a fixed seed (``cfg.seed + 7``),
    so the recipe's validation loss and ``bench/action_error.py`` see the same batches of a run.

    ``buffers_kwargs`` are ``batch_size``, ``history`` and ``chunk``, as for ``make_replay_buffer``.
    """
    return make_replay_buffer(
        store,
        episodes=episodes,
        seed=cfg.seed + 7,
        replacement=False,
        **buffers_kwargs,
        **feature_kwargs(features),
    )


@dataclasses.dataclass
class BCBuffers:
    """The training buffer, the validation buffer (``None`` without validation episodes) and every
    random stream they draw from besides the global ones (saved with each checkpoint)."""

    train: Any
    val: Any
    streams: dict[str, Any]


def make_bc_buffers(cfg: TrainConfig, data: BCData, policy: nn.Module, info: DistInfo) -> BCBuffers:
    """The replay buffers of this rank: its own sampling and augmentation seeds, a shared validation set."""
    sizes = buffer_sizes(cfg, policy)
    seed = cfg.seed * 1000 + info.rank
    augment = RandomShift(cfg.data.image_shift, seed=seed) if cfg.data.image_shift > 0 else None
    train = make_replay_buffer(
        data.store,
        episodes=data.split.split.train,
        seed=seed,
        augment=augment,
        **sizes,
        **feature_kwargs(data.features),
    )
    val_episodes = data.split.split.val
    val = (
        make_validation_buffer(cfg, data.store, val_episodes, features=data.features, **sizes)
        if len(val_episodes)
        else None
    )
    streams: dict[str, Any] = {"sampler": train.sampler.generator}
    if augment is not None:
        streams["augment"] = augment.generator
    if val is not None:
        streams["val_sampler"] = val.sampler
    return BCBuffers(train, val, streams)


def count_steps(cfg: TrainConfig, num_train_frames: int, world_size: int) -> tuple[int, int]:
    """``(steps_per_epoch, total_steps)``: ``optim.max_steps`` when set, else ``optim.epochs`` epochs.

    Example:
        >>> from stemvla.configs.train import train_config
        >>> count_steps(train_config("quick", **{"optim.max_steps": "0", "optim.epochs": "2",
        ...                                      "optim.batch_size": "4"}), 10, world_size=1)
        (3, 6)
    """
    steps_per_epoch = max(1, math.ceil(num_train_frames / (cfg.optim.batch_size * world_size)))
    total_steps = cfg.optim.max_steps if cfg.optim.max_steps > 0 else int(cfg.optim.epochs * steps_per_epoch)
    if total_steps < 1:
        raise ConfigError("nothing to train: set optim.max_steps > 0 or optim.epochs > 0")
    return steps_per_epoch, total_steps
