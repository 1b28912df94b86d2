"""Learnability check of the RL fine-tuning recipe on torchrl's ``ToyVLAEnv`` (tracking mode).

For each actor (DiT, flow): a tiny StemVLA, behaviour-cloned for a few steps on biased demonstrations
(the ``toy`` preset of :mod:`stemvla.configs.rl`), is fine-tuned with DPPO-style PPO on the sparse
success reward; greedy success on held-out targets (a disjoint seed stream, the same targets and
initial noises before and after) is reported with 95% Wilson intervals.

Usage:
    python bench/rl_learnability.py [--actors dit flow] [--seeds 0] [--episodes 400] [key=value ...]

Example:
    >>> cfg = learnability_config("flow", out_dir="/tmp/x")
    >>> cfg.preset, cfg.model.actor, cfg.run.log
    ('toy', 'flow', '')
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from stemvla.configs.rl import RLConfig, rl_config

__all__ = ["learnability_config", "run"]


def learnability_config(actor: str, *, out_dir: str, seed: int = 0, **overrides: Any) -> RLConfig:
    """The ``toy`` preset for ``actor`` writing its run under ``out_dir`` (no CSV logger)."""
    over = {
        "model.actor": actor,
        "run.seed": seed,
        "run.out_dir": out_dir,
        "run.run_name": f"{actor}-seed{seed}",
        "run.log": "",
        "run.threads": 1,
        "eval.every": 0,
    }
    over.update(overrides)
    return rl_config("toy", **over)


def run(actors: list[str], seeds: list[int], out_dir: str, **overrides: Any) -> list[dict[str, Any]]:
    from stemvla.recipes.online_finetune import train

    rows = []
    for actor in actors:
        for seed in seeds:
            cfg = learnability_config(actor, out_dir=out_dir, seed=seed, **overrides)
            t0 = time.time()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                summary = train(cfg)
            b, a = summary["before"], summary["after"]
            row = {
                "actor": actor,
                "seed": seed,
                "iterations": summary["iterations"],
                "before": b["success"],
                "before_ci95": [round(x, 3) for x in b["ci95"]],
                "after": a["success"],
                "after_ci95": [round(x, 3) for x in a["ci95"]],
                "episodes": b["n"],
                "wall_s": round(time.time() - t0, 1),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actors", nargs="+", default=["dit", "flow"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--out", default="runs/rl_learnability")
    args, rest = parser.parse_known_args(argv)
    from stemvla.recipes.online_finetune import _parse_value

    overrides = {k: _parse_value(v) for k, v in (a.split("=", 1) for a in rest)}
    overrides.setdefault("eval.episodes", args.episodes)
    torch.set_num_threads(1)
    rows = run(args.actors, args.seeds, args.out, **overrides)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "results.json").write_text(json.dumps(rows, indent=2))
    print("| actor | seed | iterations | greedy success before [95% CI] | after [95% CI] | wall s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['actor']} | {r['seed']} | {r['iterations']} | {r['before']:.3f} {r['before_ci95']} | "
            f"{r['after']:.3f} {r['after_ci95']} | {r['wall_s']} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
