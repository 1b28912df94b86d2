"""Evaluate a StemVLA checkpoint in LIBERO with the standard protocol.

``python -m stemvla.recipes.evaluate <run dir or checkpoint> [key=value ...]`` (or ``stemvla-eval``;
``--help`` lists every key) runs, per task, the
fixed init states in ``cycle`` order (default 50), the suite's step limit, 10 no-op settle steps, the
chunk executor with ``replan_every`` (reported with every result), optional parallel envs
(``num_envs``), and writes ``eval/results.json``, ``eval/results.md`` (per-task and per-suite success
with 95% Wilson intervals) and ``eval/videos/*.mp4`` next to the checkpoint's run (or ``out_dir=``).
Keys are those of :class:`~stemvla.configs.train.EvalConfig` (``suite``, ``tasks``,
``num_episodes``, ``replan_every``, ``num_envs``, ``seed`` ...); defaults come from the checkpoint's
training config. ``actor.<setting>=value`` changes a sampler setting of the policy's actor for this
evaluation (``num_inference_steps``, ``eta`` for the DiT, ...; see ``get_new_version``); the
actor's settings are reported with every result. The same checkpoint and seed give the same
numbers (per-episode seeds).

Example:
    >>> wilson_interval(40, 50)
    (0.6696..., 0.8875...)
    >>> # python -m stemvla.recipes.evaluate runs/default-small-dit num_episodes=50 replan_every=4
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm.auto import tqdm

from stemvla import keys
from stemvla._io import atomic_write_text
from stemvla.configs import cli
from stemvla.configs.train import ConfigError, EvalConfig, check_eval_config
from stemvla.envs.suites import SUITE_MAX_STEPS
from stemvla.recipes.common import RecipeError, run_cli
from stemvla.training import (
    autocast,
    configure_threads,
    load_policy,
    read_checkpoint_config,
    resolve_checkpoint,
    resolve_eval_device,
    trained_device,
)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (``(0, 1)`` when ``n == 0``).

    Example:
        >>> wilson_interval(0, 10)[0], round(wilson_interval(10, 10)[1], 3)
        (0.0, 1.0)
    """
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def still_history(td: TensorDictBase) -> TensorDictBase:
    """A copy of ``td`` whose history frames are all its current (last) one, every one marked real.

    The diagnostic behind ``still_history=true`` (evaluation) and ``bench/action_error.py
    --still-history``: a policy that reads motion from its past frames acts differently on it, one
    without the history encoder exactly the same. Applies to ``history/geometry`` and
    ``history/image`` (``[*batch, T, ...]``, the current frame last) and ``history/mask``.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({keys.HISTORY_GEOMETRY: torch.arange(6.0).view(1, 3, 1, 2)}, [1])
        >>> still_history(td)[keys.HISTORY_GEOMETRY].flatten().tolist()
        [4.0, 5.0, 4.0, 5.0, 4.0, 5.0]
    """
    out = td.clone(False)  # new containers, shared tensors: the caller's entries stay as they are
    time_dim = td.batch_dims
    for key in (keys.HISTORY_GEOMETRY, keys.HISTORY_IMAGE):
        frames = td.get(key, None)
        if frames is not None:
            current = frames.narrow(time_dim, frames.shape[time_dim] - 1, 1)
            out.set(key, current.expand_as(frames).clone())
    mask = td.get(keys.HISTORY_MASK, None)
    if mask is not None:
        out.set(keys.HISTORY_MASK, torch.ones_like(mask))
    return out


