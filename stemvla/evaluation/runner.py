"""Evaluate a policy on every task of an :class:`~stemvla.configs.train.EvalConfig` and write the results.

Example:
    >>> from stemvla import make_stemvla
    >>> from stemvla.configs.train import EvalConfig
    >>> evaluate_policy(make_stemvla("tiny"), EvalConfig(num_episodes=2))["episodes"]  # doctest: +SKIP
    2
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch

from stemvla._io import atomic_write_text
from stemvla.configs.train import EvalConfig, check_eval_config
from stemvla.evaluation.inference import actor_settings, policy_variant
from stemvla.evaluation.protocol import check_protocol, check_suite_tasks, task_protocol
from stemvla.evaluation.rollout import EpisodeResult, rollout_task
from stemvla.evaluation.summary import markdown_table, summarize

__all__ = ["evaluate_policy"]


def evaluate_policy(
    policy: torch.nn.Module,
    cfg: EvalConfig,
    *,
    out_dir: Path | None = None,
    progress: bool = True,
    **extra: Any,
) -> dict[str, Any]:
    """Evaluate every task of ``cfg``; writes ``results.json``/``results.md``/``videos/`` under ``out_dir``."""
    start = time.time()
    check_protocol(cfg)
    check_eval_config(cfg)
    check_suite_tasks(f"{cfg.suite}_{cfg.perturbation}" if cfg.perturbation else cfg.suite, cfg.tasks)
    results: list[EpisodeResult] = []
    protocols = {int(t): task_protocol(cfg, int(t)) for t in cfg.tasks}
    for task_id in cfg.tasks:
        video_dir = out_dir / "videos" if out_dir is not None and cfg.num_videos > 0 else None
        results += rollout_task(policy, cfg, int(task_id), video_dir=video_dir, progress=progress)
    extra = {"actor": actor_settings(policy), "policy": policy_variant(policy), **extra}
    wall = time.time() - start
    env_steps = sum(r.steps for r in results)
    summary = summarize(
        results,
        cfg,
        protocols,
        wall_time_s=round(wall, 1),
        env_steps=env_steps,
        env_steps_per_s=round(env_steps / max(wall, 1e-9), 2),  # end to end: resets, rendering, inference
        **extra,
    )
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out_dir / "results.json", json.dumps(summary, indent=1))
        atomic_write_text(out_dir / "results.md", markdown_table(summary))
    return summary
