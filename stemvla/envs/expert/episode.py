"""Expert episodes: settle an init state, run the expert until success, record actions and states;
fixture poses for an exact replay; DART-style correlated action noise.

Example:
    >>> from stemvla.envs.expert import make_expert_env, load_init_states, run_expert_episode
    >>> env = make_expert_env("libero_object", 0)  # doctest: +SKIP
    >>> run_expert_episode(env, load_init_states("libero_object", 0)[0], 280).success  # doctest: +SKIP
    True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stemvla.envs.expert.config import SETTLE_ACTION, ExpertConfig, Phase
from stemvla.envs.expert.controller import ScriptedExpert
from stemvla.envs.soft_reset import clear_solver_warmstart, reset_gripper_commands
from stemvla.envs.suites import SETTLE_STEPS as NUM_SETTLE_STEPS

_DONE_PATIENCE = 15  # steps an episode waits for success once every sub-goal is carried out


@dataclass
class EpisodeResult:
    """One expert episode: ``states[t]`` is the flattened MuJoCo state before ``actions[t]``.

    ``states[0]`` is the state after the settle steps (the demo's ``init_state``); ``success_step`` is the
    index of the action after which ``check_success`` first held (``len(actions) - 1`` on success).
    ``actions`` are the expert's commands (the labels); with ``action_noise`` the env executed
    ``executed_actions`` instead (``None`` when they are the same).

    Example:
        >>> r = EpisodeResult(success=False, actions=np.zeros((0, 7)), states=np.zeros((0, 110)))
        >>> r.num_steps
        0
    """

    success: bool
    actions: np.ndarray
    states: np.ndarray
    executed_actions: np.ndarray | None = None
    success_step: int | None = None
    phases: list[str] = field(default_factory=list)

    @property
    def num_steps(self) -> int:
        return int(len(self.actions))


def fixture_poses(env: Any) -> dict[str, list[float]]:
    """Poses of the scene's fixtures (cabinet, stove, ...), ``{name: [x, y, z, qw, qx, qy, qz]}``.

    ``env.reset()`` re-places fixtures by changing the *model* (``body_pos`` / ``body_quat``), which the
    flattened MuJoCo state does not hold: replaying a stored state exactly needs these too.

    Example:
        >>> poses = fixture_poses(env)  # doctest: +SKIP
        >>> restore_fixtures(other_env, poses)  # doctest: +SKIP
    """
    base = env.env
    model = base.sim.model._model
    out = {}
    for name in base.fixtures_dict:
        b = base.obj_body_id[name]
        out[name] = [float(v) for v in (*model.body_pos[b], *model.body_quat[b])]
    return out


def restore_fixtures(env: Any, poses: dict[str, list[float]]) -> None:
    """Put the fixtures back where :func:`fixture_poses` found them (call after ``env.reset()``, before
    ``env.set_init_state``).

    Example:
        >>> env.reset(); restore_fixtures(env, poses); env.set_init_state(init_state)  # doctest: +SKIP
    """
    base = env.env
    model = base.sim.model._model
    for name, pose in poses.items():
        if name not in base.obj_body_id:
            raise KeyError(
                f"restore_fixtures: no fixture {name!r} in this env (has {sorted(base.fixtures_dict)})"
            )
        b = base.obj_body_id[name]
        model.body_pos[b] = pose[:3]
        model.body_quat[b] = pose[3:]
    base.sim.forward()


def settle(
    env: Any,
    init_state: np.ndarray | None,
    num_steps: int = NUM_SETTLE_STEPS,
    on_reset: Callable[[Any], None] | None = None,
) -> None:
    """Reset ``env``, set ``init_state`` and run the standard no-op settle steps (gripper open).

    ``init_state=None`` keeps the placement ``env.reset()`` sampled (seed ``np.random`` before);
    ``on_reset(env)`` runs right after the reset (e.g. to turn cameras off).

    Example:
        >>> settle(env, load_init_states("libero_object", 0)[0])  # doctest: +SKIP
    """
    if init_state is None and not getattr(env.env, "hard_reset", True):
        raise ValueError(
            "settle: init_state=None needs an env built with hard_reset=True: a soft reset places objects "
            "that stand on others (e.g. a bowl on a cabinet) from stale positions"
        )
    reset_gripper_commands(env)  # a soft reset keeps the last episode's gripper command
    env.reset()
    if on_reset is not None:
        on_reset(env)
    if init_state is not None:
        clear_solver_warmstart(env)  # else the first steps start from the placement reset() sampled
        env.set_init_state(init_state)
    for _ in range(num_steps):
        env.step(SETTLE_ACTION.copy())


def run_expert_episode(
    env: Any,
    init_state: np.ndarray | None,
    max_steps: int,
    config: ExpertConfig | None = None,
    settle_steps: int = NUM_SETTLE_STEPS,
    on_reset: Callable[[Any], None] | None = None,
    action_noise: float = 0.0,
    noise_seed: int | None = None,
) -> EpisodeResult:
    """Run the expert from ``init_state`` (``None``: a fresh ``env.reset()`` placement) until success or
    ``max_steps`` policy steps, after the settle steps.

    ``action_noise > 0`` perturbs the *executed* arm command with temporally correlated Gaussian noise
    (:func:`correlated_noise`: std ``action_noise`` on x/y/z, half on the rotations, the gripper
    untouched) while ``actions`` keep the expert's clean commands: DART-style demonstrations
    (Laskey et al. 2017). The closed-loop expert corrects the drift, so the demos show recoveries from
    the off-trajectory states a cloned policy drifts into.

    Example:
        >>> r = run_expert_episode(env, load_init_states("libero_object", 0)[0], 280)  # doctest: +SKIP
        >>> r.success, r.actions.shape[1]  # doctest: +SKIP
        (True, 7)
    """
    settle(env, init_state, settle_steps, on_reset)
    expert = ScriptedExpert(env, config or ExpertConfig())
    expert.reset()
    noise = correlated_noise(max_steps, action_noise, noise_seed) if action_noise > 0 else None
    actions, executed, states, phases = [], [], [], []
    success_step, idle = None, 0
    for t in range(max_steps):
        states.append(env.sim.get_state().flatten())
        phases.append(expert.phase.value)
        action = expert.act()
        actions.append(action)
        if noise is not None:
            action = action.copy()
            action[:6] = np.clip(action[:6] + noise[t], -1.0, 1.0)
            executed.append(action)
        env.step(action)
        if env.check_success():
            success_step = t
            break
        idle = idle + 1 if expert.phase is Phase.DONE else 0
        if expert.gave_up or idle > _DONE_PATIENCE:
            break
    return EpisodeResult(
        success=success_step is not None,
        actions=np.asarray(actions, dtype=np.float64).reshape(-1, 7),
        states=np.asarray(states, dtype=np.float64),
        success_step=success_step,
        phases=phases,
        executed_actions=np.asarray(executed, dtype=np.float64).reshape(-1, 7) if noise is not None else None,
    )


def correlated_noise(
    num_steps: int, std: float, seed: int | None = None, correlation: float = 0.9
) -> np.ndarray:
    """``[num_steps, 6]`` AR(1) noise for the arm command: stationary std ``std`` on x/y/z and ``std / 2``
    on the rotations, step-to-step correlation ``correlation`` (about 10 steps = 0.5 s at 0.9).

    Independent noise would average out in the OSC controller's lag; correlated noise moves the arm
    off the expert's path by a few centimetres before the expert pulls it back.

    Example:
        >>> correlated_noise(500, 0.2, seed=0)[:, :3].std().round(1)
        np.float64(0.2)
    """
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5]) * std
    innovation = rng.standard_normal((num_steps, 6)) * scale * np.sqrt(1 - correlation**2)
    out = np.empty((num_steps, 6))
    current = rng.standard_normal(6) * scale
    for t in range(num_steps):
        current = correlation * current + innovation[t]
        out[t] = current
    return out