class InferencePolicy(TensorDictModuleBase):
    """The policy's inference path for rollouts: no grad, eval mode, optional bf16 autocast, float32 chunk.

    ``still_history=True`` shows the policy :func:`still_history` of its inputs (a diagnostic).

    Example:
        >>> from stemvla import make_stemvla
        >>> from stemvla.synthetic import synthetic_batch
        >>> p = make_stemvla("tiny")
        >>> InferencePolicy(p, amp=False)(synthetic_batch(p.config, 1))["vla_action", "chunk"].shape
        torch.Size([1, 4, 7])
    """

    def __init__(self, policy: torch.nn.Module, *, amp: bool = True, still_history: bool = False) -> None:
        super().__init__()
        self.policy = policy.eval()
        self.amp = amp
        self.still_history = still_history
        self.in_keys = list(policy.in_keys)
        self.out_keys = [keys.ACTION_CHUNK]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        device = next(self.policy.parameters()).device
        inputs = td.select(*self.in_keys, strict=False)
        if self.still_history:
            inputs = still_history(inputs)
        if inputs.device != device:  # env on the CPU, policy on a GPU: move the inputs, not the env
            inputs = inputs.to(device)
        with torch.no_grad(), autocast(device, self.amp):
            self.policy(inputs)
        chunk = inputs.get(keys.ACTION_CHUNK).float()
        td.set(keys.ACTION_CHUNK, chunk if td.device is None else chunk.to(td.device))
        return td


INSTRUCTION_MODES = ("own", "swapped", "blank")
PERTURBATIONS = ("swap", "lan", "object", "task")  # LIBERO-PRO's <suite>_<perturbation> suites


@dataclass
class TaskProtocol:
    """How one task is run: which suite's env, which instruction, whose init states.

    ``instruction`` is what the policy is prompted with; ``init_states_task`` the task whose init
    states (scene layouts) the episodes start from (the task itself unless ``instruction=swapped``).
    """

    env_suite: str
    task_id: int
    instruction: str
    init_states_task: int


def check_protocol(cfg: EvalConfig) -> None:
    """One-line :class:`ConfigError` for an unknown ``instruction`` / ``perturbation`` setting."""
    if cfg.instruction not in INSTRUCTION_MODES:
        raise ConfigError(f"eval instruction={cfg.instruction!r}: expected one of {INSTRUCTION_MODES}")
    if cfg.perturbation and cfg.perturbation not in PERTURBATIONS:
        raise ConfigError(
            f"eval perturbation={cfg.perturbation!r}: expected one of {PERTURBATIONS} or '' (none)"
        )
    if cfg.instruction == "swapped" and len(cfg.tasks) < 2:
        raise ConfigError(
            f"eval instruction=swapped needs at least two tasks (it gives each task the scene of the "
            f"next one), got tasks={tuple(cfg.tasks)}"
        )


def check_suite_tasks(suite: str, tasks: Any, key: str = "eval.suite", tasks_key: str = "eval.tasks") -> None:
    """One-line :class:`ConfigError` for a suite LIBERO does not have or a task id outside it (skipped
    without LIBERO: the run then stops on the missing simulator instead). ``key``/``tasks_key`` are
    the config keys named in the message.

    Example:
        >>> check_suite_tasks("libero_object", (0, 12))  # doctest: +SKIP
        Traceback (most recent call last):
        ...
        stemvla.configs.train.ConfigError: eval.tasks=(0, 12): task 12 out of range for 'libero_object' (10 tasks: 0..9)
    """
    from stemvla.envs.libero import has_libero, num_tasks

    if not has_libero():
        return
    try:
        n = num_tasks(suite)
    except ValueError as exc:
        raise ConfigError(f"{key}={suite!r}: {exc}") from exc
    bad = [t for t in tasks if not 0 <= int(t) < n]
    if bad:
        raise ConfigError(
            f"{tasks_key}={tuple(tasks)}: task {bad[0]} out of range for {suite!r} ({n} tasks: 0..{n - 1})"
        )


def task_protocol(cfg: EvalConfig, task_id: int) -> TaskProtocol:
    """The :class:`TaskProtocol` of ``task_id`` under ``cfg``'s instruction mode and perturbation.

    ``swapped`` runs task ``k``'s goal and instruction from the init states of the next task in
    ``cfg.tasks`` (cyclically), so a policy that infers the task from the layout instead of reading
    the instruction fails it. LIBERO-PRO's ``lan`` and ``task`` suites carry their new instruction in
    the BDDL only, so those episodes are prompted with it; ``swap`` and ``object`` keep the task's.

    Example:
        >>> cfg = EvalConfig(suite="libero_goal", tasks=(1, 7), instruction="swapped")
        >>> p = task_protocol(cfg, 7)  # doctest: +SKIP
        >>> p.instruction, p.init_states_task  # doctest: +SKIP
        ('turn on the stove', 1)
    """
    from stemvla.envs.libero import task_bddl_instruction, task_instruction

    check_protocol(cfg)
    env_suite = f"{cfg.suite}_{cfg.perturbation}" if cfg.perturbation else cfg.suite
    if cfg.instruction == "blank":
        instruction = ""
    elif cfg.perturbation in ("lan", "task"):
        instruction = task_bddl_instruction(env_suite, task_id)
    else:
        instruction = task_instruction(env_suite, task_id)
    source = task_id
    if cfg.instruction == "swapped":
        tasks = [int(t) for t in cfg.tasks]
        source = tasks[(tasks.index(int(task_id)) + 1) % len(tasks)]
    return TaskProtocol(env_suite, int(task_id), instruction, source)


