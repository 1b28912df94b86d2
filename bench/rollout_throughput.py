"""Rollout throughput of the online_finetune collector: chunk decisions/s and env steps/s.

Builds the recipe's torchrl ``Collector`` (``direct`` backend for 1 worker, ``process`` for more)
over LIBERO workers (``env=libero``) or the batched toy env (``env=toy``), with a fresh ``tiny``
StemVLA and the stochastic RL sampler (10 denoising steps, chain log-probs), and times whole
collector batches after one warm-up batch. Env steps are read from the recipe's inner step counter
(actions sent to the simulator; a LIBERO chunk stops at success, the batched toy env also counts
the masked steps of finished envs).

Usage:
    python bench/rollout_throughput.py [--env libero] [--workers 1 2] [--batches 3] [--image 64]

Example:
    >>> cfg = throughput_config("toy", workers=1, image=32)
    >>> cfg.env.kind, cfg.env.backend
    ('toy', 'direct')
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from typing import Any

import torch

from stemvla.configs.rl import RLConfig, rl_config

__all__ = ["measure", "throughput_config"]


def throughput_config(env: str, *, workers: int, image: int, decisions: int = 8) -> RLConfig:
    over: dict[str, Any] = {
        "env.kind": env,
        "env.num_workers": workers,
        "env.backend": "direct" if workers == 1 else "process",
        "env.max_decisions": decisions,
        "model.toy_bc_steps": 0,
        "run.log": "",
    }
    if env == "libero":
        over.update(
            {
                "model.preset": "tiny",
                "model.overrides": {"camera_size": image},
                "env.task_suite": "libero_object",
            }
        )
    return rl_config("toy" if env == "toy" else "libero", **over)


def measure(cfg: RLConfig, batches: int) -> dict[str, Any]:
    from stemvla.modules.actors import ChainActor
    from stemvla.rl import ENV_STEPS, build_policy, executed_prefix, make_collector

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = build_policy(cfg)
    rollout = executed_prefix(policy.with_actor(ChainActor(policy.actor)), cfg)
    t_build = time.time()
    collector = make_collector(cfg, rollout)
    chunk = policy.config.chunk_size
    it = iter(collector)
    try:
        next(it)  # warm-up: worker start, first resets
        startup = time.time() - t_build
        decisions = env_steps = 0
        t0 = time.time()
        for _ in range(batches):
            batch = next(it)
            decisions += batch.numel()
            ran = batch.get(("next", ENV_STEPS)) - batch.get(ENV_STEPS)
            env_steps += int(ran.sum())
            collector.update_policy_weights_()
        wall = time.time() - t0
    finally:
        collector.shutdown()
    return {
        "env": cfg.env.kind,
        "workers": cfg.env.num_workers,
        "backend": cfg.env.backend,
        "image": policy.config.camera_size,
        "chunk": chunk,
        "executed": min(chunk, cfg.algo.num_exec_steps or chunk),
        "render": cfg.env.render_mode if cfg.env.kind == "libero" else "-",
        "decisions": decisions,
        "decisions_per_s": round(decisions / wall, 2),
        "env_steps_per_s": round(env_steps / wall, 1),
        "startup_s": round(startup, 1),
        "wall_s": round(wall, 1),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="libero", choices=["libero", "toy"])
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--image", type=int, default=64)
    parser.add_argument("--decisions", type=int, default=8, help="decisions per worker per batch")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for w in args.workers:
        row = measure(
            throughput_config(args.env, workers=w, image=args.image, decisions=args.decisions), args.batches
        )
        print(json.dumps(row), flush=True)
        rows.append(row)
    print(
        "| env | workers | backend | image | render | actions/decision | decisions/s | env steps/s | start-up s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['env']} | {r['workers']} | {r['backend']} | {r['image']} | {r['render']} | {r['executed']} | "
            f"{r['decisions_per_s']} | {r['env_steps_per_s']} | {r['startup_s']} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
