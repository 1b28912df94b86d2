"""What a reset and ``set_init_state`` keep from the simulation before them, undone at every reset.

Used by the policy env (:mod:`stemvla.envs.libero`) and the scripted expert
(:mod:`stemvla.envs.expert`), so that an episode never depends on the one before it in the same
simulator, nor on the placement robosuite samples at reset (``tests/envs/test_episode_independence.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["clear_solver_warmstart", "reset_gripper_commands"]


def reset_gripper_commands(env: Any) -> None:
    """Zero each robosuite gripper's command ramp, as a hard reset (a new gripper model) does.

    robosuite grippers integrate their command (``PandaGripper.current_action`` moves 0.01 per
    simulation substep toward the action's sign) in the gripper *model*, which a soft reset keeps. An
    episode that ended with the hand closed (LIBERO declares success while the object is still held)
    then starts the next episode, settle steps included, with a closing command: the fingers are
    2.8 mm less open at its first observation and still opening in its first frames, unlike any
    demonstration made with hard resets (fresh placements). An episode must not depend on the one
    before it, so every reset starts from zero.
    ``env`` is a LIBERO ``OffScreenRenderEnv`` or the robosuite env inside it.

    Example:
        >>> from stemvla.envs.expert import make_expert_env  # doctest: +SKIP
        >>> env = make_expert_env("libero_object", 0)  # doctest: +SKIP
        >>> reset_gripper_commands(env); env.reset()  # doctest: +SKIP
    """
    base = getattr(env, "env", env)
    for robot in getattr(base, "robots", ()):
        grippers = getattr(robot, "gripper", None)
        for gripper in grippers.values() if isinstance(grippers, dict) else [grippers]:
            if gripper is not None and hasattr(gripper, "current_action"):
                gripper.current_action = np.zeros_like(gripper.current_action)


def clear_solver_warmstart(env: Any) -> None:
    """Zero MuJoCo's constraint-solver warm start (``qacc_warmstart``), which setting a state keeps.

    ``mj_step`` starts its solver from the accelerations of the step before. ``set_init_state`` loads
    positions and velocities, not those, so an episode's first steps start from whatever the simulator
    did last: robosuite's random placement at reset, or the previous episode. The solver then lands
    on the same contact forces to within rounding, but not bitwise, and contact amplifies the last-bit
    difference into a different episode, so the same actions from the same init state did not repeat
    across fresh envs. Call it right before ``set_init_state``; ``env`` is a LIBERO
    ``OffScreenRenderEnv`` or the robosuite env inside it.

    Example:
        >>> env = make_expert_env("libero_object", 0)  # doctest: +SKIP
        >>> env.reset(); clear_solver_warmstart(env); env.set_init_state(state)  # doctest: +SKIP
    """
    base = getattr(env, "env", env)
    base.sim.data.qacc_warmstart[:] = 0.0
