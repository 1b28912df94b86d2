"""Success rate of the scripted LIBERO expert per task over the benchmark's fixed init states.

Physics only (no cameras), within the standard per-suite step limits; prints a markdown table. Episode
``i`` seeds ``np.random`` with ``i`` before its reset (LIBERO re-places fixtures at every reset).

Example:
    nice -n 10 /work/venv/bin/python bench/expert_success.py --suites libero_object libero_spatial
    /work/venv/bin/python bench/expert_success.py --suites libero_goal --tasks 3 4 --num-inits 10
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

import numpy as np

from stemvla.envs.expert import (
    SUITE_MAX_STEPS,
    get_benchmark,
    load_init_states,
    make_expert_env,
    run_expert_episode,
)


def task_success(
    suite: str, task_id: int, num_inits: int, verbose: bool = False, action_noise: float = 0.0
) -> dict:
    """Run the expert on the first ``num_inits`` init states of one task; return counts and timings.
    ``action_noise``: DART noise on the executed arm command (as ``generate_demos --action-noise``),
    episode ``i`` seeded with ``i``."""
    t0 = time.time()
    try:
        env = make_expert_env(suite, task_id)
    except Exception as err:  # noqa: BLE001 - a task that does not build is reported, not fatal
        return {"error": f"env build failed: {err}"}
    inits = load_init_states(suite, task_id)[:num_inits]
    successes, lengths, failed_phases = 0, [], Counter()
    try:
        for i, state in enumerate(inits):
            # reset() re-places fixtures (cabinet, stove) from np.random: seed it so each row is reproducible
            np.random.seed(i)
            result = run_expert_episode(
                env, state, SUITE_MAX_STEPS[suite], action_noise=action_noise, noise_seed=i
            )
            successes += result.success
            if result.success:
                lengths.append(result.num_steps)
            else:
                failed_phases[result.phases[-1] if result.phases else "?"] += 1
                if verbose:
                    print(
                        f"  {suite} task {task_id} init {i}: failed in {result.phases[-1:]}", file=sys.stderr
                    )
    except NotImplementedError as err:
        return {"error": str(err)}
    finally:
        env.close()
    return {
        "successes": successes,
        "episodes": len(inits),
        "mean_len": float(np.mean(lengths)) if lengths else float("nan"),
        "failed_phases": dict(failed_phases),
        "seconds": time.time() - t0,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suites", nargs="+", default=["libero_object", "libero_spatial"])
    parser.add_argument("--tasks", nargs="*", type=int, default=None, help="task ids (default: all)")
    parser.add_argument("--num-inits", type=int, default=50, help="init states per task (first N)")
    parser.add_argument("--verbose", action="store_true", help="print each failed episode to stderr")
    parser.add_argument(
        "--action-noise", type=float, default=0.0, help="DART noise std on the executed arm command"
    )
    args = parser.parse_args(argv)

    print("| suite | task | name | success | mean steps (successes) | step limit | failed in |")
    print("|---|---|---|---|---|---|---|")
    for suite in args.suites:
        bench = get_benchmark(suite)
        total_s = total_n = 0
        for task_id in args.tasks if args.tasks is not None else range(bench.n_tasks):
            name = bench.get_task(task_id).name
            r = task_success(suite, task_id, args.num_inits, args.verbose, args.action_noise)
            if "error" in r:
                print(f"| {suite} | {task_id} | {name} | n/a | | {SUITE_MAX_STEPS[suite]} | {r['error']} |")
                continue
            total_s, total_n = total_s + r["successes"], total_n + r["episodes"]
            fails = ", ".join(f"{k} {v}" for k, v in r["failed_phases"].items())
            print(
                f"| {suite} | {task_id} | {name} | {r['successes']}/{r['episodes']} | {r['mean_len']:.0f} "
                f"| {SUITE_MAX_STEPS[suite]} | {fails} |",
                flush=True,
            )
        if total_n:
            print(
                f"| {suite} | all | | {total_s}/{total_n} ({100 * total_s / total_n:.1f}%) | | | |",
                flush=True,
            )


if __name__ == "__main__":
    main()
