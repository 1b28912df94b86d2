"""Datasets (LIBERO HDF5, LeRobot), the window replay buffer, statistics and the frozen-feature cache."""

from stemvla.data.errors import StemVLADataError, data_error
from stemvla.data.feature_cache import (
    FeatureCache,
    encoder_fingerprint,
    precompute_frame_features,
    precompute_text_embeddings,
)
from stemvla.data.frames import Episode, FrameTable
from stemvla.data.lerobot import (
    LEROBOT_KEY_MAP,
    LeRobotV3Dataset,
    frame_table_from_lerobot,
    lerobot_from_columns,
    load_lerobot,
    parse_key_map,
)
from stemvla.data.libero_hdf5 import LiberoHDF5Dataset, instruction_from_filename, read_libero_hdf5
from stemvla.data.replay_buffer import TrainValBuffers, make_replay_buffer, make_train_val_buffers
from stemvla.data.sampler import FrameSampler
from stemvla.data.split import EpisodeSplit, split_episodes
from stemvla.data.stats import DatasetStats, FieldStats, compute_stats, load_or_compute_stats
from stemvla.data.store import FrameStorage, FrameStore, build_frame_store
from stemvla.data.windows import TemporalWindowTransform, window_indices
from stemvla.normalize import Normalizer

__all__ = [
    "LEROBOT_KEY_MAP",
    "DatasetStats",
    "Episode",
    "EpisodeSplit",
    "FeatureCache",
    "FieldStats",
    "FrameSampler",
    "FrameStorage",
    "FrameStore",
    "FrameTable",
    "LeRobotV3Dataset",
    "LiberoHDF5Dataset",
    "Normalizer",
    "StemVLADataError",
    "TemporalWindowTransform",
    "TrainValBuffers",
    "build_frame_store",
    "compute_stats",
    "data_error",
    "encoder_fingerprint",
    "frame_table_from_lerobot",
    "instruction_from_filename",
    "lerobot_from_columns",
    "load_lerobot",
    "load_or_compute_stats",
    "make_replay_buffer",
    "make_train_val_buffers",
    "parse_key_map",
    "precompute_frame_features",
    "precompute_text_embeddings",
    "read_libero_hdf5",
    "split_episodes",
    "window_indices",
]
