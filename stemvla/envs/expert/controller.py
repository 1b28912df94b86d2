"""The scripted expert: plans the task's sub-goals and steps through each skill's phases.

Example:
    >>> from stemvla.envs.expert import ScriptedExpert, make_expert_env, load_init_states, settle
    >>> env = make_expert_env("libero_object", 1)  # doctest: +SKIP
    >>> settle(env, load_init_states("libero_object", 1)[0])  # doctest: +SKIP
    >>> expert = ScriptedExpert(env); expert.reset()  # doctest: +SKIP
    >>> expert.act().shape  # doctest: +SKIP
    (7,)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stemvla.envs.expert.articulation import _ArticulationMixin
from stemvla.envs.expert.config import SETTLE_ACTION, ExpertConfig, Phase
from stemvla.envs.expert.drag import _DragMixin
from stemvla.envs.expert.geometry import _collision_geoms, _geom_corners, _subtree_bodies
from stemvla.envs.expert.goals import _FIRST, Goal, JointGoal, PlaceGoal, parse_goals
from stemvla.envs.expert.pick_place import _PickPlaceMixin
from stemvla.envs.expert.scene import _SceneMixin


@dataclass
class ScriptedExpert(_PickPlaceMixin, _DragMixin, _ArticulationMixin, _SceneMixin):
    """Privileged pick-and-place expert for a LIBERO ``OffScreenRenderEnv`` (or ``ControlEnv``).

    Call :meth:`reset` after the env's init state is set (and the settle steps run), then :meth:`act` each
    step with nothing else: it reads the simulator directly.

    Example:
        >>> env = make_expert_env("libero_object", 1)  # doctest: +SKIP
        >>> env.reset(); env.set_init_state(load_init_states("libero_object", 1)[0])  # doctest: +SKIP
        >>> expert = ScriptedExpert(env); expert.reset()  # doctest: +SKIP
        >>> action = expert.act()  # doctest: +SKIP
        >>> action.shape  # doctest: +SKIP
        (7,)
    """

    env: Any
    config: ExpertConfig = field(default_factory=ExpertConfig)

    def __post_init__(self) -> None:
        self._offsets: dict[PlaceGoal, np.ndarray] = {}
        self.goals: list[Goal] = []
        self.phase = Phase.DONE
        self._goal_idx = 0
        self._bad_grasps: list[np.ndarray] = []
        self._tilted = False  # the hand was turned sideways (a handle) and must be top-down again
        self._regrip = False  # backing out of a drawer handle to grasp it again
        self._drawer_goals: set[PlaceGoal] = set()  # `in` an open drawer: placed where it sticks out
        self._clear_shift: dict[PlaceGoal, np.ndarray] = {}  # `clear`: the object's slide (xy) on the table

    @property
    def gave_up(self) -> bool:
        """True once a pick failed more than ``max_retries`` times."""
        return self.phase is Phase.DONE and self._goal_idx < len(self.goals)

    # ---- planning ----
    def reset(self) -> None:
        """Re-read the task and the scene; call at the start of every episode.

        Example:
            >>> expert.reset()  # doctest: +SKIP
        """
        base, model = self._base, self._model
        self.goals = parse_goals(base.parsed_problem["goal_state"])
        robot = base.robots[0]
        self._eef_site = model.site(robot.controller.eef_name).id
        self._finger_qpos = np.asarray(
            [model.jnt_qposadr[model.joint(j).id] for j in robot.gripper.joints], dtype=int
        )
        self._robot_root = model.body(robot.robot_model.root_body).id
        self._robot_bodies = _subtree_bodies(model, self._robot_root)
        names = list(base.objects_dict) + list(base.fixtures_dict)
        self._body_sets = {n: _subtree_bodies(model, base.obj_body_id[n]) for n in names}
        self._geoms = {n: _collision_geoms(model, b) for n, b in self._body_sets.items()}
        self.goals = self._expand_goals(self.goals)
        self._offsets = self._spread_shared_targets()
        for g in self.goals:  # fail now, not halfway through the episode
            if isinstance(g, PlaceGoal) and g.predicate == "in" and self._is_covered(g.target):
                raise NotImplementedError(
                    f"scripted expert: putting {g.obj!r} in {g.target!r} (under a ceiling, where a top-down "
                    "carry cannot reach) is not done"
                )
            if isinstance(g, JointGoal):
                j = self._joint_of(g.target)
                door = model.jnt_type[j] == 3  # mjJNT_HINGE
                if g.predicate in ("open", "close") and model.jnt_type[j] != 2 and not door:
                    raise NotImplementedError(
                        f"scripted expert: {g.predicate} {g.target!r}: expected a slide (drawer) or hinge "
                        f"(door) joint, got MuJoCo joint type {int(model.jnt_type[j])}"
                    )
        self._goal_idx = 0
        self._tilted = False
        self._start_goal()

    def _expand_goals(self, goals: list[Goal]) -> list[Goal]:
        """The goals the scene needs beyond the parsed ones: a drawer that something goes ``in`` is opened
        first (LIBERO-Goal "open the top drawer and put the bowl inside" only states the ``In``; an open
        drawer is skipped when its turn comes). If that drawer, once open, would stand over the object, a
        ``clear`` goal first slides the object out of its way (:meth:`_plan_clearance`). An ``on`` goal
        whose object is a plate (too wide to grasp across, too flat for a rim grasp) going to a table
        region becomes a ``drag`` over the table (:meth:`_plan_drag`)."""
        out, opens, clears = [], [], []
        self._drawer_goals = set()
        self._clear_shift = {}
        for g in goals:
            if not isinstance(g, PlaceGoal):
                out.append(g)
            elif g.predicate == "in" and self._is_drawer(g.target):
                depth = float(
                    np.ptp(self._points(g.obj).reshape(-1, 3)[:, :2] @ self._drawer_out(g.target)[:2])
                )
                opens.append(JointGoal("open", g.target, room=depth + 0.035))
                self._drawer_goals.add(g)
                shift = self._plan_clearance(g.obj, g.target, depth + 0.035)
                if shift is not None:  # the open drawer would stand over the object: move it first
                    clear = PlaceGoal("clear", g.obj, g.target)
                    self._clear_shift[clear] = shift
                    clears.append(clear)
                out.append(g)
            elif g.predicate == "on" and self._is_dragged(g):
                out.append(PlaceGoal("drag", g.obj, g.target))
            else:
                out.append(g)
        opens = [g for g in dict.fromkeys(opens) if g not in out]
        first = [g for g in out if isinstance(g, JointGoal) and g.predicate in _FIRST]
        return first + clears + opens + out[len(first) :]

    def _is_drawer(self, target: str) -> bool:
        """Whether ``target`` is a region site that moves with a slide joint (a drawer's inside)."""
        joints = getattr(self._base.object_sites_dict.get(target), "joints", None)
        return bool(joints) and int(self._model.jnt_type[self._model.joint(joints[0]).id]) == 2  # mjJNT_SLIDE

    def _is_covered(self, target: str) -> bool:
        """Whether region ``target`` (not a drawer's) has a ceiling of its own object over its centre (the
        microwave's cavity), which a hand holding the object from above cannot go under."""
        site = self._base.object_sites_dict.get(target)
        if site is None or self._is_drawer(target):
            return False
        geoms = self._geoms.get(site.parent_name, np.zeros(0, dtype=int))
        if not len(geoms):
            return False
        centre = self._base.sim.data.get_site_xpos(target)
        corners = _geom_corners(self._model, self._data, geoms)
        lo, hi = corners.min(1), corners.max(1)
        over = (
            (lo[:, 0] <= centre[0])
            & (centre[0] <= hi[:, 0])
            & (lo[:, 1] <= centre[1])
            & (centre[1] <= hi[:, 1])
        )
        return bool((over & (lo[:, 2] > centre[2])).any())

    def _spread_shared_targets(self) -> dict[PlaceGoal, np.ndarray]:
        """Side-by-side spots for objects that go to the same region (two moka pots on one stove
        burner): evenly spaced along the region's long axis, at most one object width + 1.5 cm apart."""
        base, out = self._base, {}
        groups: dict[str, list[PlaceGoal]] = {}
        for g in self.goals:
            if isinstance(g, PlaceGoal) and g.predicate != "clear" and g.target in base.object_sites_dict:
                groups.setdefault(g.target, []).append(g)
        for region, goals in groups.items():
            if len(goals) < 2:
                continue
            half = np.asarray(base.object_sites_dict[region].size, dtype=float)[:2]
            i = int(np.argmax(half))
            axis = base.sim.data.get_site_xmat(region)[:2, i]
            axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
            width = max(float(np.ptp(self._points(g.obj).reshape(-1, 3)[:, :2] @ axis)) for g in goals)
            step = min(2.0 * max(half[i] - 0.02, 0.0) / (len(goals) - 1), width + 0.015)
            for k, g in enumerate(goals):
                out[g] = axis * step * (k - (len(goals) - 1) / 2.0)
        return out

    def _start_goal(self) -> None:
        self._retries = 0
        self._regrip = False  # backing out of a drawer handle to grasp it again
        self._bad_grasps = []
        if self._goal_idx >= len(self.goals):
            self._set_phase(Phase.DONE)
            return
        goal = self.goals[self._goal_idx]
        if isinstance(goal, PlaceGoal) and goal.predicate != "drag":
            self._set_phase(Phase.APPROACH)
            self._grasp = self._plan_grasp(goal.obj)
        else:  # the push phases: a knob, a drawer, or a plate dragged over the table
            plan = {
                "turnon": self._plan_knob, "open": self._plan_open, "close": self._plan_close,
                "drag": self._plan_drag,
            }  # fmt: skip
            self._push = plan[goal.predicate](goal)
            # already so (the stove starts on in some LIBERO-10 scenes, a drawer may start open)
            if (self._push.holds or self._push.done)():
                self._goal_idx += 1
                self._start_goal()
                return
            self._set_phase(Phase.PUSH_APPROACH)

    def _set_phase(self, phase: Phase) -> None:
        self.phase = phase
        self._phase_steps = 0
        self._z_history: list[float] = []

    def act(self, obs: Any = None) -> np.ndarray:
        """The next 7-D action (``obs`` is ignored: the expert reads the simulator).

        Example:
            >>> expert.act().shape  # doctest: +SKIP
            (7,)
        """
        self._phase_steps += 1
        if self.phase is Phase.DONE:
            return SETTLE_ACTION.copy()
        goal = self.goals[self._goal_idx]
        return getattr(self, f"_act_{self.phase.value}")(goal)
