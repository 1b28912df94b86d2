"""Sub-goals of a LIBERO task, parsed from its BDDL goal state, in the order the expert carries them out.

Example:
    >>> from stemvla.envs.expert.goals import parse_goals
    >>> parse_goals([["on", "bowl_1", "plate_1"]])
    [PlaceGoal(predicate='on', obj='bowl_1', target='plate_1')]
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class PlaceGoal:
    """One pick-and-place sub-goal parsed from the BDDL goal: put ``obj`` on / in ``target``. The expert
    adds ``clear`` goals of its own: slide ``obj`` over the table out of the way of drawer ``target``; and
    turns an ``on`` of a plate into a table region into ``drag``: slide it there, pressed by the fingertips.

    Example:
        >>> PlaceGoal("on", "akita_black_bowl_1", "plate_1")
        PlaceGoal(predicate='on', obj='akita_black_bowl_1', target='plate_1')
    """

    predicate: str
    obj: str
    target: str


@dataclass(frozen=True)
class JointGoal:
    """An articulation sub-goal: ``turnon`` a knob, ``open`` or ``close`` a drawer (of object / region
    ``target``).

    Example:
        >>> JointGoal("close", "white_cabinet_1_bottom_region")
        JointGoal(predicate='close', target='white_cabinet_1_bottom_region')
    """

    predicate: str
    target: str
    room: float = field(default=0.0, repr=False)
    """``open`` only: pull the drawer out this far (m) instead of past LIBERO's "open" threshold (a
    drawer opened for an ``In`` goal: just enough for the object, so the drawer front stays out of the
    hand's way while it picks the object from in front of the cabinet)."""


Goal = PlaceGoal | JointGoal
_FIRST, _LAST = ("turnon", "open"), ("close",)


def parse_goals(goal_state: list[list[str]]) -> list[Goal]:
    """Sub-goals from a parsed BDDL ``goal_state``, in execution order: knobs and opening first, then the
    pick-and-places, then closing (so a drawer is closed after something was put in it). Raise
    ``NotImplementedError`` for predicates the expert cannot do (e.g. ``Turnoff``).

    Example:
        >>> parse_goals([["close", "cab_region"], ["in", "bowl_1", "cab_region"], ["turnon", "stove_1"]])
        [JointGoal(predicate='turnon', target='stove_1'), PlaceGoal(predicate='in', obj='bowl_1', target='cab_region'), JointGoal(predicate='close', target='cab_region')]
    """
    first, places, last = [], [], []
    for pred in goal_state:
        name = pred[0].lower()
        if name in ("on", "in") and len(pred) == 3:
            places.append(PlaceGoal(name, pred[1], pred[2]))
        elif name in _FIRST + _LAST and len(pred) == 2:
            (first if name in _FIRST else last).append(JointGoal(name, pred[1]))
        else:
            raise NotImplementedError(f"scripted expert: unsupported goal predicate {pred!r}")
    return first + places + last


def parse_place_goals(goal_state: list[list[str]]) -> list[PlaceGoal]:
    """Only pick-and-place sub-goals (raise on any other predicate).

    Example:
        >>> parse_place_goals([["in", "milk_1", "basket_1_contain_region"]])
        [PlaceGoal(predicate='in', obj='milk_1', target='basket_1_contain_region')]
    """
    goals = parse_goals(goal_state)
    for g in goals:
        if not isinstance(g, PlaceGoal):
            raise NotImplementedError(f"scripted expert: not a pick-and-place goal: {g}")
    return goals  # type: ignore[return-value]
