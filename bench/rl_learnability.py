"""Learnability check of the RL fine-tuning recipe on torchrl's ``ToyVLAEnv`` (tracking mode).

For each actor (DiT, flow): a tiny StemVLA, behaviour-cloned for a few steps on biased demonstrations
(the ``toy`` preset of :mod:`stemvla.configs.rl`), is fine-tuned with DPPO-style PPO on the sparse
success reward; greedy success on held-out targets (a disjoint seed stream, the same targets and
initial noises before and after) is reported with 95% Wilson intervals.

With ``--diagnose`` it also decomposes the greedy first action's error on 256 states, before and
after: the mean error (bias), the per-state mean error averaged over states, the spread over 16 draws
of the initial noise ``x_K`` for the same state, and the one-step hit rate (within the tolerance).

Usage:
    python bench/rl_learnability.py [--actors dit flow] [--seeds 0] [--episodes 400] [--diagnose] [key=value ...]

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


@torch.no_grad()
def greedy_error_stats(policy: torch.nn.Module, cfg: RLConfig, *, states: int = 256, draws: int = 16) -> dict:
    """Error of the greedy first action to the target on toy-demo states (fixed seed): bias, per-state
    error, spread over ``x_K`` draws, one-step hit rate. The chunk repeats the target, so the first
    action stands for it."""
    from stemvla import keys
    from stemvla.modules.actors import ChainActor
    from stemvla.objectives.rl import encode_latents
    from stemvla.rl.toy import toy_demos

    td = toy_demos(cfg, states, torch.Generator().manual_seed(777))
    target = td.get(keys.STATE)[:, cfg.env.toy_action_dim :]
    was_training = policy.training
    policy.eval()
    cond = encode_latents(policy, td)
    greedy = ChainActor(policy.actor, x0_clip=cfg.model.flow_x0_clip)
    first = torch.stack(
        [greedy.sample(cond, deterministic=True, seed=s)["chunk"][:, 0] for s in range(draws)], 1
    )
    policy.train(was_training)
    err = first - target[:, None]  # [states, draws, A]
    return {
        "bias": [round(float(x), 3) for x in err.mean((0, 1))],
        "state_err": round(float(err.mean(1).abs().mean()), 3),
        "spread_xK": round(float(first.std(1).mean()), 3),
        "hit": round(float((err.abs().amax(-1) < cfg.env.toy_success_tol).float().mean()), 3),
    }


def diagnose(cfg: RLConfig, summary: dict) -> dict:
    """:func:`greedy_error_stats` of the starting policy (rebuilt with the run's seed, checked to give
    the run's "before" success) and of the fine-tuned one (its final checkpoint)."""
    from stemvla import training as common
    from stemvla.modules.actors import ChainActor
    from stemvla.rl import build_policy, configure_actor, evaluate

    common.seed_everything(cfg.run.seed)
    before = build_policy(cfg)
    greedy = before.with_actor(ChainActor(before.actor, x0_clip=cfg.model.flow_x0_clip).greedy())
    again = evaluate(cfg, greedy)["success"]
    if again != summary["before"]["success"]:
        raise RuntimeError(
            f"rebuilt start policy gives {again}, the run started at {summary['before']['success']}"
        )
    after = common.load_policy(summary["checkpoint"])
    configure_actor(after.actor, cfg)
    return {"before": greedy_error_stats(before, cfg), "after": greedy_error_stats(after, cfg)}


def run(
    actors: list[str], seeds: list[int], out_dir: str, *, diagnose_runs: bool = False, **overrides: Any
) -> list[dict[str, Any]]:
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
            if diagnose_runs:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    row["diagnosis"] = diagnose(cfg, summary)
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actors", nargs="+", default=["dit", "flow"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--out", default="runs/rl_learnability")
    parser.add_argument("--diagnose", action="store_true", help="greedy error decomposition before/after")
    args, rest = parser.parse_known_args(argv)
    from stemvla.recipes.online_finetune import parse_overrides

    bad = [a for a in rest if "=" not in a or a.startswith("-")]
    if bad:
        parser.error(f"unrecognized arguments {bad}: overrides are key=value (e.g. train.iterations=80)")
    overrides = parse_overrides(rest)
    overrides.setdefault("eval.episodes", args.episodes)
    torch.set_num_threads(1)
    rows = run(args.actors, args.seeds, args.out, diagnose_runs=args.diagnose, **overrides)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "results.json").write_text(json.dumps(rows, indent=2))
    print("| actor | seed | iterations | greedy success before [95% CI] | after [95% CI] | wall s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['actor']} | {r['seed']} | {r['iterations']} | {r['before']:.3f} {r['before_ci95']} | "
            f"{r['after']:.3f} {r['after_ci95']} | {r['wall_s']} |"
        )
    if args.diagnose:
        print("\n| actor | seed | when | bias (per dim) | per-state error | spread over x_K | one-step hit |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            for when in ("before", "after"):
                d = r["diagnosis"][when]
                print(
                    f"| {r['actor']} | {r['seed']} | {when} | {d['bias']} | {d['state_err']} | "
                    f"{d['spread_xK']} | {d['hit']} |"
                )


if __name__ == "__main__":
    main(sys.argv[1:])