@dataclass
class EpisodeResult:
    suite: str
    task_id: int
    init_state_id: int
    success: bool
    steps: int
    action_checksum: float  # sum of |executed actions|: same checkpoint + seed => same value
    fault: str | None = None  # the simulator failed in this episode (why); it counts as a failure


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


def max_steps_for(cfg: EvalConfig) -> int:
    if cfg.max_steps > 0:
        return cfg.max_steps
    if cfg.suite not in SUITE_MAX_STEPS:
        raise ConfigError(f"no standard step limit for suite {cfg.suite!r}; set max_steps=<int>")
    return SUITE_MAX_STEPS[cfg.suite]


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
    from stemvla.envs.libero import make_libero_env

    protocol = task_protocol(cfg, task_id)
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
                    )
                pending = []
            except SimulatorFault as fault:
                results += fault.results
                in_a_row = 0 if fault.steps > 0 else in_a_row + 1
                lost = [r.init_state_id for r in fault.results if r.fault is not None]
                print(
                    f"[evaluate] {cfg.suite} task {task_id}: simulator fault ({fault.reason}); init state(s) "
                    f"{lost} recorded as failed, rebuilding the env for the {len(fault.remaining)} left",
                    flush=True,
                )
                if in_a_row >= MAX_FAULTS_IN_A_ROW:
                    raise RecipeError(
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
) -> list[EpisodeResult]:
    """Step all workers of a LIBERO env built with ``init_state_mode="cycle"`` over ``ids`` until each
    has finished its own init states (``ids[w::num_envs]``); one :class:`EpisodeResult` per episode.
    :func:`rollout_task` builds the env and the receding-horizon actor and calls this.

    With ``video_dir``, the episodes of the init states in ``record`` (default: the first
    ``cfg.num_videos`` of ``ids``) are written there as MP4 (:func:`stemvla.envs.video.write_episode_video`,
    ``instruction`` in the banner) from the env's ``keys.VIDEO_FRAME`` (``make_libero_env(record_size=...)``),
    or from the policy's agentview image when the env records none.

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
            results.append(EpisodeResult(cfg.suite, task_id, init_id, False, steps[w], 0.0, fault=reason))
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
        for w in range(num_envs):
            if finished[w] >= len(queues[w]):
                continue  # this worker is through its init states; it idles until the others finish
            init_id = queues[w][finished[w]]
            steps[w] += 1
            checksum[w] += float(action[w])
            success[w] |= bool(ok[w])
            keep_video = video_dir is not None and init_id in record
            if keep_video:
                if not frames[w]:  # the episode's first observation (after the settle steps)
                    frames[w].append(video_frame(batched[w]))
                frames[w].append(video_frame(batched[w], "next"))
            if not bool(done[w]):
                continue
            results.append(
                EpisodeResult(cfg.suite, task_id, init_id, success[w], steps[w], round(checksum[w], 4))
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
            steps[w], checksum[w], success[w], frames[w] = 0, 0.0, False, []
            bar.update(1)
            bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
            if num_envs == 1 and finished[w] < len(queues[w]):
                torch.manual_seed(_episode_seed(cfg.seed, task_id, queues[w][finished[w]]))
        td = td_next
    return sorted(results, key=lambda r: position[r.init_state_id])


def _episode_seed(seed: int, task_id: int, init_id: int) -> int:
    return (int(seed) * 1_000_003 + task_id * 1009 + init_id) % 2**31


def summarize(
    results: list[EpisodeResult],
    cfg: EvalConfig,
    protocols: dict[int, TaskProtocol] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Per-task and per-suite success with 95% Wilson intervals, plus the protocol settings.

    ``protocols`` (task id -> :class:`TaskProtocol`) adds each task's instruction and, when it is
    another task's, whose init states its episodes started from.
    """
    tasks: dict[str, Any] = {}
    for r in results:
        t = tasks.setdefault(str(r.task_id), {"successes": 0, "episodes": 0, "faults": 0, "steps": []})
        t["faults"] += int(r.fault is not None)
        p = (protocols or {}).get(r.task_id)
        if p is not None:
            t["instruction"] = p.instruction
            t["init_states_task"] = p.init_states_task
        t["successes"] += int(r.success)
        t["episodes"] += 1
        t["steps"].append(r.steps)
    for t in tasks.values():
        t["success_rate"] = t["successes"] / max(t["episodes"], 1)
        t["ci95"] = list(wilson_interval(t["successes"], t["episodes"]))
        t["mean_steps"] = float(np.mean(t.pop("steps")))
    k, n = sum(int(r.success) for r in results), len(results)
    return {
        "suite": cfg.suite,
        "success_rate": k / max(n, 1),
        "ci95": list(wilson_interval(k, n)),
        "successes": k,
        "episodes": n,
        "faults": sum(r.fault is not None for r in results),  # simulator failures, counted as failed episodes
        "tasks": tasks,
        "protocol": {
            "replan_every": cfg.replan_every,
            "max_steps": max_steps_for(cfg),
            "settle_steps": cfg.settle_steps,
            "init_states": f"cycle {cfg.init_state_offset}..{cfg.init_state_offset + cfg.num_episodes - 1}",
            "seed": cfg.seed,
            "num_envs": cfg.num_envs,
            "render_mode": cfg.render_mode,
            "instruction": cfg.instruction,
            "perturbation": cfg.perturbation,
            **({"still_history": True} if cfg.still_history else {}),  # absent: the recorded history
        },
        "episodes_detail": [dataclasses.asdict(r) for r in results],
        **extra,
    }


