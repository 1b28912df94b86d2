"""Evaluation-loop throughput: env steps/s of ``stemvla.evaluation`` with and without its speed-ups.

Runs the evaluation's own episode loop, ``run_episodes`` (2 LIBERO workers, receding-horizon policy; the env
start-up is not timed) with a random-init policy of the chosen preset on fixed init states and a
short step limit, so every variant steps the same number of env steps, and prints a table. The
variants add, cumulatively, the three changes of today's loop to torchrl's, and one change that was
tried and not adopted (``docs/envs.md``):

- ``torchrl``: torchrl's ``ParallelEnv`` (the parent spin-waits for the workers and drops to
  ``cores - workers`` torch threads), every camera rendered at every step, reset and settle step;
- ``+ yielding wait``: :class:`stemvla.envs.parallel.YieldingParallelEnv`'s sleep-polling wait;
- ``+ parent threads``: the parent keeps its torch threads for the policy;
- ``+ render gate`` (the evaluation loop today): the wrist camera only at decision steps, only the
  last settle step rendered (``stemvla.envs.render_gate``);
- ``+ env history features`` (tried, not adopted: slower,
  ``docs/results/rendering-and-eval-speed.md``): the env computes the history's VGGT features, one
  new frame per env step, instead of the policy encoding all T frames per decision.

Each variant runs ``--rounds`` times, interleaved with the others (these machines are noisy).

Example:
    python bench/eval_throughput.py                       # small, 4 episodes x 60 steps, replan 2
    python bench/eval_throughput.py --episodes 2 --max-steps 30 --rounds 1
    python bench/eval_throughput.py --render-mode lowpoly  # the default run's render mode
    python bench/eval_throughput.py --render-mode lowpoly --rounds 3 --variants "+ render gate" "+ env history features"
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from collections.abc import Iterator

import torch
from torchrl.envs import ParallelEnv

import stemvla.envs.libero as libero_mod
from stemvla import make_stemvla
from stemvla.configs.train import EvalConfig
from stemvla.envs.parallel import YieldingParallelEnv
from stemvla.evaluation import InferencePolicy, run_episodes

VARIANTS = ("torchrl", "+ yielding wait", "+ parent threads", "+ render gate", "+ env history features")


class _TorchrlThreadsYieldingEnv(YieldingParallelEnv):
    """The yielding wait with torchrl's parent thread count (``cores - workers``)."""

    def __init__(self, *args, **kwargs) -> None:
        ParallelEnv.__init__(self, *args, **kwargs)


@contextlib.contextmanager
def parallel_env_class(name: str) -> Iterator[None]:
    """Make ``make_libero_env`` build the ``ParallelEnv`` class of variant ``name`` (parent side only)."""
    level = VARIANTS.index(name)
    saved = libero_mod.YieldingParallelEnv
    libero_mod.YieldingParallelEnv = {0: ParallelEnv, 1: _TorchrlThreadsYieldingEnv}.get(level, saved)
    try:
        yield
    finally:
        libero_mod.YieldingParallelEnv = saved


def run_once(policy: torch.nn.Module, cfg: EvalConfig, name: str) -> tuple[float, int]:
    """(wall seconds of the evaluation's episode loop, env steps); the env start-up is not timed."""
    from stemvla.envs.chunking import receding_horizon

    threads = torch.get_num_threads()
    ids = list(range(cfg.num_episodes))
    gate = VARIANTS.index(name) >= 3
    features = VARIANTS.index(name) >= 4
    with parallel_env_class(name):
        env = libero_mod.make_libero_env(
            cfg.suite,
            cfg.tasks[0],
            image_size=policy.config.camera_size,
            history=policy.config.history_len,
            init_state_mode="cycle",
            init_state_ids=ids,
            max_episode_steps=cfg.max_steps,
            settle_steps=cfg.settle_steps,
            num_workers=cfg.num_envs,
            render_mode=cfg.render_mode,
            wrist_every=cfg.replan_every if gate else None,
            render_settle_steps=not gate,
            feature_encoder=policy.geometry_encoder if features else None,  # run under no_grad by the env
        )
        actor = receding_horizon(
            InferencePolicy(policy, amp=False),
            replan_interval=cfg.replan_every,
            chunk_size=policy.config.chunk_size,
        )
        try:
            with torch.no_grad():
                t0 = time.perf_counter()
                results = run_episodes(env, actor, ids, cfg.num_envs, cfg, cfg.tasks[0])
                wall = time.perf_counter() - t0
        finally:
            env.close()
    torch.set_num_threads(threads)  # torchrl's ParallelEnv start-up / close() change it
    steps = sum(r.steps for r in results) + cfg.settle_steps * len(results)
    return wall, steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="small")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=60)
    p.add_argument("--replan", type=int, default=2)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument(
        "--render-mode",
        default="fast",
        choices=list(libero_mod.RENDER_MODES),
        help="fast: the mode of the 2026-12-16 table in docs/results/rendering-and-eval-speed.md; "
        "lowpoly: the default run's",
    )
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = make_stemvla(args.model).eval()
    cfg = EvalConfig(
        suite=args.suite,
        tasks=(args.task,),
        num_episodes=args.episodes,
        max_steps=args.max_steps,
        num_envs=2,
        replan_every=args.replan,
        render_mode=args.render_mode,
        num_videos=0,
    )
    print(
        f"# eval_throughput: {args.model}, {args.suite} task {args.task}, {args.episodes} episodes x "
        f"{args.max_steps} steps + {cfg.settle_steps} settle, replan {args.replan}, 2 workers, {args.render_mode} render"
    )
    variants = tuple(v for v in VARIANTS if v in args.variants)
    walls: dict[str, list[float]] = {n: [] for n in variants}
    steps: dict[str, int] = {}
    for r in range(args.rounds):
        order = variants if r % 2 == 0 else tuple(reversed(variants))
        for name in order:
            wall, n = run_once(policy, cfg, name)
            walls[name].append(wall)
            steps[name] = n
            print(f"  round {r} {name}: {wall:.1f} s, {n} env steps", flush=True)
    base = statistics.median(walls[variants[0]])
    print(f"\n| loop | env steps | loop wall s (median) | env steps/s | speed-up vs {variants[0]} |")
    print("|---|---|---|---|---|")
    for name in variants:
        wall = statistics.median(walls[name])
        print(f"| {name} | {steps[name]} | {wall:.1f} | {steps[name] / wall:.2f} | {base / wall:.2f}x |")


if __name__ == "__main__":
    main()
