"""The checks an RL config passes before a run starts: value ranges and combinations the typed fields
cannot express, and what needs the installed software (the LIBERO task, its init states, ray). Each
failure is one :class:`~stemvla.training.RunError` line, raised before the run dir is made.

Example:
    >>> from stemvla.configs.rl import rl_config
    >>> check_rl_config(rl_config("quick", **{"env.num_workers": 2}))
    Traceback (most recent call last):
    ...
    stemvla.training.errors.RunError: env.backend=direct runs one worker; use process for more
"""

from __future__ import annotations

import importlib.util

from stemvla.configs.rl import RLConfig
from stemvla.rl.evaluation import check_libero_episodes
from stemvla.training import WANDB_MODES, RunError

__all__ = ["check_rl_config"]


def check_rl_config(cfg: RLConfig) -> None:
    """Raise a one-line :class:`~stemvla.training.RunError` for the first problem of ``cfg``."""
    a, e = cfg.algo, cfg.env
    checks = [
        (a.advantage in ("gae", "grpo"), f"algo.advantage must be 'gae' or 'grpo', got {a.advantage!r}"),
        (
            not a.grpo_mixed_only or (a.advantage == "grpo" and e.reward == "success"),
            "algo.grpo_mixed_only needs algo.advantage=grpo and env.reward=success, "
            f"got algo.advantage={a.advantage!r}, env.reward={e.reward!r}",
        ),
        (e.kind in ("toy", "libero"), f"env.kind must be 'toy' or 'libero', got {e.kind!r}"),
        (
            e.backend in ("direct", "process", "ray"),
            f"env.backend must be direct, process or ray, got {e.backend!r}",
        ),
        (e.num_workers >= 1, f"env.num_workers must be >= 1, got {e.num_workers}"),
        (
            e.backend != "direct" or e.num_workers == 1,
            "env.backend=direct runs one worker; use process for more",
        ),
        (cfg.train.iterations >= 0 and cfg.train.epochs >= 1, "train.iterations >= 0 and train.epochs >= 1"),
        (cfg.train.minibatch >= 1, f"train.minibatch must be >= 1, got {cfg.train.minibatch}"),
        (cfg.eval.episodes >= 1, f"eval.episodes must be >= 1, got {cfg.eval.episodes}"),
        (cfg.eval.seeds >= 1, f"eval.seeds must be >= 1, got {cfg.eval.seeds}"),
        (cfg.eval.num_envs >= 1, f"eval.num_envs must be >= 1, got {cfg.eval.num_envs}"),
        (cfg.run.log in ("csv", "wandb", ""), f"run.log must be csv, wandb or '', got {cfg.run.log!r}"),
        (
            cfg.run.wandb_mode in WANDB_MODES,
            f"run.wandb_mode must be one of {', '.join(WANDB_MODES)}, got {cfg.run.wandb_mode!r}",
        ),
    ]
    for ok, msg in checks:
        if not ok:
            raise RunError(msg)
    if e.kind == "libero":  # before the run dir fills: both evaluations need one init state per episode
        from stemvla.evaluation import check_suite_tasks

        check_suite_tasks(e.task_suite, (e.task_id,), key="env.task_suite", tasks_key="env.task_id")
        check_libero_episodes(cfg, "eval", cfg.eval.episodes)
        check_libero_episodes(cfg, "train", cfg.eval.train_episodes)
    if e.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise RunError("env.backend=ray needs `pip install ray` and a running cluster (see docs/rl.md)")
