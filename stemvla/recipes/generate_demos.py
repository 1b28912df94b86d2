"""Generate LIBERO demonstrations with the scripted expert and write them as original LIBERO HDF5 files.

One file per task, named like the released datasets (``<task_name>_demo.hdf5``). Each episode runs in
two passes in a worker process: physics with the cameras off (fast), then, for successful episodes only,
the stored MuJoCo states are replayed (``regenerate_obs_from_state``) to render the cameras and read the
proprioception. Each finished episode is saved at once as a record under ``<out>/.partial/<task_name>/``;
when a task has enough demos its HDF5 file is written atomically and the records are removed. Re-running
the same command resumes: finished tasks are skipped, finished episodes are kept, and a file with fewer
demos than asked for is extended.

Keys (``--help`` lists them) are spelled ``--num-demos 3`` or ``num_demos=3``, or read from
``config=FILE.json|.toml``; the console script is ``stemvla-demos``.

Episodes are numbered "slots". With ``--init-states random`` (default) slot ``j`` starts from the placement
``env.reset()`` samples with seed ``(seed, task_id, j)``, so the 50 fixed evaluation init states stay
unseen; ``--init-states benchmark`` uses the benchmark's init state ``j`` instead. Demo ``i`` of a file is
the ``i``-th successful slot; failed slots are recorded and not retried.

Example:
    python -m stemvla.recipes.generate_demos --suite libero_object --tasks 0 1 --num-demos 50 \\
        --out data/libero_expert --workers 2 --image-size 128
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from stemvla.configs import cli
from stemvla.data.hdf5_writer import (
    DemoData,
    FileAttrs,
    count_demos,
    iter_hdf5_demos,
    load_demo_record,
    save_demo_record,
    write_libero_hdf5,
)
from stemvla.envs.expert import (
    SUITE_MAX_STEPS,
    ExpertConfig,
    fixture_poses,
    get_benchmark,
    load_init_states,
    make_expert_env,
    run_expert_episode,
    task_bddl_path,
)
from stemvla.envs.libero import apply_render_mode, check_render_mode, render_mode_at_compile

CAMERAS = {"agentview": "agentview_rgb", "robot0_eye_in_hand": "eye_in_hand_rgb"}
PARTIAL_DIR = ".partial"


@dataclass
class GenerateConfig:
    """Options of ``generate_demos`` (each is also a ``--flag``, ``_`` spelled ``-``).

    Example:
        >>> GenerateConfig(suite="libero_object", tasks=[0], num_demos=2).max_slots()
        4
    """

    suite: str = "libero_object"
    """LIBERO suite: libero_object, libero_spatial, libero_goal, libero_10, libero_90."""
    tasks: list[int] | None = None
    """Task ids to generate (default: every task of the suite)."""
    num_demos: int = 50
    """Successful demos per task."""
    out: str = "data/libero_expert"
    """Output directory (one HDF5 file per task)."""
    workers: int = 2
    """Worker processes (spawned); 1 runs in this process."""
    image_size: int = 128
    """Camera height = width in pixels."""
    init_states: Literal["random", "benchmark"] = "random"
    """Where episodes start: "random" (fresh seeded placements) or "benchmark" (the fixed init states)."""
    seed: int = 0
    """Base seed of the random placements."""
    max_attempts: float = 2.0
    """At most ``ceil(max_attempts * num_demos)`` episodes per task (benchmark: at most its init states)."""
    max_steps: int | None = None
    """Episode step limit (default: the suite's standard limit)."""
    action_noise: float = 0.0
    """DART-style demos: std of the correlated noise added to the *executed* arm command (0: none). The
    stored ``actions`` stay the expert's clean commands, the states and images follow the noisy
    execution, so the demos show recoveries (replaying ``actions`` then does not reproduce the states)."""
    render_mode: Literal["default", "fast", "lowpoly"] = "default"
    """Camera rendering: "default" (LIBERO's), "fast" (no MSAA or reflections, cheaper per frame) or
    "lowpoly" (fast plus decimated visual meshes, cheaper still); train and evaluate with the same
    mode, see docs/envs.md (measured: docs/results/rendering-and-eval-speed.md)."""
    compression: Literal["gzip", "lzf"] | None = None
    """HDF5 compression of the images: None (like the released files), "gzip" or "lzf"."""
    overwrite: bool = False
    """Regenerate tasks whose file already exists (the old file is replaced only when the new is done)."""
    progress: bool = True
    """Show a tqdm progress bar."""
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    """Expert tunables (on the command line: ``--drop-height``)."""

    def max_slots(self) -> int:
        return max(self.num_demos, math.ceil(self.max_attempts * self.num_demos))

    def step_limit(self) -> int:
        return self.max_steps if self.max_steps is not None else SUITE_MAX_STEPS[self.suite]


@dataclass(frozen=True)
class SlotJob:
    """One episode to run in a worker."""

    suite: str
    task_id: int
    slot: int
    image_size: int
    init_states: str
    seed: int
    max_steps: int
    record_dir: str
    expert: ExpertConfig
    render_mode: str = "default"
    action_noise: float = 0.0


@dataclass(frozen=True)
class SlotOutcome:
    """What a worker reports back (the demo itself is in ``record_path``)."""

    task_id: int
    slot: int
    success: bool
    num_steps: int
    record_path: str | None = None
    error: str | None = None


# --------------------------------------------------------------------------------------------------------
# File names, attributes, progress records
# --------------------------------------------------------------------------------------------------------


def task_file_name(task_name: str) -> str:
    """The released datasets' file name of a task.

    Example:
        >>> task_file_name("pick_up_the_ketchup_and_place_it_in_the_basket")
        'pick_up_the_ketchup_and_place_it_in_the_basket_demo.hdf5'
    """
    return f"{task_name}_demo.hdf5"


def slot_seed(seed: int, task_id: int, slot: int) -> int:
    """The ``np.random`` seed of a random-placement slot.

    Example:
        >>> slot_seed(0, 1, 2) == slot_seed(0, 1, 2) != slot_seed(0, 1, 3)
        True
    """
    return int(np.random.SeedSequence([seed, task_id, slot]).generate_state(1)[0])


def _record_path(record_dir: str | Path, slot: int, success: bool) -> Path:
    return Path(record_dir) / (f"slot_{slot:05d}.npz" if success else f"slot_{slot:05d}.fail")


def scan_records(record_dir: str | Path) -> tuple[dict[int, Path], set[int]]:
    """Finished slots under ``record_dir``: successes ``{slot: npz path}`` and the failed slots.

    Example:
        >>> scan_records("/nonexistent")
        ({}, set())
    """
    ok: dict[int, Path] = {}
    failed: set[int] = set()
    record_dir = Path(record_dir)
    if not record_dir.is_dir():
        return ok, failed
    for p in record_dir.iterdir():
        if p.name.startswith("slot_") and p.suffix in (".npz", ".fail"):
            slot = int(p.stem.split("_")[1])
            if p.suffix == ".npz":
                ok[slot] = p
            else:
                failed.add(slot)
    return ok, failed


def build_file_attrs(cfg: GenerateConfig, task_id: int, failed_slots: Sequence[int]) -> FileAttrs:
    """``data`` attributes of one task's file, as in the released files plus our provenance
    (``stemvla_generator``: the generation settings, ``stemvla_failed_slots``: slots the expert failed).

    Example:
        >>> build_file_attrs(GenerateConfig(), 0, []).env_name  # doctest: +SKIP
        'Libero_Floor_Manipulation'
    """
    import robosuite
    import robosuite.macros as macros
    from libero.libero.envs import TASK_MAPPING, bddl_utils

    bddl = task_bddl_path(cfg.suite, task_id)
    problem_info = bddl_utils.get_problem_info(bddl)
    env_name = TASK_MAPPING[problem_info["problem_name"]].__name__
    env_kwargs = {
        "bddl_file_name": bddl,
        "robots": ["Panda"],
        "controller_configs": robosuite.load_controller_config(default_controller="OSC_POSE"),
        "camera_names": list(CAMERAS),
        "camera_heights": cfg.image_size,
        "camera_widths": cfg.image_size,
        "control_freq": 20,
        "use_camera_obs": True,
        "has_renderer": False,
        "has_offscreen_renderer": True,
    }
    env_args = {
        "type": 1,
        "env_name": env_name,
        "problem_name": problem_info["problem_name"],
        "bddl_file": bddl,
        "env_kwargs": env_kwargs,
    }
    with open(bddl, encoding="utf-8") as fh:
        content = fh.read()
    return FileAttrs(
        env_name=env_name,
        problem_info=problem_info,
        bddl_file_name=bddl,
        bddl_file_content=content,
        env_args=env_args,
        macros_image_convention=macros.IMAGE_CONVENTION,
        extra_attrs={
            "stemvla_generator": json.dumps(_provenance(cfg, task_id)),
            "stemvla_failed_slots": json.dumps(sorted(int(s) for s in failed_slots)),
        },
    )


def _provenance(cfg: GenerateConfig, task_id: int) -> dict[str, Any]:
    """Settings that decide which episode a slot is; a resumed file must have been made with the same."""
    return {
        "suite": cfg.suite,
        "task_id": task_id,
        "init_states": cfg.init_states,
        "seed": cfg.seed,
        "max_steps": cfg.step_limit(),
        # drop_height left out at 0 so files made before the option existed still resume
        "expert": {k: v for k, v in asdict(cfg.expert).items() if k != "drop_height" or v},
        # images differ between render modes: a file is extended only in its own mode ("default" is
        # left out so files made before the option existed still resume)
        **({"render_mode": cfg.render_mode} if cfg.render_mode != "default" else {}),
        **({"action_noise": cfg.action_noise} if cfg.action_noise > 0 else {}),
    }


# --------------------------------------------------------------------------------------------------------
# Worker side
# --------------------------------------------------------------------------------------------------------

_ENV_CACHE: dict[tuple[str, int, int, bool, str], Any] = {}


def _worker_env(suite: str, task_id: int, image_size: int, hard_reset: bool, render_mode: str) -> Any:
    """This process's env for a task (one at a time: switching tasks closes the previous one).

    Random placements need robosuite's hard reset (a soft one places objects that stand on others from
    stale positions); from benchmark init states a soft reset is equivalent and 4-8 s faster.
    """
    key = (suite, task_id, image_size, hard_reset, render_mode)
    if key not in _ENV_CACHE:
        for old in _ENV_CACHE.values():
            old.close()
        _ENV_CACHE.clear()
        env = make_expert_env(
            suite, task_id, camera_size=image_size, camera_names=tuple(CAMERAS), hard_reset=hard_reset
        )
        # each hard reset's model gets the render mode before its render context is made
        render_mode_at_compile(env, render_mode)
        _ENV_CACHE[key] = env
    return _ENV_CACHE[key]


def set_cameras(env: Any, enabled: bool) -> None:
    """Turn the camera observables of a LIBERO env on or off (off: the physics pass renders nothing).

    Example:
        >>> set_cameras(env, False)  # doctest: +SKIP
    """
    base = env.env
    for name in CAMERAS:
        key = f"{name}_image"
        if key in base._observables:
            base.modify_observable(key, "enabled", enabled)
            base.modify_observable(key, "active", enabled)


def render_states(env: Any, states: np.ndarray) -> dict[str, np.ndarray]:
    """Observations of the LIBERO HDF5 ``obs`` group for each flattened state, by replaying the states.

    Example:
        >>> obs = render_states(env, result.states)  # doctest: +SKIP
        >>> obs["agentview_rgb"].dtype  # doctest: +SKIP
        dtype('uint8')
    """
    import torch

    from stemvla.robot_state import quat_to_axis_angle

    set_cameras(env, True)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in [*CAMERAS.values(), "pos", "quat", "grip", "joints"]}
    for state in states:
        obs = env.regenerate_obs_from_state(state)
        for cam, key in CAMERAS.items():
            cols[key].append(obs[f"{cam}_image"])
        cols["pos"].append(obs["robot0_eef_pos"])
        cols["quat"].append(obs["robot0_eef_quat"])
        cols["grip"].append(obs["robot0_gripper_qpos"])
        cols["joints"].append(obs["robot0_joint_pos"])
    pos, quat = np.asarray(cols["pos"], np.float64), np.asarray(cols["quat"], np.float64)
    ori = quat_to_axis_angle(torch.from_numpy(quat)).numpy()
    out = {key: np.asarray(cols[key], dtype=np.uint8) for key in CAMERAS.values()}
    out.update(
        ee_states=np.concatenate([pos, ori], axis=1),
        ee_pos=pos,
        ee_ori=ori,
        gripper_states=np.asarray(cols["grip"], np.float64),
        joint_states=np.asarray(cols["joints"], np.float64),
        _quat=quat,
    )
    return out


