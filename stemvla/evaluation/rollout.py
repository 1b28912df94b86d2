"""The episodes of one task in LIBERO: the env is built, stepped and, after a simulator fault,
rebuilt for the init states left; one :class:`EpisodeResult` per episode.

Example:
    >>> EpisodeResult("libero_object", 0, 3, True, 120, 41.5).fault is None
    True
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from stemvla import keys
from stemvla.configs.train import EvalConfig
from stemvla.evaluation.inference import InferencePolicy
from stemvla.evaluation.protocol import max_steps_for, task_protocol
from stemvla.training.errors import RunError

__all__ = ["MAX_FAULTS_IN_A_ROW", "EpisodeResult", "SimulatorFault", "rollout_task", "run_episodes"]


@dataclass
class EpisodeResult:
    """One episode: its task and init state, whether it succeeded, and how many env steps it ran."""

    suite: str
    task_id: int
    init_state_id: int
    success: bool
    steps: int
    action_checksum: float  # sum of |executed actions|: same checkpoint + seed => same value
    fault: str | None = None  # the simulator failed in this episode (why); it counts as a failure
    # the most of the task's goal predicates that held at once during the episode, and how many it has
    # (0 / 0 from an env without keys.GOALS_MET): a failed two-stage episode that did its first stage
    goals_met: int = 0
    num_goals: int = 0


class SimulatorFault(RuntimeError):
    """The env failed during :func:`run_episodes` (a worker process died, MuJoCo raised on an unstable
    state, a step timed out). ``results`` holds the episodes finished before it plus the faulted ones
    (``fault`` set, ``success=False``); ``remaining`` the init ids still to run, in order, on a new env;
    ``steps`` the env steps that env completed before it failed.
    """

    def __init__(self, reason: str, results: list[EpisodeResult], remaining: list[int], steps: int) -> None:
        super().__init__(reason)
        self.reason, self.results, self.remaining, self.steps = reason, results, remaining, steps


# A rebuilt env that fails again before any step completes this many times in a row is not a
# passing fault but a broken setup: the evaluation stops instead of recording every episode as failed.
MAX_FAULTS_IN_A_ROW = 3


def rollout_task(
    policy: torch.nn.Module,
    cfg: EvalConfig,
    task_id: int,
    *,
    video_dir: Path | None = None,
    progress: bool = True,
) -> list[EpisodeResult]:
    """Run ``cfg.num_episodes`` episodes of one task (init states ``offset .. offset+N-1``, cycle mode)
    under the instruction mode and perturbation of ``cfg`` (:func:`task_protocol`)."""
    from stemvla.envs.chunking import receding_horizon
    from stemvla.envs.libero import make_libero_env, task_goal

    protocol = task_protocol(cfg, task_id)
    num_goals = len(task_goal(protocol.env_suite, task_id))
    model_cfg = policy.config
    ids = [(cfg.init_state_offset + i) % 50 for i in range(cfg.num_episodes)]
    max_steps = max_steps_for(cfg)
    actor = receding_horizon(
        InferencePolicy(policy, amp=cfg.amp, still_history=cfg.still_history),
        replan_interval=cfg.replan_every,
        chunk_size=model_cfg.chunk_size,
    )
    recorded = set(ids[: cfg.num_videos]) if video_dir is not None else set()
    bar = tqdm(total=len(ids), desc=f"eval {cfg.suite}/{task_id}", unit="ep", disable=not progress)
    results: list[EpisodeResult] = []
    pending, in_a_row = ids, 0
    try:
        while pending:  # one env per pass; a simulator fault ends the pass and a new env runs the rest
            num_envs = max(
                d for d in range(1, max(1, min(cfg.num_envs, len(pending))) + 1) if len(pending) % d == 0
            )
            env = make_libero_env(
                protocol.env_suite,
                task_id,
                instruction=protocol.instruction,
                init_states_task=protocol.init_states_task,
                image_size=model_cfg.camera_size,
                history=model_cfg.history_len,
                init_state_mode="cycle",
                init_state_ids=pending,
                max_episode_steps=max_steps,
                settle_steps=cfg.settle_steps,
                num_workers=num_envs,
                hard_reset=cfg.hard_reset,
                render_mode=cfg.render_mode,
                wrist_every=cfg.replan_every,  # the policy reads the wrist image only where it re-plans
                # the videos' own frames, rendered again at video_size for the recorded episodes only
                record_size=cfg.video_size if recorded & set(pending) else 0,
                record_init_state_ids=[i for i in pending if i in recorded],
            )
            try:
                with torch.no_grad():
                    results += run_episodes(
                        env,
                        actor,
                        pending,
                        num_envs,
                        cfg,
                        task_id,
                        video_dir=video_dir,
                        bar=bar,
                        record=recorded,
                        instruction=protocol.instruction,
                        num_goals=num_goals,
                    )
                pending = []
            except SimulatorFault as fault:
                results += fault.results
                in_a_row = 0 if fault.steps > 0 else in_a_row + 1
                lost = [r.init_state_id for r in fault.results if r.fault is not None]
                print(
                    f"[stemvla] {cfg.suite} task {task_id}: simulator fault ({fault.reason}); init state(s) "
                    f"{lost} recorded as failed, rebuilding the env for the {len(fault.remaining)} left",
                    flush=True,
                )
                if in_a_row >= MAX_FAULTS_IN_A_ROW:
                    raise RunError(
                        f"{cfg.suite} task {task_id}: the simulator failed {in_a_row} times in a row right after "
                        f"being rebuilt ({fault.reason}); stopping the evaluation"
                    ) from fault
                pending = fault.remaining
            finally:
                _close_quietly(env)
    finally:
        bar.close()
    position = {init_id: i for i, init_id in enumerate(ids)}
    return sorted(results, key=lambda r: position[r.init_state_id])


def _close_quietly(env: Any) -> None:
    """Close an env whose workers may already be dead (closing one that failed must not raise)."""
    try:
        env.close()
    except Exception:  # a dead worker's pipe: nothing left to close
        pass


def _fault_reason(exc: BaseException) -> str:
    """One line: the exception's type and first line (torchrl wraps worker errors; show the cause)."""
    cause = exc.__cause__ or exc
    first = (str(cause).strip().splitlines() or [""])[0][:200]
    return f"{type(cause).__name__}: {first}" if first else type(cause).__name__


