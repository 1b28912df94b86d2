"""Run loggers: torchrl's CSV logger, plus its W&B logger when asked for, and an evaluation's results
sent to them."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from stemvla._io import atomic_write_text
from stemvla.training.errors import RunError
from stemvla.training.json_values import config_as_dict, json_default

WANDB_MODES = ("auto", "online", "offline", "disabled")
WANDB_RUN_ID_FILE = "wandb_run_id"  # in the run dir: a resumed run logs to the same W&B run


def make_logger(log_cfg: Any, run_dir: Path, exp_name: str = "logs", *, config: Any = None) -> Any:
    """torchrl ``CSVLogger`` (``<run>/logs/scalars/*.csv``), or that plus torchrl's ``WandbLogger``.

    W&B: ``log_cfg.wandb_mode`` is ``online``, ``offline``, ``disabled`` (the CSV logger only, W&B is
    not imported) or ``auto`` (``$WANDB_MODE`` when set, else online when logged in, else offline).
    The run id is kept in ``<run>/wandb_run_id``, so a resumed run continues the same W&B run
    (``resume="allow"``, torchrl's default); ``config`` (the run's full config) is logged as its
    hyperparameters.

    Example:
        >>> import tempfile
        >>> from stemvla.configs.train import LogConfig
        >>> type(make_logger(LogConfig(), Path(tempfile.mkdtemp()))).__name__
        'CSVLogger'
        >>> type(make_logger(LogConfig(backend="wandb", wandb_mode="disabled"), Path(tempfile.mkdtemp()))).__name__
        'CSVLogger'
    """
    from torchrl.record.loggers import get_logger

    backend = log_cfg.backend
    if backend not in ("csv", "wandb"):
        raise RunError(f"log.backend must be 'csv' or 'wandb', got {backend!r}")
    csv = get_logger("csv", logger_name=str(run_dir), experiment_name=exp_name)
    mode = wandb_mode(log_cfg.wandb_mode)
    if backend == "csv" or mode == "disabled":
        return csv
    wandb = get_logger(
        "wandb",
        logger_name=str(run_dir),
        experiment_name=run_dir.name,
        wandb_kwargs={
            "project": log_cfg.wandb_project,
            "offline": mode == "offline",
            "dir": str(run_dir),
            "id": wandb_run_id(run_dir),
        },
    )
    if config is not None:
        wandb.log_hparams(json.loads(json.dumps(config_as_dict(config), default=json_default)))
    return FanoutLogger([csv, wandb])  # the CSV copy feeds the PNG plots


def wandb_mode(mode: str) -> str:
    """``online`` / ``offline`` / ``disabled`` for a configured mode (see :func:`make_logger`).

    Example:
        >>> wandb_mode("disabled"), wandb_mode("offline")
        ('disabled', 'offline')
    """
    if mode not in WANDB_MODES:
        raise RunError(f"log.wandb_mode must be one of {', '.join(WANDB_MODES)}, got {mode!r}")
    if mode != "auto":
        return mode
    env = {"dryrun": "offline"}.get(os.environ.get("WANDB_MODE", ""), os.environ.get("WANDB_MODE", ""))
    if env in ("online", "offline", "disabled"):
        return env
    return "online" if _wandb_logged_in() else "offline"


def wandb_run_id(run_dir: Path) -> str:
    """The W&B run id of ``run_dir``: read from ``wandb_run_id``, or made and written there the first time.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); wandb_run_id(d) == wandb_run_id(d)
        True
    """
    path = Path(run_dir) / WANDB_RUN_ID_FILE
    if path.is_file() and path.read_text().strip():
        return path.read_text().strip()
    import secrets

    run_id = secrets.token_hex(4)  # 8 of [0-9a-f], a valid W&B id (wandb's own generator is not public API)
    atomic_write_text(path, run_id + "\n")
    return run_id


def log_evaluation(logger: Any, summary: dict[str, Any], step: int, *, video_dir: Path | None = None) -> None:
    """An evaluation's results to the logger: ``eval_success_rate`` and one scalar per task; on W&B
    also the success table (task, successes, episodes, rate, 95% CI, faults) and the episode videos
    (``video_dir/*.mp4``)."""
    if logger is None:
        return
    logger.log_scalar("eval_success_rate", summary["success_rate"], step=step)
    for task, t in summary["tasks"].items():
        logger.log_scalar(f"eval_success_task{task}", t["success_rate"], step=step)
    runs = [w.experiment for w in getattr(logger, "loggers", [logger]) if type(w).__name__ == "WandbLogger"]
    if not runs:
        return
    import wandb

    columns = ["task", "successes", "episodes", "success_rate", "ci95_low", "ci95_high", "faults"]
    rows = [
        [int(task), t["successes"], t["episodes"], t["success_rate"], *t["ci95"], t.get("faults", 0)]
        for task, t in summary["tasks"].items()
    ]
    payload: dict[str, Any] = {"eval/success_table": wandb.Table(columns=columns, data=rows)}
    for video in sorted(Path(video_dir).glob("*.mp4")) if video_dir is not None else []:
        payload[f"eval/video/{video.stem}"] = wandb.Video(str(video), format="mp4")
    for run in runs:
        run.log(payload)


def close_logger(logger: Any) -> None:
    """Finish the W&B run of a logger (a no-op for CSV), so the next run in this process starts its own."""
    for w in getattr(logger, "loggers", [logger]):
        if type(w).__name__ == "WandbLogger":
            w.experiment.finish()


class FanoutLogger:
    """Sends ``log_scalar`` (and anything else called on it) to several torchrl loggers."""

    def __init__(self, loggers: list[Any]) -> None:
        self.loggers = loggers

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        for logger in self.loggers:
            logger.log_scalar(name, value, step=step)

    def __getattr__(self, name: str) -> Any:
        def call(*args: Any, **kwargs: Any) -> None:
            for logger in self.loggers:
                getattr(logger, name)(*args, **kwargs)

        return call


def _wandb_logged_in() -> bool:
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_MODE") == "online":
        return True
    netrc = Path.home() / ".netrc"
    return netrc.is_file() and "api.wandb.ai" in netrc.read_text(errors="ignore")
