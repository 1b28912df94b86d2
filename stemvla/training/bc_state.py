"""A behaviour-cloning run's state on disk: checkpoints, resume, ``init_from`` and the BEST pointer.

A checkpoint (format: :mod:`stemvla.training`) holds the weights (the EMA when the run keeps
one, the raw weights beside them), optimizer, schedule, trainer state and every random stream, so a
resumed run continues as if it had not stopped.

Example:
    >>> from pathlib import Path
    >>> from stemvla.configs.train import train_config
    >>> best_score(train_config("quick", select_by="last"), step=4, val={"loss": 0.5}, sim=None)
    [0.0, 4.0]
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from stemvla._io import atomic_write_text
from stemvla.configs.train import TrainConfig, apply_overrides
from stemvla.data.stats import DatasetStats
from stemvla.training.checkpoint import (
    BEST,
    LATEST,
    RNG_FILE,
    TRAIN_WEIGHTS_FILE,
    load_state_file,
    load_training_state,
    read_checkpoint_config,
    read_pointer,
    resolve_checkpoint,
    save_checkpoint,
    set_pointer,
)
from stemvla.training.distributed import DistInfo, barrier
from stemvla.training.ema import WeightEMA
from stemvla.training.errors import RunError
from stemvla.training.policy_loading import check_compatible, load_weights
from stemvla.training.rng import capture_rng, restore_rng, set_generator_state, set_rng_state
from stemvla.training.run_dir import report_config_changes, resume_run_name, resumed_train_config

# Keys that name or steer the run rather than what it trains; resume does not report them as changed.
RUN_KEYS = ("resume", "run_name", "out_dir", "threads", "device", "log.progress")


def ema_weights(policy: nn.Module, ema: WeightEMA | None) -> contextlib.AbstractContextManager:
    """Evaluate / checkpoint with the EMA weights when the run keeps them (else a no-op context)."""
    return ema.swapped_in(policy) if ema is not None else contextlib.nullcontext()


@dataclasses.dataclass
class BCCheckpointer:
    """Writes ``<run_dir>/checkpoints/step_<n>/`` and points LATEST at it."""

    run_dir: Path
    cfg: TrainConfig
    policy: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: Any
    stats: DatasetStats
    streams: dict[str, Any]
    ema: WeightEMA | None
    steps_per_epoch: int
    total_steps: int
    world_size: int
    device: torch.device

    def save(self, step: int, val: dict | None, best: Any) -> Path:
        """Checkpoint at ``step`` with its validation losses and the BEST record so far."""
        state = {
            "step": step,
            "epoch": step / self.steps_per_epoch,
            "total_steps": self.total_steps,
            "val": val,
            "best": best,
            "world_size": self.world_size,
            "device": str(self.device),  # what eval.device=auto evaluates on (common.trained_device)
        }
        extra = None
        if self.ema is not None:
            state["ema_updates"] = self.ema.num_updates
            raw = {n: p.detach().clone() for n, p in self.policy.named_parameters() if n in self.ema.shadow}
            extra = {TRAIN_WEIGHTS_FILE: raw}
        with ema_weights(self.policy, self.ema):
            path = save_checkpoint(
                self.run_dir / "checkpoints" / f"step_{step:07d}",
                self.policy,
                train_config=self.cfg,
                stats=self.stats,
                optimizer=self.optimizer,
                scheduler=self.scheduler,
                trainer_state=state,
                extra_tensors=extra,
                extra_files={RNG_FILE: functools.partial(torch.save, capture_rng(self.streams))},
            )
        set_pointer(self.run_dir, LATEST, path, step=step)
        return path

    def save_on_stop(self, step: int, val: dict | None, best: Any, info: DistInfo) -> Path | None:
        """The checkpoint of ``step`` after a stop request: the one already written, else a new one
        (rank 0), or ``None`` before the first step. Every rank waits for it."""
        saved = None
        latest = read_pointer(self.run_dir, LATEST)
        if latest is not None and latest.get("step") == step:
            saved = self.run_dir / "checkpoints" / latest["checkpoint"]
        elif info.is_main and step > 0:
            saved = self.save(step, val, best)
        barrier(info)
        return saved


def restore_training(
    run_dir: Path,
    cfg: TrainConfig,
    policy: nn.Module,
    optimizer: Any,
    scheduler: Any,
    streams: dict[str, Any],
    ema: WeightEMA | None,
) -> tuple[int, Any]:
    """Load the run's LATEST checkpoint into the training objects; returns ``(step, best)``."""
    from safetensors.torch import load_file

    ckpt = resolve_checkpoint(run_dir, prefer=LATEST)
    saved = read_checkpoint_config(ckpt)
    check_compatible(ckpt, saved["model"], policy.config.to_dict())
    report_config_changes("offline_bc", ckpt, saved.get("train"), cfg.to_dict(), ignore=RUN_KEYS)
    load_weights(policy, ckpt / "model.safetensors")
    state = load_training_state(ckpt, optimizer, scheduler)
    raw_file = ckpt / TRAIN_WEIGHTS_FILE
    if ema is not None:
        if not raw_file.is_file():
            raise RunError(
                f"resume: {ckpt} has no {TRAIN_WEIGHTS_FILE} (saved without EMA); resume with optim.ema_decay=0"
            )
        ema.load_state_dict(dict(policy.named_parameters()), state.get("ema_updates", 0))
    if raw_file.is_file():  # model.safetensors holds the EMA: the optimizer continues from its own weights
        raw = load_file(str(raw_file))
        with torch.no_grad():
            for name, param in policy.named_parameters():
                if name in raw:
                    param.copy_(raw[name])
    if (ckpt / RNG_FILE).is_file():
        missing = restore_rng(load_state_file(ckpt / RNG_FILE), streams)
        if missing:
            print(
                f"[stemvla] resume: {ckpt / RNG_FILE} has no {missing} state; they restart from their seeds"
            )
    else:  # written before RNG_FILE: the CPU generators only
        if "rng" in state:
            set_rng_state(state["rng"])
        if "sampler" in state:
            set_generator_state(streams["sampler"], state["sampler"])
    print(f"[stemvla] resumed from {ckpt} at step {state.get('step', 0)}")
    return int(state.get("step", 0)), state.get("best")


