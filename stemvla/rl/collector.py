"""The torchrl collector of an RL run: :func:`make_collector` builds it for the configured backend,
and :class:`SeededCollection` draws batches from it that a resumed run can reproduce and a dying
simulator cannot stop: each iteration's collection is seeded from ``(seed, iteration)``, and a
collection that raises (a worker process killed, MuJoCo raising on an unstable state) is discarded and
collected again on a rebuilt collector.

Why re-seed instead of saving the envs: torchrl's ``Collector`` does not save runtime env state (its
``load_state_dict`` says so) and a LIBERO worker's MuJoCo state cannot travel through a checkpoint.
Seeded from ``(seed, iteration)`` and reset (``Collector.reset``) before each batch, what iteration
``i`` collects depends only on the weights and ``i``, so a run resumed at ``i`` collects what an
uninterrupted one would have collected there.

Example:
    >>> iteration_seed(0, 3) == iteration_seed(0, 3) != iteration_seed(0, 4)
    True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from stemvla.configs.rl import RLConfig
from stemvla.rl.envs import make_env_factory
from stemvla.training import RunError, resolve_device

__all__ = [
    "MAX_FAULTS_IN_A_ROW",
    "CollectionFault",
    "SeededCollection",
    "dead_workers",
    "fault_reason",
    "iteration_seed",
    "make_collector",
]

# A rebuilt collector that fails again this many times in a row is a broken setup, not a passing
# fault (as evaluate.MAX_FAULTS_IN_A_ROW): the run stops in one line instead of retrying for ever.
MAX_FAULTS_IN_A_ROW = 3


def make_collector(cfg: RLConfig, policy: nn.Module) -> Any:
    """torchrl ``Collector`` over ``env.num_workers`` workers with the configured backend.

    Example:
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from stemvla.configs.rl import rl_config
        >>> cfg = rl_config("quick", **{"env.toy_envs": 2, "env.max_decisions": 2})
        >>> collector = make_collector(cfg, RandomPolicy(make_env_factory(cfg)().action_spec))
        >>> next(iter(collector)).numel()  # toy_envs x max_decisions decisions
        4
        >>> collector.shutdown()
    """
    from torchrl.collectors import Collector

    e = cfg.env
    per_worker = (e.toy_envs if e.kind == "toy" else 1) * e.max_decisions
    frames = per_worker * e.num_workers
    common_kw: dict[str, Any] = dict(frames_per_batch=frames, total_frames=-1)
    device = resolve_device(cfg.run.device)
    if device.type != "cpu":  # envs on the CPU, the policy where the learner is, batches back on the CPU
        common_kw.update(policy_device=device, env_device="cpu", storing_device="cpu")
    if e.backend == "direct":
        if e.num_workers != 1:
            raise ValueError("env.backend='direct' runs one worker; use 'process' for env.num_workers > 1")
        return Collector(make_env_factory(cfg)(), policy, auto_register_policy_transforms=False, **common_kw)
    factories = [make_env_factory(cfg, worker=i) for i in range(e.num_workers)]
    if e.backend == "process":
        from torchrl.weight_update import SharedMemWeightSyncScheme

        return Collector(
            factories,
            policy,
            backend="process",
            num_collectors=e.num_workers,
            sync=True,
            auto_register_policy_transforms=False,
            # workers keep a private copy that only update_policy_weights_() (after each PPO update)
            # replaces, so no rollout reads half-updated weights (torchrl's default from v0.16)
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common_kw,
        )
    if e.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as err:
            raise ImportError(
                "env.backend='ray' needs `pip install ray` and a cluster (see docs/rl.md)"
            ) from err
        return Collector(
            factories,
            policy,
            backend="ray",
            num_collectors=e.num_workers,
            sync=True,  # on-policy: every batch comes from the weights of the last update
            ray_init_config={"address": e.ray_address, "ignore_reinit_error": True},
            remote_configs={"num_cpus": 1, "memory": int(e.ray_worker_memory_gb * 1024**3)},
            # RayCollector stops at total_frames and reads -1 as "none at all", not "endless"
            **{**common_kw, "total_frames": frames * (cfg.train.iterations + 1)},
        )
    raise ValueError(f"env.backend must be 'direct', 'process' or 'ray', got {e.backend!r}")


def iteration_seed(seed: int, iteration: int, attempt: int = 0) -> int:
    """A 31-bit seed for one iteration's collection (``attempt`` > 0: its retry after a fault, so a
    fault that the seed provokes is not replayed), from numpy's ``SeedSequence`` (well mixed, stable
    across platforms and Python's hash randomisation).

    Example:
        >>> iteration_seed(0, 0), iteration_seed(0, 0, attempt=1) != iteration_seed(0, 0)
        (1484405855, True)
    """
    return int(np.random.SeedSequence([int(seed), int(iteration), int(attempt)]).generate_state(1)[0] >> 1)


@dataclass
class CollectionFault:
    """A collection that raised: the iteration, the one-line reason and the episodes it cut short."""

    iteration: int
    reason: str
    episodes: int
    attempts: list[str] = field(default_factory=list)


def fault_reason(exc: BaseException) -> str:
    r"""One line: the exception's type and first line. The outer exception, not its cause: torchrl's
    "worker 0 (exit code -9)" wraps an error about closing the dead process.

    Example:
        >>> fault_reason(RuntimeError("At least one process failed: worker 0 (exit code -9).\nmore"))
        'RuntimeError: At least one process failed: worker 0 (exit code -9).'
    """
    first = (str(exc).strip().splitlines() or [""])[0][:200]
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def dead_workers(collector: Any) -> list[str]:
    """``"worker <i> (exit code <c>)"`` for each process worker of ``collector`` that has died.

    torchrl names the dead worker in its error, unless closing the others raced with their exit
    (then it raises ``ValueError: Cannot close a process while it is still running``).
    """
    found = []
    for i, proc in enumerate(getattr(collector, "procs", None) or []):
        try:
            if not proc.is_alive():
                found.append(f"worker {i} (exit code {proc.exitcode})")
        except ValueError:  # a process object torchrl already closed
            continue
    return found


class SeededCollection:
    """One batch per :meth:`collect` call from ``make_collector()``'s collector, seeded per iteration.

    Args:
        make_collector: builds the torchrl ``Collector``; called again after a fault.
        seed: the run's seed.
        running_episodes: episodes running at any time (workers x envs), the count a fault cuts short.
        seeded: re-seed torch and the collector's envs from :func:`iteration_seed` and reset the envs
            before each batch (each batch starts new episodes).
            ``False`` (GRPO, whose groups span batches) collects as torchrl does.
        max_faults_in_a_row: consecutive faults after which :meth:`collect` raises a one-line
            :class:`~stemvla.training.RunError`.

    Example:
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import ToyVLAEnv
        >>> from torchrl.envs.utils import RandomPolicy
        >>> env = lambda: ToyVLAEnv(batch_size=[2], seed=0)
        >>> make = lambda: Collector(env(), RandomPolicy(env().action_spec), frames_per_batch=4, total_frames=-1)
        >>> a, _ = SeededCollection(make, 0, running_episodes=2).collect(5)
        >>> b, _ = SeededCollection(make, 0, running_episodes=2).collect(5)
        >>> bool((a["action"] == b["action"]).all())
        True
    """

    def __init__(
        self,
        make_collector: Callable[[], Any],
        seed: int,
        *,
        running_episodes: int,
        seeded: bool = True,
        max_faults_in_a_row: int = MAX_FAULTS_IN_A_ROW,
        log: Callable[[str], None] = print,
    ) -> None:
        self.make_collector, self.seed, self.seeded = make_collector, int(seed), seeded
        self.running_episodes, self.max_faults_in_a_row, self.log = running_episodes, max_faults_in_a_row, log
        self.collector: Any = None
        self._batches: Any = None

    def collect(self, iteration: int) -> tuple[TensorDictBase, CollectionFault | None]:
        """The batch of ``iteration`` and, when some tries failed before it, what they hit."""
        fault: CollectionFault | None = None
        for attempt in range(self.max_faults_in_a_row + 1):
            if self.collector is None:
                self.collector = self.make_collector()
                self._batches = iter(self.collector)
            try:
                if self.seeded:  # set_seed talks to the workers: a dead one fails here already
                    s = iteration_seed(self.seed, iteration, attempt)
                    torch.manual_seed(s)  # the in-process policy's noise (workers seed theirs in set_seed)
                    self.collector.set_seed(s)
                    # reset in place (Collector.reset); reset_at_each_iter replaces the carrier's entries
                    # and LIBERO's instruction then stacks with two devices (cpu and None)
                    self.collector.reset()
                return next(self._batches), fault
            except StopIteration:
                raise
            except Exception as exc:  # a simulator (or its worker) failed inside the collector
                reason = fault_reason(exc)
                dead = dead_workers(self.collector)
                if dead and not all(d in reason for d in dead):
                    reason = f"{', '.join(dead)} dead; {reason}"
                if fault is None:
                    fault = CollectionFault(iteration, reason, 0)
                fault.attempts.append(reason)
                fault.episodes += self.running_episodes
                self.log(
                    f"[stemvla] iteration {iteration}: collection failed ({reason}); its batch is "
                    f"discarded, {self.running_episodes} running episode(s) count as faulted; rebuilding "
                    "the collector"
                )
                self.shutdown()
        raise RunError(
            f"iteration {iteration}: the collection failed {self.max_faults_in_a_row + 1} times in a row, "
            f"each on a rebuilt collector ({fault.reason if fault else 'unknown'}); stopping the run"
        )

    def update_policy_weights_(self) -> None:
        """Push the learner's weights to the workers (torchrl's weight sync). A worker that died
        between two batches makes the push fail: the collector is dropped, and the next
        :meth:`collect` builds one from the learner's weights (no episode was running)."""
        if self.collector is None:
            return
        try:
            self.collector.update_policy_weights_()
        except Exception as exc:
            self.log(f"[stemvla] weight push failed ({fault_reason(exc)}); rebuilding the collector")
            self.shutdown()

    def shutdown(self) -> None:
        """Close the collector; a dead worker's pipe must not hide the fault that killed it."""
        collector, self.collector, self._batches = self.collector, None, None
        if collector is None:
            return
        try:
            collector.shutdown(timeout=10, raise_on_error=False)
        except Exception:  # torchrl's shutdown can still raise on a broken pipe
            pass