def collect_slot(job: SlotJob) -> SlotOutcome:
    """Run one slot: physics pass without cameras, then (on success) render by replaying the states and
    save the demo record. Runs in a worker process.

    Example:
        >>> collect_slot(SlotJob("libero_object", 0, 0, 64, "random", 0, 280, "/tmp/r", ExpertConfig()))  # doctest: +SKIP
        SlotOutcome(task_id=0, slot=0, success=True, ...)
    """
    try:
        env = _worker_env(
            job.suite, job.task_id, job.image_size, job.init_states == "random", job.render_mode
        )
        extra: dict[str, Any] = {"slot": job.slot, "init_source": job.init_states}
        seed = slot_seed(job.seed, job.task_id, job.slot)
        np.random.seed(seed)  # reset() places fixtures (and, for "random", objects) from np.random
        extra["seed"] = seed
        init = None
        if job.init_states == "benchmark":
            init = load_init_states(job.suite, job.task_id)[job.slot]
            extra["init_index"] = job.slot
        result = run_expert_episode(
            env,
            init,
            job.max_steps,
            job.expert,
            on_reset=lambda e: set_cameras(e, False),
            action_noise=job.action_noise,
            noise_seed=seed,
        )
        if job.action_noise > 0:
            extra["action_noise"] = job.action_noise
        if not result.success:
            _record_path(job.record_dir, job.slot, False).write_text(
                json.dumps({"steps": result.num_steps, "last_phase": result.phases[-1:]})
            )
            return SlotOutcome(job.task_id, job.slot, False, result.num_steps)
        extra["fixture_poses"] = json.dumps(fixture_poses(env))
        # the first model (built with the env) and each context's reflection flag; a hard reset's
        # model already has the rest (render_mode_at_compile), so this only sets the flag then
        apply_render_mode(env.sim, job.render_mode)
        obs = render_states(env, result.states)
        quat = obs.pop("_quat")
        robot_states = np.concatenate([obs["gripper_states"], obs["ee_pos"], quat], axis=1)
        demo = DemoData(
            actions=result.actions,
            states=result.states,
            robot_states=robot_states,
            obs=obs,
            model_file=env.sim.model.get_xml(),
            init_state=result.states[0],
            extra_attrs=extra,
        )
        path = save_demo_record(_record_path(job.record_dir, job.slot, True), demo)
        return SlotOutcome(job.task_id, job.slot, True, result.num_steps, str(path))
    except Exception as err:  # noqa: BLE001 - one broken episode must not stop the run
        _record_path(job.record_dir, job.slot, False).write_text(json.dumps({"error": repr(err)}))
        return SlotOutcome(job.task_id, job.slot, False, 0, error=f"{type(err).__name__}: {err}")