def _settings_text(settings: dict[str, Any]) -> str:
    rest = ", ".join(f"{k}={v}" for k, v in settings.items() if k != "class")
    return f"{settings.get('class', '?')}" + (f" ({rest})" if rest else "")


_INSTRUCTION_NOTE = {
    "swapped": "Swapped instructions: each task's goal and instruction, from the init states of the "
    "next task; success is the instructed task's.",
    "blank": "Blank instruction (a control): success is each task's own goal.",
}


def markdown_table(summary: dict[str, Any]) -> str:
    """The success table (one row per task, then the suite) as markdown."""
    p = summary["protocol"]
    lines = [
        f"Replan every {p['replan_every']} steps, max {p['max_steps']} steps, {p['settle_steps']} settle steps, "
        f"init states {p['init_states']}, seed {p['seed']}, render mode {p.get('render_mode', 'default')}.",
        *([f"Actor: {_settings_text(summary['actor'])}."] if summary.get("actor") else []),
        *(
            ["Still history: every history frame was the current one (a diagnostic)."]
            if p.get("still_history")
            else []
        ),
        *([_INSTRUCTION_NOTE[p["instruction"]]] if p.get("instruction", "own") != "own" else []),
        *([f"LIBERO-PRO perturbation: {p['perturbation']}."] if p.get("perturbation") else []),
        *(
            [
                f"{summary['faults']} episode(s) hit a simulator fault and count as failures (results.json: fault)."
            ]
            if summary.get("faults")
            else []
        ),
        "",
        "| suite | task | instruction | success | 95% CI | episodes | mean steps |",
        "|---|---|---|---|---|---|---|",
    ]
    for task, t in summary["tasks"].items():
        lo, hi = t["ci95"]
        said = f'"{t["instruction"]}"' if "instruction" in t else ""
        if t.get("init_states_task", int(task)) != int(task):
            said += f" (init states of task {t['init_states_task']})"
        lines.append(
            f"| {summary['suite']} | {task} | {said} | {100 * t['success_rate']:.1f}% "
            f"| [{100 * lo:.1f}, {100 * hi:.1f}] | {t['episodes']} | {t['mean_steps']:.0f} |"
        )
    lo, hi = summary["ci95"]
    lines.append(
        f"| **{summary['suite']}** | all | | **{100 * summary['success_rate']:.1f}%** "
        f"| [{100 * lo:.1f}, {100 * hi:.1f}] | {summary['episodes']} | |"
    )
    return "\n".join(lines) + "\n"


