"""Shared by the fault tests: small toy online_finetune configs."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from stemvla.configs.rl import RLConfig, rl_config


@pytest.fixture
def toy_rl_config(tmp_path: Path) -> Callable[..., RLConfig]:
    """``toy_rl_config(name, **overrides)``: a ``quick`` toy RL run named ``name`` under ``tmp_path``,
    4 envs, 3 iterations of one epoch, a checkpoint after each, no logger, no evaluation during the run."""

    def make(name: str, **overrides) -> RLConfig:
        over = {
            "env.toy_envs": 4, "env.max_decisions": 3, "train.iterations": 3, "train.epochs": 1,
            "train.minibatch": 12, "train.critic_warmup": 1, "train.save_every": 1, "eval.episodes": 4,
            "eval.every": 0, "run.out_dir": str(tmp_path), "run.run_name": name, "run.log": "",
        }  # fmt: skip
        return rl_config("quick", **{**over, **overrides})

    return make