# --------------------------------------------------------------------------------------------------------
# Main side
# --------------------------------------------------------------------------------------------------------


@dataclass
class _TaskState:
    task_id: int
    name: str
    final: Path
    record_dir: Path
    kept: dict[int, Path | int] = field(default_factory=dict)  # slot -> record path, or demo index in `final`
    failed: set[int] = field(default_factory=set)
    errors: list[str] = field(default_factory=list)


def _existing_file_slots(cfg: GenerateConfig, task_id: int, path: Path) -> tuple[dict[int, int], set[int]]:
    """Slots already in a finished file, ``{slot: demo index}``, and its recorded failed slots."""
    import h5py

    with h5py.File(path, "r") as f:
        data = f["data"]
        made_with = json.loads(data.attrs.get("stemvla_generator", "{}"))
        now = json.loads(json.dumps(_provenance(cfg, task_id)))
        if made_with != now:
            raise ValueError(
                f"{path}: data.attrs['stemvla_generator']: the file was made with other settings "
                f"({made_with}); extend it with those, or pass --overwrite"
            )
        failed = set(json.loads(data.attrs.get("stemvla_failed_slots", "[]")))
        kept = {int(data[f"demo_{i}"].attrs["slot"]): i for i in range(int(data.attrs["num_demos"]))}
    return kept, failed


