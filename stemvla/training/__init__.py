"""What a training or evaluation run needs around its loop: devices and threads, random streams,
torchrun, stop signals, run directories, checkpoints, loggers and curves.

Each concern is one module; the names below are re-exported so that ``from stemvla.training import X``
works for all of them. Importing the package loads no simulator and no data layer.

Example:
    >>> from stemvla.training import resolve_device, seed_everything
    >>> seed_everything(0); resolve_device("cpu")
    device(type='cpu')
"""

from __future__ import annotations

from stemvla._io import atomic_write_text
from stemvla.training.checkpoint import (
    BEST,
    CONFIG_FILE,
    FORMAT_VERSION,
    LATEST,
    MODEL_FILE,
    OPTIMIZER_FILE,
    RNG_FILE,
    STATS_FILE,
    TRAIN_CONFIG_FILE,
    TRAIN_WEIGHTS_FILE,
    TRAINER_FILE,
    load_state_file,
    load_training_state,
    prune_checkpoints,
    read_checkpoint_config,
    read_pointer,
    resolve_checkpoint,
    save_checkpoint,
    set_pointer,
    tidy_checkpoint_dir,
    trained_device,
)
from stemvla.training.cli import run_cli
from stemvla.training.curves import plot_curves, read_jsonl_scalars, read_scalars
from stemvla.training.distributed import DistInfo, barrier, close_distributed, init_distributed
from stemvla.training.errors import RunError
from stemvla.training.json_values import config_as_dict, json_default
from stemvla.training.loggers import (
    WANDB_MODES,
    WANDB_RUN_ID_FILE,
    FanoutLogger,
    close_logger,
    log_evaluation,
    make_logger,
    wandb_mode,
    wandb_run_id,
)
from stemvla.training.policy_loading import (
    check_compatible,
    load_policy,
    load_weights,
    make_normalizers,
    weights_file_errors,
)
from stemvla.training.rng import (
    capture_rng,
    generator_state,
    restore_rng,
    rng_state,
    seed_everything,
    set_generator_state,
    set_rng_state,
)
from stemvla.training.run_dir import (
    ConfigT,
    code_version,
    config_differences,
    latest_run_dir,
    make_run_dir,
    report_config_changes,
    resume_run_name,
    resumed_train_config,
)
from stemvla.training.runtime import (
    autocast,
    busy_cores,
    configure_threads,
    fused_adamw_ok,
    resolve_device,
    resolve_eval_device,
    unwrap,
)
from stemvla.training.signals import StopRequested, stop_on_signal, stop_requested_anywhere

__all__ = [
    "BEST",
    "CONFIG_FILE",
    "FORMAT_VERSION",
    "LATEST",
    "MODEL_FILE",
    "OPTIMIZER_FILE",
    "RNG_FILE",
    "STATS_FILE",
    "TRAINER_FILE",
    "TRAIN_CONFIG_FILE",
    "TRAIN_WEIGHTS_FILE",
    "WANDB_MODES",
    "WANDB_RUN_ID_FILE",
    "ConfigT",
    "DistInfo",
    "FanoutLogger",
    "RunError",
    "StopRequested",
    "atomic_write_text",
    "autocast",
    "barrier",
    "busy_cores",
    "capture_rng",
    "check_compatible",
    "close_distributed",
    "close_logger",
    "code_version",
    "config_as_dict",
    "config_differences",
    "configure_threads",
    "fused_adamw_ok",
    "generator_state",
    "init_distributed",
    "json_default",
    "latest_run_dir",
    "load_policy",
    "load_state_file",
    "load_training_state",
    "load_weights",
    "log_evaluation",
    "make_logger",
    "make_normalizers",
    "make_run_dir",
    "plot_curves",
    "prune_checkpoints",
    "read_checkpoint_config",
    "read_jsonl_scalars",
    "read_pointer",
    "read_scalars",
    "report_config_changes",
    "resolve_checkpoint",
    "resolve_device",
    "resolve_eval_device",
    "restore_rng",
    "resume_run_name",
    "resumed_train_config",
    "rng_state",
    "run_cli",
    "save_checkpoint",
    "seed_everything",
    "set_generator_state",
    "set_pointer",
    "set_rng_state",
    "stop_on_signal",
    "stop_requested_anywhere",
    "tidy_checkpoint_dir",
    "trained_device",
    "unwrap",
    "wandb_mode",
    "wandb_run_id",
    "weights_file_errors",
]
