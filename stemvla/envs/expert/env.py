"""Building LIBERO envs for the scripted expert; the benchmark's tasks and their fixed init states.

Example:
    >>> from stemvla.envs.expert import make_expert_env, load_init_states
    >>> env = make_expert_env("libero_object", 0)  # doctest: +SKIP
    >>> load_init_states("libero_object", 0).shape  # doctest: +SKIP
    (50, 110)
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np


def _ensure_mujoco_gl() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


def task_bddl_path(suite: str, task_id: int) -> str:
    """Absolute path of the BDDL file of ``task_id`` in ``suite``.

    Example:
        >>> task_bddl_path("libero_object", 0).endswith(".bddl")  # doctest: +SKIP
        True
    """
    from libero.libero import get_libero_path

    task = get_benchmark(suite).get_task(task_id)
    return os.path.normpath(os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file))


def get_benchmark(suite: str) -> Any:
    """The LIBERO benchmark object of ``suite`` (e.g. ``"libero_object"``).

    Example:
        >>> get_benchmark("libero_object").n_tasks  # doctest: +SKIP
        10
    """
    _ensure_mujoco_gl()
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise ValueError(f"unknown LIBERO suite {suite!r}; known: {sorted(suites)}")
    return suites[suite]()


def load_init_states(suite: str, task_id: int) -> np.ndarray:
    """The benchmark's fixed init states of a task, ``(N, D)`` flattened MuJoCo states.

    Example:
        >>> load_init_states("libero_object", 0).shape  # doctest: +SKIP
        (50, 110)
    """
    return np.asarray(get_benchmark(suite).get_task_init_states(task_id))


def make_expert_env(
    suite: str,
    task_id: int,
    camera_size: int | None = None,
    camera_names: tuple[str, ...] = ("agentview", "robot0_eye_in_hand"),
    hard_reset: bool = False,
    **kwargs: Any,
) -> Any:
    """Build a LIBERO ``OffScreenRenderEnv`` for the expert.

    ``camera_size=None`` builds a physics-only env (no camera observations), about 10x faster per step;
    otherwise the cameras render ``camera_size`` x ``camera_size`` images. ``hard_reset=False`` keeps the
    compiled model across ``reset()`` calls (objects and fixtures are still re-placed): robosuite's hard
    reset rebuilds the model and a render context, 4-8 s per episode here.

    Example:
        >>> env = make_expert_env("libero_object", 0)  # doctest: +SKIP
        >>> env.env.action_dim  # doctest: +SKIP
        7
    """
    _ensure_mujoco_gl()
    from libero.libero.envs import OffScreenRenderEnv

    env_kwargs: dict[str, Any] = dict(bddl_file_name=task_bddl_path(suite, task_id), hard_reset=hard_reset)
    if camera_size is None:
        env_kwargs.update(use_camera_obs=False, has_offscreen_renderer=False)
    else:
        env_kwargs.update(
            camera_heights=camera_size, camera_widths=camera_size, camera_names=list(camera_names)
        )
    env_kwargs.update(kwargs)
    return OffScreenRenderEnv(**env_kwargs)