def _plan_task(cfg: GenerateConfig, task_id: int) -> _TaskState | None:
    """Load the progress of one task; ``None`` when its file is already complete."""
    name = get_benchmark(cfg.suite).get_task(task_id).name
    out = Path(cfg.out)
    st = _TaskState(task_id, name, out / task_file_name(name), out / PARTIAL_DIR / name)
    if cfg.overwrite:
        shutil.rmtree(st.record_dir, ignore_errors=True)
    else:
        existing = count_demos(st.final)
        if existing is not None and existing >= cfg.num_demos:
            return None
        if existing is not None:
            file_slots, st.failed = _existing_file_slots(cfg, task_id, st.final)
            st.kept.update(file_slots)
        ok, failed = scan_records(st.record_dir)
        st.kept.update(ok)
        st.failed |= failed
    st.record_dir.mkdir(parents=True, exist_ok=True)
    return st


def _slot_limit(cfg: GenerateConfig, task_id: int) -> int:
    if cfg.init_states == "benchmark":
        return min(cfg.max_slots(), len(load_init_states(cfg.suite, task_id)))
    return cfg.max_slots()


def _next_jobs(cfg: GenerateConfig, st: _TaskState, count: int, pending: set[int]) -> list[SlotJob]:
    """The next ``count`` untried slots of a task."""
    tried = set(st.kept) | st.failed | pending
    jobs: list[SlotJob] = []
    for slot in range(_slot_limit(cfg, st.task_id)):
        if len(jobs) >= count:
            break
        if slot not in tried:
            jobs.append(
                SlotJob(
                    cfg.suite,
                    st.task_id,
                    slot,
                    cfg.image_size,
                    cfg.init_states,
                    cfg.seed,
                    cfg.step_limit(),
                    str(st.record_dir),
                    cfg.expert,
                    cfg.render_mode,
                    cfg.action_noise,
                )
            )
    return jobs


