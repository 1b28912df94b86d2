"""torchrl replay buffers over a frame store: one sample = current frame + history + chunk + targets.

Built from torchrl parts: ``TensorDictReplayBuffer`` over the store's ``LazyMemmapStorage``
(:class:`~stemvla.data.store.FrameStorage`), an ``ImmutableDatasetWriter``, a
:class:`~stemvla.data.sampler.FrameSampler` restricted to the split's frames and a
:class:`~stemvla.data.windows.TemporalWindowTransform` that gathers windows by index arithmetic.

Why not ``SliceSampler`` + ``CatFrames``/``ActionChunkTransform``: a slice sampler returns contiguous
sub-trajectories that start inside an episode, so the first frames of an episode never get a
history window before them, and building one window per anchor would need a slice of
``T + n`` frames (every column, images included) per sample; ``ActionChunkTransform`` also pads at
slice boundaries rather than at episode ends. Sampling anchor frames and gathering exactly the
indices each key needs reads ``T + 1`` images per sample instead of ``T + n``.

Example:
    >>> # bufs = make_train_val_buffers("datasets/libero_object", scratch_dir="/tmp/obj", batch_size=32)
    >>> # batch = bufs.train.sample()       # TensorDict [32]
    >>> # batch[keys.HISTORY_IMAGE].shape   # [32, 4, 3, 128, 128]
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, NamedTuple

import torch
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import ImmutableDatasetWriter
from torchrl.envs.transforms import Compose, Transform

from stemvla.data.sampler import FrameSampler
from stemvla.data.split import EpisodeSplit, split_episodes
from stemvla.data.store import FrameStore, build_frame_store
from stemvla.data.windows import TemporalWindowTransform


def make_replay_buffer(
    source: Any,
    *,
    scratch_dir: str | Path | None = None,
    batch_size: int = 32,
    history: int = 4,
    chunk: int = 8,
    future: int | None = None,
    episodes: torch.Tensor | None = None,
    replacement: bool = True,
    seed: int | None = None,
    pad_action: Literal["last", "zero"] = "last",
    features: Any = None,
    text_embeddings: Any = None,
    feature_dtype: torch.dtype | None = None,
    prefetch: int | None = None,
    augment: Transform | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer sampling frames of ``episodes`` (all when ``None``) from ``source``.

    ``source`` is a :class:`FrameStore` or anything :func:`build_frame_store` accepts (then written
    under ``scratch_dir``). ``future`` defaults to ``chunk`` (target frame t+n). ``features`` /
    ``text_embeddings`` are :class:`~stemvla.data.feature_cache.FeatureCache` objects (or tensors).
    ``augment`` (e.g. :class:`~stemvla.data.augment.RandomShift`) runs on each sampled batch after the
    windows are gathered. The store is reachable as ``rb.frame_store``.
    """
    store = source if isinstance(source, FrameStore) else build_frame_store(source, scratch_dir)
    indices = None if episodes is None else store.frame_indices(episodes)
    transform = TemporalWindowTransform(
        store,
        history=history,
        chunk=chunk,
        future=future,
        pad_action=pad_action,
        features=features,
        text_embeddings=text_embeddings,
        feature_dtype=feature_dtype,
    )
    if augment is not None:
        transform = Compose(transform, augment)
    rb = TensorDictReplayBuffer(
        storage=store.storage,
        sampler=FrameSampler(indices, seed=seed, replacement=replacement),
        writer=ImmutableDatasetWriter(),
        batch_size=batch_size,
        transform=transform,
        prefetch=prefetch,
    )
    rb.frame_store = store
    return rb


class TrainValBuffers(NamedTuple):
    train: TensorDictReplayBuffer
    val: TensorDictReplayBuffer
    store: FrameStore
    split: EpisodeSplit


def make_train_val_buffers(
    source: Any,
    *,
    scratch_dir: str | Path | None = None,
    val_fraction: float = 0.1,
    seed: int = 0,
    stratify: bool = True,
    **kwargs: Any,
) -> TrainValBuffers:
    """Two buffers over one store, split by episode (seeded, stratified by task when ``stratify``).

    The validation buffer samples without replacement (one pass = every validation frame once).
    Other keyword arguments go to :func:`make_replay_buffer`.
    """
    store = source if isinstance(source, FrameStore) else build_frame_store(source, scratch_dir)
    split = split_episodes(
        store.num_episodes,
        val_fraction=val_fraction,
        seed=seed,
        tasks=store.episode_tasks if stratify else None,
    )
    train = make_replay_buffer(store, episodes=split.train, seed=seed, **kwargs)
    val_kwargs = {**kwargs, "replacement": False}
    val = (
        make_replay_buffer(store, episodes=split.val, seed=seed + 1, **val_kwargs) if len(split.val) else None
    )
    return TrainValBuffers(train, val, store, split)