def evaluate_policy(
    policy: torch.nn.Module,
    cfg: EvalConfig,
    *,
    out_dir: Path | None = None,
    progress: bool = True,
    **extra: Any,
) -> dict[str, Any]:
    """Evaluate every task of ``cfg``; writes ``results.json``/``results.md``/``videos/`` under ``out_dir``."""
    start = time.time()
    check_protocol(cfg)
    check_eval_config(cfg)
    check_suite_tasks(f"{cfg.suite}_{cfg.perturbation}" if cfg.perturbation else cfg.suite, cfg.tasks)
    results: list[EpisodeResult] = []
    protocols = {int(t): task_protocol(cfg, int(t)) for t in cfg.tasks}
    for task_id in cfg.tasks:
        video_dir = out_dir / "videos" if out_dir is not None and cfg.num_videos > 0 else None
        results += rollout_task(policy, cfg, int(task_id), video_dir=video_dir, progress=progress)
    extra = {"actor": actor_settings(policy), "policy": policy_variant(policy), **extra}
    summary = summarize(results, cfg, protocols, wall_time_s=round(time.time() - start, 1), **extra)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out_dir / "results.json", json.dumps(summary, indent=1))
        atomic_write_text(out_dir / "results.md", markdown_table(summary))
    return summary


def policy_variant(policy: torch.nn.Module) -> dict[str, Any]:
    """What a results file needs to place a policy in the ablation table: actor kind, 4D history, FSGWP.

    Example:
        >>> from stemvla import make_stemvla
        >>> policy_variant(make_stemvla("tiny", use_fsgwp=False))
        {'actor': 'dit', 'use_history': True, 'use_fsgwp': False}
    """
    config = getattr(policy, "config", None)
    if config is None:
        return {}
    return {"actor": config.actor.kind, "use_history": config.use_history, "use_fsgwp": config.use_fsgwp}


def actor_settings(policy: torch.nn.Module) -> dict[str, Any] | None:
    """The sampler settings of ``policy.actor`` that change its actions (reported with every result).

    Example:
        >>> from stemvla import make_stemvla
        >>> actor_settings(make_stemvla("tiny", actor="flow"))
        {'class': 'FlowMatchingActor', 'num_inference_steps': 10, 'clip_sample': 1.5}
    """
    actor = getattr(policy, "actor", None)
    if actor is None:
        return None
    names = ("num_inference_steps", "eta", "timestep_spacing", "clip_sample")
    found = {name: getattr(actor, name) for name in names if getattr(actor, name, None) is not None}
    return {"class": type(actor).__name__, **found}


def with_actor_settings(policy: torch.nn.Module, settings: dict[str, str]) -> torch.nn.Module:
    """``policy`` with its actor's runtime settings changed (``actor.num_inference_steps=20`` ...).

    Example:
        >>> from stemvla import make_stemvla
        >>> p = with_actor_settings(make_stemvla("tiny"), {"num_inference_steps": "4", "eta": "1.0"})
        >>> p.actor.num_inference_steps, p.actor.eta
        (4, 1.0)
    """
    if not settings:
        return policy
    values = {name: cli.coerce(f"actor.{name}", value, Any) for name, value in settings.items()}
    try:
        return policy.with_actor(policy.actor.get_new_version(**values))
    except ValueError as exc:
        raise ConfigError(f"actor settings {values}: {exc}") from exc


# ------------------------------------------------------------------------------------------------ CLI
@dataclass
class EvaluateConfig(EvalConfig):
    """The command line of ``evaluate``: the protocol (its defaults: the checkpoint's training
    config's ``eval`` section) and where and how to run it."""

    out_dir: str = ""
    """Where results.json / results.md / videos go (default: <run>/eval)."""
    threads: int = 0
    """Torch threads; 0: auto (1 when the cores are oversubscribed)."""
    actor: dict[str, Any] = field(default_factory=dict)
    """Sampler settings of the policy's actor for this evaluation: ``actor.num_inference_steps=20``,
    ``actor.eta=1.0`` (DiT) ... (see the actor's ``get_new_version``)."""


