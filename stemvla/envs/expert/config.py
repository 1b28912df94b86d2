"""The expert's action convention (OSC_POSE deltas, gripper sign), its phases and its tunables.

Example:
    >>> from stemvla.envs.expert.config import ExpertConfig
    >>> ExpertConfig().pos_gain
    1.5
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

SETTLE_ACTION = np.array([0.0] * 6 + [-1.0])
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0

# OSC_POSE scales a unit action to 5 cm of position and 0.5 rad of rotation (robosuite default config).
_POS_SCALE, _ROT_SCALE = 0.05, 0.5


class Phase(enum.Enum):
    """Phases of one pick-and-place, or of one push (a knob turned, a drawer opened or closed)."""

    APPROACH = "approach"
    DESCEND = "descend"
    GRASP = "grasp"
    SLIDE = "slide"
    LIFT = "lift"
    TRANSPORT = "transport"
    LOWER = "lower"
    RELEASE = "release"
    RETREAT = "retreat"
    PUSH_APPROACH = "push_approach"
    PUSH_DESCEND = "push_descend"
    PUSH_REACH = "push_reach"
    PUSH_GRASP = "push_grasp"
    PUSH = "push"
    PUSH_RELEASE = "push_release"
    PUSH_RETREAT = "push_retreat"
    DONE = "done"


@dataclass
class ExpertConfig:
    """Tunables of :class:`ScriptedExpert` (distances in metres, per control step at 20 Hz).

    Example:
        >>> ExpertConfig(max_speed=0.02).max_speed
        0.02
    """

    pos_gain: float = 1.5
    """Commanded displacement per step as a multiple of the position error (OSC lags: it covers about a
    quarter of a commanded displacement per step)."""
    rot_gain: float = 1.0
    """Fraction of the orientation error commanded per step."""
    max_speed: float = 0.05
    """Largest commanded displacement per step with the gripper empty (0.05 = a full unit action)."""
    carry_speed: float = 0.04
    """Largest commanded displacement per step while carrying."""
    fine_speed: float = 0.015
    """Largest commanded displacement per step in the last centimetres of a descent."""
    min_command: float = 0.012
    """Smallest commanded displacement while more than 2 mm from a waypoint (OSC stalls on tiny ones)."""
    hover: float = 0.06
    """Height of the pre-grasp pose above the grasp pose."""
    clearance: float = 0.04
    """Margin of the carried object's bottom above every obstacle while transporting."""
    push_speed: float = 0.05
    """Largest commanded displacement per step while pushing a knob or a drawer."""
    min_lift: float = 0.05
    """The eef rises at least this much after a grasp (the grasp check needs 3 cm)."""
    max_lift: float = 0.4
    """The eef never carries higher than this above the grasp."""
    place_clearance: float = 0.015
    """The carried object's bottom stops this high above the target surface, then the hand opens."""
    drop_height: float = 0.0
    """For ``in`` goals whose container is a movable object (LIBERO-Object's basket): open the hand once
    the carried object's bottom is this high above the container's rim, and let it drop in, instead of
    lowering it to ``place_clearance`` above the floor. 0 (default) lowers to the floor. A policy cloned
    from floor placements learns "release when the object touches down"; when its xy is a few cm off,
    the object sits on the rim and the policy pushes down forever. Drop placements end above the rim."""
    pos_tol: float = 0.008
    """Position tolerance for reaching a waypoint."""
    yaw_tol: float = 0.08
    """Orientation tolerance (rad) before descending."""
    grasp_steps: int = 6
    """Least number of steps the gripper closes before lifting; it then waits until the fingers stall."""
    grasp_max_steps: int = 20
    """Most steps the gripper closes before lifting."""
    release_steps: int = 6
    """Steps the gripper opens before retreating."""
    phase_timeout: int = 80
    """A phase that takes longer is considered done (or failed, for a grasp)."""
    max_retries: int = 4
    """Re-grasps allowed per object."""
