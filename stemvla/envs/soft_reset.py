"""What a robosuite soft reset keeps and a hard reset does not, undone at every reset.

Used by the policy env (:mod:`stemvla.envs.libero`) and the scripted expert
(:mod:`stemvla.envs.expert`), so that an episode never depends on the one before it in the same
simulator (``tests/envs/test_episode_independence.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["reset_gripper_commands"]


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