_OPTIONS = ("out_dir", "threads", "actor")


def eval_config_from(base: dict[str, Any] | None, overrides: dict[str, Any]) -> EvalConfig:
    """An :class:`EvalConfig` from a checkpoint's ``train.eval`` dict plus CLI overrides (``eval.``
    prefix optional), typed by the fields.

    Example:
        >>> eval_config_from({"suite": "libero_goal"}, {"eval.num_episodes": "5"}).num_episodes
        5
    """
    cfg = EvalConfig()
    known = {f.name for f in dataclasses.fields(EvalConfig)}
    cli.restore(cfg, {k: v for k, v in (base or {}).items() if k in known})
    cfg = cli.apply_overrides(cfg, {k.removeprefix("eval."): v for k, v in overrides.items()})
    return check_eval_config(cfg, prefix="")


ARGS = "<run dir or checkpoint> [config=FILE.json|.toml] [key=value ...] [actor.<setting>=value ...]"


def help_text() -> str:
    """``--help``: usage and every key with its type, default and meaning."""
    return cli.format_help(
        usage=cli.usage("evaluate", "stemvla-eval", ARGS),
        description=cli.description(__doc__),
        keys=cli.config_keys(EvaluateConfig()),
    ).replace("keys:", "keys (the protocol's defaults are the checkpoint's own eval settings):", 1)


def parse_cli(argv: list[str]) -> tuple[str, dict[str, Any]]:
    """``<run dir or checkpoint> key=value ...`` -> the target and its overrides, every value
    checked against its field before anything is loaded.

    Example:
        >>> parse_cli(["runs/x", "num_episodes=5", "eval.seed=1", "actor.eta=1.0"])
        ('runs/x', {'num_episodes': '5', 'seed': '1', 'actor.eta': '1.0'})
        >>> parse_cli(["runs/x", "num_episodes=five"])
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: evaluate: num_episodes: expected an int, got 'five'
    """
    with cli.prefixed("evaluate"):
        line = cli.parse_command_line(argv, EvaluateConfig(), max_positionals=1)
        if not line.positionals:
            raise ConfigError(f"expected a run dir or checkpoint first: {ARGS} (--help lists the keys)")
        overrides = {k.removeprefix("eval."): v for k, v in line.overrides.items()}
        options = cli.apply_overrides(EvaluateConfig(), overrides)
        if options.threads < 0:
            raise ConfigError(f"threads: expected an integer >= 0, got {options.threads}")
        return line.positionals[0], overrides


def main(argv: list[str]) -> int:
    if cli.wants_help(argv):
        print(help_text())
        return 0
    target, overrides = parse_cli(argv)
    options = cli.apply_overrides(
        EvaluateConfig(), {k: v for k, v in overrides.items() if k.split(".")[0] in _OPTIONS}
    )
    configure_threads(options.threads)
    ckpt = resolve_checkpoint(target)
    saved = read_checkpoint_config(ckpt)
    with cli.prefixed("evaluate"):
        protocol = {k: v for k, v in overrides.items() if k.split(".")[0] not in _OPTIONS}
        cfg = eval_config_from((saved.get("train") or {}).get("eval"), protocol)
    device = resolve_eval_device(cfg.device, trained_device(ckpt))
    print(f"[evaluate] policy on {device} (eval.device={cfg.device})", flush=True)
    policy = with_actor_settings(load_policy(ckpt, device=device), options.actor)
    run_dir = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt
    out = Path(options.out_dir) if options.out_dir else run_dir / "eval"
    try:
        summary = evaluate_policy(policy, cfg, out_dir=out, checkpoint=str(ckpt))
    except ImportError as exc:
        raise RecipeError(f"LIBERO is not available: {exc}") from exc
    print(markdown_table(summary))
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    return 0


def console_main() -> None:
    """The ``stemvla-eval`` console script."""
    run_cli(main)


if __name__ == "__main__":
    console_main()
