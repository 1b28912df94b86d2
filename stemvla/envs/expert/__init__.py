"""A scripted pick-and-place expert for LIBERO that reads privileged simulator state.

The expert parses the task's BDDL goal (``(On obj target)``, ``(In obj region)``, ``(Turnon knob)``,
``(Open drawer)``, ...), reads object poses and collision geometry from the MuJoCo model, and drives the
OSC_POSE delta controller (7-D actions in ``[-1, 1]``: 3 position deltas, 3 rotation deltas, gripper
``-1`` open / ``+1`` close) through each skill's phases. See docs/expert.md.

Modules, by concern (like torchrl's ``envs/transforms``):

- ``env``: LIBERO envs for the expert, the benchmark's tasks and init states;
- ``geometry``: collision boxes, body subtrees, the hand's geometry, rotations (pure numpy);
- ``goals``: BDDL goal state -> ordered sub-goals;
- ``config``: action convention, phases, :class:`ExpertConfig`;
- ``scene``: simulator access, obstacles, ray casts and the servo shared by every skill;
- ``pick_place``, ``articulation`` and ``drag``: the skills (pick-and-place; knobs and drawers; a plate
  dragged over the table);
- ``controller``: :class:`ScriptedExpert`, which sequences the sub-goals;
- ``episode``: settling an init state, running an episode, fixture poses, correlated noise.

Example:
    >>> from stemvla.envs.expert import make_expert_env, run_expert_episode, load_init_states
    >>> env = make_expert_env("libero_object", 0)  # doctest: +SKIP
    >>> result = run_expert_episode(env, load_init_states("libero_object", 0)[0], max_steps=280)  # doctest: +SKIP
    >>> result.success  # doctest: +SKIP
    True
"""

from stemvla.envs.expert.config import GRIPPER_CLOSE, GRIPPER_OPEN, SETTLE_ACTION, ExpertConfig, Phase
from stemvla.envs.expert.controller import ScriptedExpert
from stemvla.envs.expert.env import get_benchmark, load_init_states, make_expert_env, task_bddl_path
from stemvla.envs.expert.episode import (
    EpisodeResult,
    correlated_noise,
    fixture_poses,
    restore_fixtures,
    run_expert_episode,
    settle,
)
from stemvla.envs.expert.geometry import _clearance, _mat_to_axis_angle, _rot_z, _yaw_for_closing_axis
from stemvla.envs.expert.goals import Goal, JointGoal, PlaceGoal, parse_goals, parse_place_goals
from stemvla.envs.suites import SUITE_MAX_STEPS

__all__ = [
    "GRIPPER_CLOSE",
    "GRIPPER_OPEN",
    "SETTLE_ACTION",
    "SUITE_MAX_STEPS",
    "EpisodeResult",
    "ExpertConfig",
    "Goal",
    "JointGoal",
    "Phase",
    "PlaceGoal",
    "ScriptedExpert",
    "_clearance",
    "_mat_to_axis_angle",
    "_rot_z",
    "_yaw_for_closing_axis",
    "correlated_noise",
    "fixture_poses",
    "get_benchmark",
    "load_init_states",
    "make_expert_env",
    "parse_goals",
    "parse_place_goals",
    "restore_fixtures",
    "run_expert_episode",
    "settle",
    "task_bddl_path",
]
