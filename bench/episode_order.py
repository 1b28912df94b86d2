"""Success of each evaluated episode against the episode that ran before it in the same env worker.

``evaluate`` deals a task's init states round-robin over ``num_envs`` workers (``cycle`` order), so
with 2 workers init state ``k`` runs right after ``k - 2`` in the same simulator. An episode that
depends on its predecessor (state kept by a soft reset) shows up here as success rates that differ
between "first in its worker", "after a success" and "after a failure". Prints a markdown table.

Example:
    python bench/episode_order.py docs/results/ablation-default/*.eval.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def order_counts(results: dict) -> dict[str, tuple[int, int]]:
    """``{"first": (successes, n), "after_success": ..., "after_failure": ...}`` over every task.

    Example:
        >>> r = {"protocol": {"num_envs": 1}, "episodes_detail": [
        ...     {"task_id": 0, "init_state_id": i, "success": s} for i, s in enumerate([1, 0, 1, 1])]}
        >>> order_counts(r)
        {'first': (1, 1), 'after_success': (1, 2), 'after_failure': (1, 1)}
    """
    workers = int((results.get("protocol") or {}).get("num_envs", 1))
    by_task: dict[int, list[dict]] = {}
    for e in results["episodes_detail"]:
        by_task.setdefault(int(e["task_id"]), []).append(e)
    counts = {"first": [0, 0], "after_success": [0, 0], "after_failure": [0, 0]}
    for episodes in by_task.values():
        episodes = sorted(episodes, key=lambda e: e["init_state_id"])
        for w in range(workers):
            previous = None
            for e in episodes[w::workers]:
                key = "first" if previous is None else ("after_success" if previous else "after_failure")
                counts[key][0] += bool(e["success"])
                counts[key][1] += 1
                previous = bool(e["success"])
    return {k: (s, n) for k, (s, n) in counts.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", type=Path, help="results.json / *.eval.json files of evaluate")
    args = p.parse_args()
    print("| results | workers | first in its worker | after a success | after a failure |")
    print("|---|---|---|---|---|")
    for path in args.results:
        r = json.loads(path.read_text())
        c = order_counts(r)
        cells = " | ".join(f"{s}/{n}" for s, n in (c["first"], c["after_success"], c["after_failure"]))
        print(f"| {path.stem} | {(r.get('protocol') or {}).get('num_envs', 1)} | {cells} |")


if __name__ == "__main__":
    main()
