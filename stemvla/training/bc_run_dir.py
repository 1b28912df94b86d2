"""A training run's directory: its name, ``config.json`` and ``summary.json``.

Example:
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> run = Path(tempfile.mkdtemp())
    >>> write_summary(run, {"step": 2, "eval": {"success_rate": 1.0, "episodes_detail": []}})
    >>> json.loads((run / "summary.json").read_text())["eval"]
    {'success_rate': 1.0}
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch.distributed as dist
from torch import nn

from stemvla._io import atomic_write_text
from stemvla.configs.train import TrainConfig
from stemvla.training.distributed import DistInfo
from stemvla.training.run_dir import make_run_dir, resume_run_name


def resolve_run_dir(cfg: TrainConfig, info: DistInfo) -> Path:
    """The run directory; with ``resume=true`` the named run, else the newest one with a checkpoint.

    An unnamed run is named after its preset, model, actor and start time; every rank takes rank 0's.
    """
    name = resume_run_name(cfg.out_dir, cfg.run_name) if cfg.resume else cfg.run_name
    if not name:
        name = f"{cfg.preset}-{cfg.model}-{cfg.actor}-{time.strftime('%Y%m%d-%H%M%S')}"
    if info.distributed:
        box = [name]
        dist.broadcast_object_list(box, src=0)
        name = box[0]
    return make_run_dir(cfg.out_dir, name)


def write_run_config(run_dir: Path, cfg: TrainConfig, policy: nn.Module) -> None:
    """``config.json``: the training config and the policy's model config."""
    atomic_write_text(
        run_dir / "config.json",
        json.dumps({"train": cfg.to_dict(), "model": policy.config.to_dict()}, indent=1),
    )


def write_summary(run_dir: Path, result: dict[str, Any]) -> None:
    """``summary.json``: ``result`` without the per-episode evaluation detail (in ``eval/results.json``).

    Written atomically: ``bench/ablation.py`` takes an existing summary as "this run is done".
    """
    out = dict(result)
    if isinstance(out.get("eval"), dict):
        out["eval"] = {k: v for k, v in out["eval"].items() if k != "episodes_detail"}
    atomic_write_text(run_dir / "summary.json", json.dumps(out, indent=1))