def resumed_config(cfg: TrainConfig, overrides: dict[str, Any], *, preset: str | None = None) -> TrainConfig:
    """The config ``resume=true`` continues with: the one saved in the run's latest checkpoint, with
    the command line's ``overrides`` applied on top (as LeRobot's ``--resume`` does).

    So ``resume=true run_name=<run>`` alone continues the run as it was started, whatever the
    defaults of the code are now (an FSGWP weight, a step count), and ``optim.max_steps=6000``
    added to it extends the run. A checkpoint without a ``train`` section (saved from user code)
    leaves ``cfg`` as the command line made it. ``preset``, when the command line names one, must
    be the run's.
    """
    name = resume_run_name(cfg.out_dir, cfg.run_name)
    resumed = resumed_train_config(
        Path(cfg.out_dir).expanduser() / name,
        lambda saved: apply_overrides(TrainConfig.from_dict(saved), overrides),
        preset=preset,
        recipe="offline_bc",
    )
    if resumed is None:
        return cfg
    resumed.resume, resumed.run_name, resumed.out_dir = True, name, cfg.out_dir
    return resumed


def init_weights_from(policy: nn.Module, path: str) -> None:
    """Load weights (not the normalizers: this run's data statistics are kept) from another checkpoint."""
    from safetensors.torch import load_file

    ckpt = resolve_checkpoint(path)
    check_compatible(ckpt, read_checkpoint_config(ckpt)["model"], policy.config.to_dict())
    state = load_file(str(ckpt / "model.safetensors"))
    state = {k: v for k, v in state.items() if "_normalizer." not in k}
    missing, unexpected = policy.load_state_dict(state, strict=False)
    loaded = {_storage(v) for k, v in policy.state_dict().items() if k in state}
    missing = [
        k for k in missing if "_normalizer." not in k and _storage(policy.state_dict()[k]) not in loaded
    ]
    if missing or unexpected:
        raise RunError(
            f"init_from={path}: weights do not match (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    print(f"[stemvla] initialised from {ckpt}")


def _storage(t: torch.Tensor) -> int:
    """safetensors stores a tensor shared by two modules once: aliases share this storage pointer."""
    return t.untyped_storage().data_ptr()


def best_score(cfg: TrainConfig, step: int, val: dict | None, sim: dict | None) -> list[float]:
    """The selection score of a checkpoint (higher is better): by ``cfg.select_by``, success then
    -validation loss; without validation data, the newest."""
    if cfg.select_by == "last":
        return [0.0, float(step)]
    if cfg.select_by == "success" and sim is not None:
        return [sim["success_rate"], -(val or {}).get("loss", 0.0)]
    if val is not None:
        return [-1.0, -val["loss"]] if cfg.select_by == "success" else [0.0, -val["loss"]]
    return [-1.0, float(step)]


def update_best(
    run_dir: Path, path: Path, step: int, best: Any, cfg: TrainConfig, val: dict | None, sim: dict | None
) -> Any:
    """Point BEST at ``path`` if it scores at least as well as ``best``; returns the new BEST record."""
    score = best_score(cfg, step, val, sim)
    if best is None or score >= best["score"]:
        best = {"score": score, "checkpoint": path.name, "step": step}
        set_pointer(run_dir, BEST, path, step=step, score=score, select_by=cfg.select_by)
    return best


def check_ranks_agree(policy: nn.Module, run_dir: Path, info: DistInfo) -> dict[str, Any]:
    """All-gather a parameter checksum; rank 0 writes ``ddp_check.json`` (DDP keeps replicas identical)."""
    flat = torch.cat([p.detach().float().reshape(-1) for p in policy.parameters()]).cpu()
    mine = [float(flat.sum()), float(flat.abs().sum()), float((flat * torch.arange(flat.numel()) % 7).sum())]
    gathered: list[Any] = [None] * info.world_size
    dist.all_gather_object(gathered, mine)
    agree = all(g == gathered[0] for g in gathered)
    report = {"world_size": info.world_size, "checksums": gathered, "agree": agree}
    if info.is_main:
        atomic_write_text(run_dir / "ddp_check.json", json.dumps(report, indent=1))
    return report
