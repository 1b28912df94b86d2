"""The LIBERO evaluation protocol of one task: which suite, instruction and init states it runs, and
the checks that refuse a bad protocol setting in one line.

Example:
    >>> from stemvla.configs.train import EvalConfig
    >>> max_steps_for(EvalConfig(suite="libero_goal")), PERTURBATIONS
    (300, ('swap', 'lan', 'object', 'task'))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from stemvla.configs.train import ConfigError, EvalConfig
from stemvla.envs.suites import SUITE_MAX_STEPS

__all__ = [
    "INSTRUCTION_MODES",
    "PERTURBATIONS",
    "TaskProtocol",
    "check_protocol",
    "check_suite_tasks",
    "max_steps_for",
    "task_protocol",
]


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


def max_steps_for(cfg: EvalConfig) -> int:
    """The episode step limit: ``cfg.max_steps`` when set, else the suite's standard one."""
    if cfg.max_steps > 0:
        return cfg.max_steps
    if cfg.suite not in SUITE_MAX_STEPS:
        raise ConfigError(f"no standard step limit for suite {cfg.suite!r}; set max_steps=<int>")
    return SUITE_MAX_STEPS[cfg.suite]
