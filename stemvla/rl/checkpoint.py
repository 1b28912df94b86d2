"""An RL run's directory and checkpoints: offline_bc's checkpoint format (the policy loads like any
offline_bc checkpoint) plus ``rl_state.pt`` (critic, frozen copy, both optimizers) and the RNG
streams, so that a resumed run ends bitwise where an uninterrupted one does (docs/faults.md).

Example:
    >>> RL_STATE_FILE
    'rl_state.pt'
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stemvla.configs.rl import RLConfig
from stemvla.training import (
    LATEST,
    MODEL_FILE,
    RNG_FILE,
    TRAINER_FILE,
    capture_rng,
    load_state_file,
    load_weights,
    make_run_dir,
    prune_checkpoints,
    read_checkpoint_config,
    report_config_changes,
    resolve_checkpoint,
    restore_rng,
    resume_run_name,
    save_checkpoint,
    set_pointer,
    set_rng_state,
)

__all__ = [
    "RL_STATE_FILE",
    "RUN_KEYS",
    "Learner",
    "resolve_run_dir",
    "restore_checkpoint",
    "save_rl_checkpoint",
]

RL_STATE_FILE = "rl_state.pt"
# Keys that name or steer the run rather than what it trains; resume does not report them as changed.
RUN_KEYS = (
    "run.resume", "run.run_name", "run.out_dir", "run.threads", "run.device", "run.log", "run.wandb_mode",
)  # fmt: skip


@dataclass
class Learner:
    """What a checkpoint saves and a resume restores besides the iteration and its history.

    Args:
        policy: the fine-tuned policy (its safetensors file is the checkpoint's model).
        critic: the value head (``None``: critic-free, GRPO).
        chain_actor: the RL sampler; its ``frozen`` copy (if any) is saved.
        opt_actor, opt_critic: the optimizers (``opt_critic`` ``None`` without a critic).
        generator: the minibatch order.
    """

    policy: nn.Module
    critic: nn.Module | None
    chain_actor: nn.Module
    opt_actor: torch.optim.Optimizer
    opt_critic: torch.optim.Optimizer | None
    generator: torch.Generator


def resolve_run_dir(cfg: RLConfig) -> Path:
    """``run.out_dir/run.run_name`` (offline_bc's convention), created; ``resume`` picks the newest run
    with a checkpoint when no name is given.

    Example:
        >>> import tempfile
        >>> from stemvla.configs.rl import rl_config
        >>> resolve_run_dir(rl_config("quick", **{"run.out_dir": tempfile.mkdtemp(), "run.run_name": "a"})).name
        'a'
    """
    r = cfg.run
    name = resume_run_name(r.out_dir, r.run_name, name_key="run.run_name") if r.resume else r.run_name
    if not name:
        name = f"{cfg.preset}-{cfg.env.kind}-{cfg.model.actor}-{time.strftime('%Y%m%d-%H%M%S')}"
    return make_run_dir(r.out_dir, name)


def save_rl_checkpoint(run_dir: Path, it: int, learner: Learner, cfg: RLConfig, history: dict) -> Path:
    """offline_bc's checkpoint directory (policy safetensors + config + trainer state) plus
    ``rl_state.pt`` (critic, frozen copy, both optimizers), written in one atomic directory; ``LATEST``
    moves once it is complete and the two newest checkpoints are kept."""
    frozen = learner.chain_actor.frozen
    state = {
        "critic": None if learner.critic is None else learner.critic.state_dict(),
        "frozen": None if frozen is None else frozen.state_dict(),
        "opt_actor": learner.opt_actor.state_dict(),
        "opt_critic": None if learner.opt_critic is None else learner.opt_critic.state_dict(),
    }
    path = save_checkpoint(
        run_dir / "checkpoints" / f"step_{it:06d}",
        learner.policy,
        train_config=cfg,
        trainer_state={"step": it, "iteration": it, "history": history},
        extra_files={
            RL_STATE_FILE: functools.partial(torch.save, state),
            RNG_FILE: functools.partial(torch.save, capture_rng({"minibatch": learner.generator})),
        },
    )
    set_pointer(run_dir, LATEST, path, step=it)
    prune_checkpoints(run_dir, keep=2)
    return path


def restore_checkpoint(
    run_dir: Path, cfg: RLConfig, learner: Learner, device: torch.device
) -> tuple[int, dict[str, Any]]:
    """Load the run's ``LATEST`` checkpoint into ``learner`` and the RNG streams; returns the iteration
    it was written at and the run's history (the evaluations so far, the faults)."""
    ckpt = resolve_checkpoint(run_dir, prefer=LATEST)
    saved = read_checkpoint_config(ckpt).get("train")
    report_config_changes("online_finetune", ckpt, saved, cfg.to_dict(), ignore=RUN_KEYS)
    load_weights(learner.policy, ckpt / MODEL_FILE, device=str(device))
    state = load_state_file(ckpt / RL_STATE_FILE)
    if learner.critic is not None:
        learner.critic.load_state_dict(state["critic"])
        learner.opt_critic.load_state_dict(state["opt_critic"])
    if learner.chain_actor.frozen is not None:
        learner.chain_actor.frozen.load_state_dict(state["frozen"])
    learner.opt_actor.load_state_dict(state["opt_actor"])
    trainer = json.loads((ckpt / TRAINER_FILE).read_text())
    if (ckpt / RNG_FILE).is_file():
        restore_rng(load_state_file(ckpt / RNG_FILE), {"minibatch": learner.generator})
    elif "rng" in trainer:  # written before RNG_FILE: the CPU generators only
        set_rng_state(trainer["rng"])
    print(f"[stemvla] resumed from {ckpt} at iteration {trainer['iteration']}", flush=True)
    return int(trainer["iteration"]), dict(trainer.get("history", {}))