def _iter_final_demos(st: _TaskState, slots: list[int]) -> Iterator[DemoData]:
    """Demos of the chosen slots in slot order, from the old file or from the records."""
    from_file = {st.kept[s]: s for s in slots if isinstance(st.kept[s], int)}
    old: dict[int, DemoData] = {}
    if from_file:
        for i, demo in enumerate(iter_hdf5_demos(st.final)):
            if i in from_file:
                old[from_file[i]] = demo
    for s in slots:
        src = st.kept[s]
        yield old.pop(s) if isinstance(src, int) else load_demo_record(src)


def _finish_task(cfg: GenerateConfig, st: _TaskState) -> Path | None:
    """Write the task's HDF5 file atomically from its kept demos, then drop the records."""
    slots = sorted(st.kept)[: cfg.num_demos]
    if not slots:
        return None
    attrs = build_file_attrs(cfg, st.task_id, st.failed)
    write_libero_hdf5(st.final, _iter_final_demos(st, slots), attrs, cfg.compression)
    shutil.rmtree(st.record_dir, ignore_errors=True)
    partial_root = st.record_dir.parent
    if partial_root.is_dir() and not any(partial_root.iterdir()):
        partial_root.rmdir()
    return st.final


def _run_jobs(pool: Any, jobs: list[SlotJob]) -> Iterator[SlotOutcome]:
    if pool is None:
        yield from map(collect_slot, jobs)
    else:
        yield from pool.imap_unordered(collect_slot, jobs)


