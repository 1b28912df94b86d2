"""A torchrl ``ParallelEnv`` whose parent process sleeps, instead of spinning, while its workers step.

torchrl 0.15's ``ParallelEnv._wait_for_workers`` spin-polls shared-memory "done" flags with no pause
(``batched_envs.py``: "no syscalls on the fast path"). That is the right call when there are spare
cores; on a 2-core machine with 2 LIBERO workers the spinning parent takes one of the two cores
away from the workers' physics and Mesa rendering for the whole step. cProfile of the evaluation
loop (2 workers, 100 steps): 21.7 of its 28.1 s were that wait's own, busy, time; the gain is
measured by ``bench/eval_throughput.py`` (``docs/envs.md``). This class polls the same flags with a
short sleep between checks; everything else (buffers, partial steps, resets, error handling) is
torchrl's.

torchrl also sets the parent's torch threads to ``cores - num_workers`` (1 on 2 cores) when the
workers start. In a synchronous env loop the workers idle while the parent runs the policy, so this
class keeps the parent's thread count unless ``num_threads`` is given (the `small` policy's batch-2
decision: 113 ms on 1 thread vs 70 ms on 2).

Example:
    >>> from torchrl.envs import GymEnv  # doctest: +SKIP
    >>> env = YieldingParallelEnv(2, lambda: GymEnv("Pendulum-v1"))  # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import torch
from torchrl.envs import ParallelEnv

__all__ = ["YieldingParallelEnv"]


class YieldingParallelEnv(ParallelEnv):
    """``ParallelEnv`` that waits for its workers with ``time.sleep(poll_interval)`` between flag checks.

    ``poll_interval`` (seconds, class attribute) bounds the extra latency per step; 0.2 ms is under
    0.2% of a LIBERO step (~100 ms) and costs the parent a negligible share of a core.
    """

    poll_interval: float = 2e-4

    def __init__(self, *args: Any, num_threads: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, num_threads=num_threads or torch.get_num_threads(), **kwargs)

    def _wait_for_workers(self, workers_range: Sequence[int]) -> None:
        if not self._use_buffers:  # torchrl blocks on the pipes here already
            return super()._wait_for_workers(workers_range)
        flags, index = self._shm_done_flags, self._worker_indices
        timeout = self.BATCHED_PIPE_TIMEOUT
        t0 = last_health_check = time.monotonic()
        while not all(flags[index[i]] for i in workers_range):
            time.sleep(self.poll_interval)
            now = time.monotonic()
            if now - last_health_check < 1.0:
                continue
            last_health_check = now
            if now - t0 > timeout:
                raise RuntimeError(
                    f"Failed to run all workers within the {timeout} sec time limit. This threshold "
                    "can be increased via the BATCHED_PIPE_TIMEOUT env variable."
                )
            for i in workers_range:
                if not flags[index[i]] and not self._workers[i].is_alive():
                    try:
                        self._shutdown_workers()
                    finally:
                        raise RuntimeError(f"Cannot proceed, worker {i} dead.")
        for i in workers_range:
            flags[index[i]] = 0