def _faulted_worker(exc: BaseException, num_envs: int) -> int | None:
    """The worker an env failure belongs to: the only one, or the one a ParallelEnv reports dead."""
    if num_envs == 1:
        return 0
    import re

    for err in (exc, exc.__cause__):
        found = re.search(r"worker (\d+) dead", str(err or ""))
        if found and int(found.group(1)) < num_envs:
            return int(found.group(1))
    return None


def run_episodes(
    env: Any,
    actor: Any,
    ids: list[int],
    num_envs: int,
    cfg: EvalConfig,
    task_id: int,
    *,
    video_dir: Path | None = None,
    bar: Any = None,
    record: set[int] | None = None,
    instruction: str = "",
    num_goals: int = 0,
) -> list[EpisodeResult]:
    """Step all workers of a LIBERO env built with ``init_state_mode="cycle"`` over ``ids`` until each
    has finished its own init states (``ids[w::num_envs]``); one :class:`EpisodeResult` per episode.
    :func:`rollout_task` builds the env and the receding-horizon actor and calls this.

    With ``video_dir``, the episodes of the init states in ``record`` (default: the first
    ``cfg.num_videos`` of ``ids``) are written there as MP4 (:func:`stemvla.envs.video.write_episode_video`,
    ``instruction`` in the banner) from the env's ``keys.VIDEO_FRAME`` (``make_libero_env(record_size=...)``),
    or from the policy's agentview image when the env records none. ``num_goals`` (the task's goal
    predicates, :func:`stemvla.envs.libero.task_goal`) goes into each result next to the most of them
    the env's ``keys.GOALS_MET`` counted at once.

    A worker whose episode ends is reset to its next init state at once (``step_and_maybe_reset``)
    instead of waiting for the other workers' episodes: a batch no longer lasts as long as its slowest
    episode. With one env the policy's RNG is re-seeded per episode (an episode's numbers do not
    depend on the episodes before it); with several, once per task (same ``num_envs`` and seed, same
    numbers).

    When the env fails (reset or step raises: a dead worker, MuJoCo on an unstable state) this raises
    :class:`SimulatorFault`: the episode of the worker at fault (all running ones when it cannot be
    told) is recorded as failed with the reason, the other running episodes start again on the next
    env. :func:`rollout_task` builds that env and goes on.
    """
    from stemvla.envs.video import write_episode_video

    bar = bar if bar is not None else tqdm(disable=True)
    queues = [ids[w::num_envs] for w in range(num_envs)]
    position = {init_id: i for i, init_id in enumerate(ids)}
    finished = [0] * num_envs
    steps = [0] * num_envs
    checksum = [0.0] * num_envs
    success = [False] * num_envs
    most_goals = [0] * num_envs
    frames: list[list[torch.Tensor]] = [[] for _ in range(num_envs)]
    record = set(ids[: cfg.num_videos]) if record is None else set(record)
    results: list[EpisodeResult] = []
    torch.manual_seed(_episode_seed(cfg.seed, task_id, ids[0]))

    def fault(exc: BaseException) -> SimulatorFault:
        reason, culprit = _fault_reason(exc), _faulted_worker(exc, num_envs)
        running = [w for w in range(num_envs) if finished[w] < len(queues[w])]
        faulted = [w for w in running if culprit is None or w == culprit]
        for w in faulted:
            init_id = queues[w][finished[w]]
            results.append(
                EpisodeResult(
                    cfg.suite,
                    task_id,
                    init_id,
                    False,
                    steps[w],
                    0.0,
                    fault=reason,
                    goals_met=most_goals[w],
                    num_goals=num_goals,
                )
            )
            finished[w] += 1
            bar.update(1)
        remaining = [i for i in ids if i not in {r.init_state_id for r in results}]
        return SimulatorFault(reason, results, remaining, env_steps)

    env_steps = 0

    try:
        td = env.reset()
    except Exception as exc:  # the simulator, not the policy: the actor runs outside these blocks
        raise fault(exc) from exc
    video_key = keys.VIDEO_FRAME if keys.VIDEO_FRAME in td.keys(include_nested=True) else keys.IMAGE
    counts_goals = keys.GOALS_MET in td.keys()

    def video_frame(row: TensorDictBase, *prefix: str) -> torch.Tensor:
        frame = row.get((*prefix, *video_key))
        return frame if video_key == keys.VIDEO_FRAME else frame.permute(1, 2, 0)  # CHW image -> HWC

    while any(finished[w] < len(queues[w]) for w in range(num_envs)):
        td = actor(td)
        try:
            td, td_next = env.step_and_maybe_reset(td)
        except Exception as exc:
            raise fault(exc) from exc
        env_steps += 1
        batched = td if td.batch_dims else td.unsqueeze(0)
        action = batched.get(keys.ACTION).abs().sum(-1)
        ok = batched.get(("next", keys.SUCCESS)).reshape(num_envs)
        done = batched.get(("next", "done")).reshape(num_envs)
        met = batched.get(("next", keys.GOALS_MET)).reshape(num_envs) if counts_goals else None
        for w in range(num_envs):
            if finished[w] >= len(queues[w]):
                continue  # this worker is through its init states; it idles until the others finish
            init_id = queues[w][finished[w]]
            steps[w] += 1
            checksum[w] += float(action[w])
            success[w] |= bool(ok[w])
            if met is not None:
                most_goals[w] = max(most_goals[w], int(met[w]))
            keep_video = video_dir is not None and init_id in record
            if keep_video:
                if not frames[w]:  # the episode's first observation (after the settle steps)
                    frames[w].append(video_frame(batched[w]))
                frames[w].append(video_frame(batched[w], "next"))
            if not bool(done[w]):
                continue
            results.append(
                EpisodeResult(
                    cfg.suite,
                    task_id,
                    init_id,
                    success[w],
                    steps[w],
                    round(checksum[w], 4),
                    goals_met=most_goals[w],
                    num_goals=num_goals,
                )
            )
            if keep_video:
                name = f"{cfg.suite}_task{task_id}_init{init_id}_{'success' if success[w] else 'fail'}.mp4"
                write_episode_video(
                    video_dir / name,
                    torch.stack(frames[w]),
                    fps=cfg.video_fps,
                    instruction=instruction,
                    success=success[w],
                )
            finished[w] += 1
            steps[w], checksum[w], success[w], most_goals[w], frames[w] = 0, 0.0, False, 0, []
            bar.update(1)
            bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
            if num_envs == 1 and finished[w] < len(queues[w]):
                torch.manual_seed(_episode_seed(cfg.seed, task_id, queues[w][finished[w]]))
        td = td_next
    return sorted(results, key=lambda r: position[r.init_state_id])


def _episode_seed(seed: int, task_id: int, init_id: int) -> int:
    return (int(seed) * 1_000_003 + task_id * 1009 + init_id) % 2**31