def generate(cfg: GenerateConfig) -> dict[int, Path | None]:
    """Generate every requested task; return ``{task_id: file}`` (``None``: no successful demo).

    Example:
        >>> generate(GenerateConfig(suite="libero_object", tasks=[0], num_demos=2, out="/tmp/d"))  # doctest: +SKIP
        {0: PosixPath('/tmp/d/pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5')}
    """
    from tqdm import tqdm

    from stemvla.recipes.common import RunError

    if cfg.init_states not in ("random", "benchmark"):
        raise RunError(f"--init-states must be 'random' or 'benchmark', got {cfg.init_states!r}")
    if not 0.0 <= cfg.action_noise <= 1.0:
        raise RunError(f"--action-noise must be in [0, 1] (action units), got {cfg.action_noise}")
    check_render_mode(cfg.render_mode, "--render-mode")
    bench = get_benchmark(cfg.suite)
    task_ids = list(range(bench.n_tasks)) if cfg.tasks is None else list(cfg.tasks)
    if any(not 0 <= t < bench.n_tasks for t in task_ids):
        raise RunError(f"--tasks {task_ids}: {cfg.suite} has {bench.n_tasks} tasks (0..{bench.n_tasks - 1})")
    results: dict[int, Path | None] = {}
    todo: list[_TaskState] = []
    for task_id in task_ids:
        st = _plan_task(cfg, task_id)
        if st is None:
            results[task_id] = Path(cfg.out) / task_file_name(bench.get_task(task_id).name)
            print(
                f"[generate_demos] task {task_id}: {results[task_id]} is complete, skipped", file=sys.stderr
            )
        else:
            todo.append(st)
    if not todo:
        return results
    pool = mp.get_context("spawn").Pool(cfg.workers) if cfg.workers > 1 else None
    try:
        for st in todo:
            results[st.task_id] = _generate_task(cfg, st, pool, tqdm)
    except BaseException:
        if pool is not None:
            pool.terminate()  # finished episodes are already saved as records; a re-run resumes
        raise
    if pool is not None:
        pool.close()
        pool.join()
    return dict(sorted(results.items()))


def _generate_task(cfg: GenerateConfig, st: _TaskState, pool: Any, tqdm: Any) -> Path | None:
    bar = tqdm(
        total=cfg.num_demos,
        initial=min(len(st.kept), cfg.num_demos),
        desc=f"{cfg.suite} task {st.task_id}",
        disable=not cfg.progress,
        file=sys.stderr,
    )
    pending: set[int] = set()
    while len(st.kept) < cfg.num_demos:
        need = cfg.num_demos - len(st.kept)
        jobs = _next_jobs(cfg, st, max(need, cfg.workers), pending)
        if not jobs:
            break  # slot budget exhausted
        pending |= {j.slot for j in jobs}
        for outcome in _run_jobs(pool, jobs):
            pending.discard(outcome.slot)
            if outcome.success:
                st.kept[outcome.slot] = Path(outcome.record_path)
                bar.update(1 if len(st.kept) <= cfg.num_demos else 0)
            else:
                st.failed.add(outcome.slot)
                if outcome.error:
                    st.errors.append(f"slot {outcome.slot}: {outcome.error}")
            bar.set_postfix(failed=len(st.failed))
    bar.close()
    for err in st.errors[:5]:
        print(f"[generate_demos] task {st.task_id} {err}", file=sys.stderr)
    if len(st.kept) < cfg.num_demos:
        print(
            f"[generate_demos] task {st.task_id}: only {len(st.kept)}/{cfg.num_demos} successful demos "
            f"within {_slot_limit(cfg, st.task_id)} episodes",
            file=sys.stderr,
        )
    return _finish_task(cfg, st)


