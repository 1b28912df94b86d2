"""RL fine-tuning in LIBERO from an offline_bc checkpoint: held-out greedy success before and after.

Runs :mod:`stemvla.recipes.online_finetune` (``libero`` preset) on the task the checkpoint was trained
on, trains on init states ``eval_init_states..49`` and evaluates greedily on ``0..eval_init_states-1``
with offline evaluation's protocol, then prints one table: held-out success before / after with 95%
Wilson intervals, training-rollout success (stochastic sampler) over the first and last quarter of
the iterations, iterations, episodes collected, wall time.

Profiles (``--profile``), each a set of recipe overrides (more can follow as ``key=value``):

- ``cpu``: the budget measured in docs/results/rl.md on the 2-core CI machine (16 iterations, 2 process
  workers, 20 held-out init states; about an hour);
- ``cpu-paired``: the protocol of a 3-hour CPU run: 20 held-out init states x 5 evaluation seeds
  = 100 paired episodes before and after (exact McNemar test in the table), 150 iterations;
- ``cpu-grpo``: the same protocol with GRPO instead of PPO+GAE (groups of 4 episodes from one
  training init state, only groups with both outcomes trained on, no critic), 50 iterations, two
  videos of the before and after evaluations;
- ``gpu``: a longer run for a machine with a GPU and ~16 cores (learner and policy inference on
  ``cuda``, 14 simulator workers, 200 iterations, evaluation every 25). Untested: no GPU was
  available when it was written.

Usage:
    python bench/rl_libero.py --init-from runs/offline_bc/default [--profile cpu|cpu-paired|cpu-grpo|gpu] [key=value ...]

Example:
    >>> sorted(PROFILES)
    ['cpu', 'cpu-grpo', 'cpu-paired', 'gpu']
    >>> PROFILES["gpu"]["run.device"]
    'cuda'
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["PROFILES", "rollout_success", "run"]

_COMMON: dict[str, Any] = {
    "model.rl_eta": 0.0,  # DDIM eta=0 + the 0.1 std floor (eta=1 explored too wildly on the toy env)
    "env.eval_init_states": 20,
    "eval.episodes": 20,
    "train.critic_warmup": 2,
}
_PAIRED: dict[str, Any] = {**_COMMON, "eval.seeds": 5, "eval.every": 0, "train.save_every": 5}
PROFILES: dict[str, dict[str, Any]] = {
    "cpu": {**_COMMON, "train.iterations": 16, "train.save_every": 4, "eval.every": 0},
    "cpu-paired": {**_PAIRED, "train.iterations": 150},
    "cpu-grpo": {  # critic-free: groups of 4 episodes on one training init state, mixed groups only
        **_PAIRED,
        "eval.num_videos": 2,
        "algo.advantage": "grpo",
        "algo.grpo_size": 4,
        "algo.grpo_mixed_only": True,
        "train.critic_warmup": 0,
        "train.iterations": 50,
    },
    "gpu": {
        **_COMMON,
        "run.device": "cuda",
        "env.num_workers": 14,
        "eval.num_envs": 10,
        "train.iterations": 200,
        "train.minibatch": 256,
        "train.save_every": 10,
        "eval.every": 25,
    },
}


def rollout_success(metrics_file: Path) -> list[tuple[int, float, float]]:
    """``(iteration, episodes, success rate)`` of the training rollouts, from ``metrics.jsonl``."""
    rows = []
    for line in metrics_file.read_text().splitlines():
        rec = json.loads(line)
        if "rollout/episodes" in rec:
            rows.append((int(rec["step"]), float(rec["rollout/episodes"]), float(rec["rollout/success"])))
    return rows


def _pooled(rows: list[tuple[int, float, float]]) -> str:
    eps = sum(e for _, e, _ in rows)
    wins = sum(e * s for _, e, s in rows if s == s)  # NaN when an iteration finished no episode
    return f"{wins / eps:.2f} ({int(round(wins))}/{int(eps)})" if eps else "-"


def run(init_from: str, profile: str, out_dir: str, **overrides: Any) -> dict[str, Any]:
    from stemvla import training
    from stemvla.configs.rl import rl_config
    from stemvla.recipes.online_finetune import train

    bc = training.read_checkpoint_config(init_from)["train"]
    over = {
        "model.init_from": init_from,
        "env.task_suite": bc["eval"]["suite"],
        "env.task_id": int(bc["eval"]["tasks"][0]),
        "env.render_mode": bc["eval"]["render_mode"],
        "algo.num_exec_steps": int(bc["eval"]["replan_every"]),
        "run.out_dir": out_dir,
        **PROFILES[profile],
    }
    over.update(overrides)
    cfg = rl_config("libero", **over)
    t0 = time.time()
    summary = train(cfg)
    summary["wall_s"] = round(time.time() - t0, 1)
    summary["rollouts"] = rollout_success(Path(summary["run_dir"]) / "metrics.jsonl")
    summary["overrides"] = over
    return summary


def _ci(result: dict[str, Any]) -> str:
    return f"[{result['ci95'][0]:.2f}, {result['ci95'][1]:.2f}]"


def _paired(p: dict[str, Any] | None) -> str:
    return "n/a" if p is None else f"{p['before_only']} / {p['after_only']}, p = {p['p_value']:.3g}"


def table(summary: dict[str, Any]) -> str:
    b, a, rows = summary["before"], summary["after"], summary["rollouts"]
    q = max(1, len(rows) // 4)
    return "\n".join(
        [
            "| held-out before [95% CI] | held-out after [95% CI] | rollout success, first / last quarter "
            "| paired: before only / after only, McNemar p | iterations | episodes | wall min |",
            "|---|---|---|---|---|---|---|",
            f"| {b['success']:.2f} ({b['successes']}/{b['n']}) {_ci(b)} | "
            f"{a['success']:.2f} ({a['successes']}/{a['n']}) {_ci(a)} | "
            f"{_pooled(rows[:q])} / {_pooled(rows[-q:])} | {_paired(summary.get('paired'))} | {summary['iterations']} | "
            f"{int(sum(e for _, e, _ in rows))} | {summary['wall_s'] / 60:.1f} |",
        ]
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init-from", required=True, help="offline_bc run dir or checkpoint")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="cpu")
    parser.add_argument("--out", default="runs/rl_libero")
    args, rest = parser.parse_known_args(argv)
    from stemvla.recipes.online_finetune import parse_overrides

    overrides = parse_overrides(rest)
    summary = run(args.init_from, args.profile, args.out, **overrides)
    Path(summary["run_dir"], "bench_rl_libero.json").write_text(json.dumps(summary, indent=2))
    print(table(summary))


if __name__ == "__main__":
    main(sys.argv[1:])
