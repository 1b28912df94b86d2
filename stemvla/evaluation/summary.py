"""An evaluation's results as ``results.json`` (:func:`summarize`) and ``results.md``
(:func:`markdown_table`): per-task and per-suite success with 95% Wilson intervals and the protocol.

Example:
    >>> from stemvla.configs.train import EvalConfig
    >>> from stemvla.evaluation.rollout import EpisodeResult
    >>> summary = summarize([EpisodeResult("libero_object", 0, 0, True, 90, 1.0)], EvalConfig(num_episodes=1))
    >>> summary["success_rate"], markdown_table(summary).splitlines()[-1]
    (1.0, '| **libero_object** | all | | **100.0%** | [20.7, 100.0] | 1 | |  |')
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from stemvla.configs.train import EvalConfig
from stemvla.evaluation.protocol import TaskProtocol, max_steps_for
from stemvla.evaluation.rollout import EpisodeResult
from stemvla.evaluation.stats import wilson_interval

__all__ = ["markdown_table", "summarize"]


def summarize(
    results: list[EpisodeResult],
    cfg: EvalConfig,
    protocols: dict[int, TaskProtocol] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Per-task and per-suite success with 95% Wilson intervals, plus the protocol settings.

    ``protocols`` (task id -> :class:`TaskProtocol`) adds each task's instruction and, when it is
    another task's, whose init states its episodes started from. ``goals_met`` / ``goals`` add up,
    over the episodes, the most goal predicates that held at once and the task's predicate count.
    """
    tasks: dict[str, Any] = {}
    for r in results:
        t = tasks.setdefault(
            str(r.task_id),
            {"successes": 0, "episodes": 0, "faults": 0, "steps": [], "goals_met": 0, "goals": 0},
        )
        t["faults"] += int(r.fault is not None)
        p = (protocols or {}).get(r.task_id)
        if p is not None:
            t["instruction"] = p.instruction
            t["init_states_task"] = p.init_states_task
        t["successes"] += int(r.success)
        t["episodes"] += 1
        t["steps"].append(r.steps)
        t["goals_met"] += r.goals_met
        t["goals"] += r.num_goals
    for t in tasks.values():
        t["success_rate"] = t["successes"] / max(t["episodes"], 1)
        t["ci95"] = list(wilson_interval(t["successes"], t["episodes"]))
        t["mean_steps"] = float(np.mean(t.pop("steps")))
    k, n = sum(int(r.success) for r in results), len(results)
    return {
        "suite": cfg.suite,
        "success_rate": k / max(n, 1),
        "ci95": list(wilson_interval(k, n)),
        "successes": k,
        "episodes": n,
        "faults": sum(r.fault is not None for r in results),  # simulator failures, counted as failed episodes
        "goals_met": sum(r.goals_met for r in results),
        "goals": sum(r.num_goals for r in results),
        "tasks": tasks,
        "protocol": {
            "replan_every": cfg.replan_every,
            "max_steps": max_steps_for(cfg),
            "settle_steps": cfg.settle_steps,
            "init_states": f"cycle {cfg.init_state_offset}..{cfg.init_state_offset + cfg.num_episodes - 1}",
            "seed": cfg.seed,
            "num_envs": cfg.num_envs,
            "render_mode": cfg.render_mode,
            "instruction": cfg.instruction,
            "perturbation": cfg.perturbation,
            **({"still_history": True} if cfg.still_history else {}),  # absent: the recorded history
        },
        "episodes_detail": [dataclasses.asdict(r) for r in results],
        **extra,
    }


def _settings_text(settings: dict[str, Any]) -> str:
    rest = ", ".join(f"{k}={v}" for k, v in settings.items() if k != "class")
    return f"{settings.get('class', '?')}" + (f" ({rest})" if rest else "")


_INSTRUCTION_NOTE = {
    "swapped": "Swapped instructions: each task's goal and instruction, from the init states of the "
    "next task; success is the instructed task's.",
    "blank": "Blank instruction (a control): success is each task's own goal.",
}


def _goals_text(counts: dict[str, Any]) -> str:
    """``"k/n"`` goal predicates met (empty for results without the count)."""
    return f"{counts['goals_met']}/{counts['goals']}" if counts.get("goals") else ""


def markdown_table(summary: dict[str, Any]) -> str:
    """The success table (one row per task, then the suite) as markdown; "goals met" counts, over the
    episodes, the most of the task's goal predicates that held at once (a two-stage task's failed
    episodes that did one stage count 1 of 2)."""
    p = summary["protocol"]
    lines = [
        f"Replan every {p['replan_every']} steps, max {p['max_steps']} steps, {p['settle_steps']} settle steps, "
        f"init states {p['init_states']}, seed {p['seed']}, render mode {p.get('render_mode', 'default')}.",
        *([f"Actor: {_settings_text(summary['actor'])}."] if summary.get("actor") else []),
        *(
            ["Still history: every history frame was the current one (a diagnostic)."]
            if p.get("still_history")
            else []
        ),
        *([_INSTRUCTION_NOTE[p["instruction"]]] if p.get("instruction", "own") != "own" else []),
        *([f"LIBERO-PRO perturbation: {p['perturbation']}."] if p.get("perturbation") else []),
        *(
            [
                f"Speed: {summary['env_steps']} env steps in {summary['wall_time_s']:.0f} s, "
                f"{summary['env_steps_per_s']:.1f} env steps/s end to end ({p.get('num_envs', 1)} env(s))."
            ]
            if "env_steps_per_s" in summary
            else []
        ),
        *(
            [
                f"{summary['faults']} episode(s) hit a simulator fault and count as failures (results.json: fault)."
            ]
            if summary.get("faults")
            else []
        ),
        "",
        "| suite | task | instruction | success | 95% CI | episodes | mean steps | goals met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task, t in summary["tasks"].items():
        lo, hi = t["ci95"]
        said = f'"{t["instruction"]}"' if "instruction" in t else ""
        if t.get("init_states_task", int(task)) != int(task):
            said += f" (init states of task {t['init_states_task']})"
        lines.append(
            f"| {summary['suite']} | {task} | {said} | {100 * t['success_rate']:.1f}% "
            f"| [{100 * lo:.1f}, {100 * hi:.1f}] | {t['episodes']} | {t['mean_steps']:.0f} | {_goals_text(t)} |"
        )
    lo, hi = summary["ci95"]
    lines.append(
        f"| **{summary['suite']}** | all | | **{100 * summary['success_rate']:.1f}%** "
        f"| [{100 * lo:.1f}, {100 * hi:.1f}] | {summary['episodes']} | | {_goals_text(summary)} |"
    )
    return "\n".join(lines) + "\n"