ARGS = "[config=FILE.json|.toml] [key=value | --key value ...]"
ALIASES = {"drop_height": "expert.drop_height"}  # the documented --drop-height


def parse_args(argv: Sequence[str] | None = None) -> GenerateConfig:
    """Command line -> :class:`GenerateConfig`: ``--num-demos 3`` and ``num_demos=3`` alike,
    ``--tasks 0 1`` or ``tasks=0,1``, ``--overwrite`` / ``--no-progress`` for the switches.

    Example:
        >>> parse_args(["--suite", "libero_spatial", "--tasks", "0", "1", "--num-demos", "3"]).tasks
        [0, 1]
        >>> parse_args(["num_demos=ten"])
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: generate_demos: num_demos: expected an int, got 'ten'
    """
    with cli.prefixed("generate_demos"):
        line = cli.parse_command_line(
            sys.argv[1:] if argv is None else argv, GenerateConfig(), aliases=ALIASES
        )
        return check_generate_config(cli.apply_overrides(GenerateConfig(), line.overrides))


def check_generate_config(cfg: GenerateConfig) -> GenerateConfig:
    """One-line :class:`~stemvla.configs.cli.ConfigError` for the first value out of its range."""
    if cfg.suite not in SUITE_MAX_STEPS:
        raise cli.ConfigError(
            f"suite: expected one of {', '.join(sorted(SUITE_MAX_STEPS))}, got {cfg.suite!r}"
        )
    for key, value, low in (
        ("num_demos", cfg.num_demos, 1), ("workers", cfg.workers, 1), ("image_size", cfg.image_size, 8),
        ("seed", cfg.seed, 0), ("max_steps", 1 if cfg.max_steps is None else cfg.max_steps, 1),
    ):  # fmt: skip
        if value < low:
            raise cli.ConfigError(f"{key}: expected an integer >= {low}, got {value}")
    if not cfg.max_attempts > 0:
        raise cli.ConfigError(
            f"max_attempts: expected a number > 0 (episodes per demo), got {cfg.max_attempts}"
        )
    if cfg.tasks is not None and (not cfg.tasks or min(cfg.tasks) < 0):
        raise cli.ConfigError(f"tasks: expected task ids >= 0, got {cfg.tasks}")
    if cfg.expert.drop_height < 0:
        raise cli.ConfigError(f"drop_height: expected a height >= 0 (metres), got {cfg.expert.drop_height}")
    return cfg


def help_text() -> str:
    """``--help``: usage and every key with its type, default and meaning."""
    return cli.format_help(
        usage=cli.usage("generate_demos", "stemvla-demos", ARGS),
        description=cli.description(__doc__)
        + "\n\nEach key is also a flag: --num-demos 3, --tasks 0 1, --overwrite, --no-progress;"
        " --drop-height is expert.drop_height.",
        keys=cli.config_keys(GenerateConfig()),
    )


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of ``python -m stemvla.recipes.generate_demos``."""
    argv = sys.argv[1:] if argv is None else argv
    if cli.wants_help(argv):
        print(help_text())
        return
    os.environ.setdefault("MUJOCO_GL", "egl")
    results = generate(parse_args(argv))
    for task_id, path in results.items():
        n = count_demos(path) if path is not None else 0
        print(f"task {task_id}: {n} demos -> {path}")


def console_main() -> None:
    """The ``stemvla-demos`` console script."""
    from stemvla.recipes.common import run_cli

    run_cli(main)


if __name__ == "__main__":
    console_main()
