"""A scripted pick-and-place expert for LIBERO that reads privileged simulator state.

The expert parses the task's BDDL goal (``(On obj target)``, ``(In obj region)``), reads object poses and
collision geometry from the MuJoCo model, and drives the OSC_POSE delta controller (7-D actions in
``[-1, 1]``: 3 position deltas, 3 rotation deltas, gripper ``-1`` open / ``+1`` close) through the phases
approach, descend, grasp, lift, transport, lower, release and retreat. A failed grasp (the object does not
rise with the hand) restarts the pick.

Grasps are top-down. An object narrower than the open gripper is grasped across its narrowest horizontal
axis, just below its top (flat boxes as low as the fingers allow); a wider object (a bowl) is grasped by
the rim point nearest to the hand, with the fingers closing radially.

Example:
    >>> from stemvla.envs.expert import make_expert_env, run_expert_episode, load_init_states
    >>> env = make_expert_env("libero_object", 0)  # doctest: +SKIP
    >>> result = run_expert_episode(env, load_init_states("libero_object", 0)[0], max_steps=280)  # doctest: +SKIP
    >>> result.success  # doctest: +SKIP
    True
"""

from __future__ import annotations

import enum
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stemvla.envs.suites import SETTLE_STEPS as NUM_SETTLE_STEPS
from stemvla.envs.suites import SUITE_MAX_STEPS  # noqa: F401  (re-exported: the expert's step limits)

_DONE_PATIENCE = 15  # steps an episode waits for success once every sub-goal is carried out
SETTLE_ACTION = np.array([0.0] * 6 + [-1.0])
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0

# OSC_POSE scales a unit action to 5 cm of position and 0.5 rad of rotation (robosuite default config).
_POS_SCALE, _ROT_SCALE = 0.05, 0.5
# Panda hand geometry relative to the grip site (the eef position), measured on the LIBERO model.
_FINGER_BELOW_EEF = 0.013  # the fingertips reach this far below the eef site
_MAX_OPEN_WIDTH = 0.068  # largest object width the open fingers (~7.8 cm gap) take with margin
_GRASP_DEPTH = 0.028  # how far below an object's top the eef goes for a grasp across the object
_RIM_DEPTH = 0.016  # the same for a rim grasp
# Top-down orientation of the grip site (the frame OSC controls) at yaw 0; the fingers close along the
# site's x axis, here world y.
_PALM_ABOVE_EEF = 0.022  # the palm's collision box starts this far above the eef site
_FINGER_REACH = 0.045  # distance from the grasp centre to the middle of an open finger
_MIN_CLEARANCE = 0.015  # an open finger this far from other objects does not touch them
_R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _ensure_mujoco_gl() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


# --------------------------------------------------------------------------------------------------------
# Environment helpers
# --------------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------------
# Geometry helpers (pure numpy on a MuJoCo model/data)
# --------------------------------------------------------------------------------------------------------


def _subtree_bodies(model: Any, root: int) -> set[int]:
    """Ids of ``root`` and every body below it."""
    out = {root}
    for b in range(root + 1, model.nbody):
        if int(model.body_parentid[b]) in out:
            out.add(b)
    return out


def _collision_geoms(model: Any, bodies: set[int]) -> np.ndarray:
    """Ids of the colliding geoms that belong to ``bodies``."""
    ids = [
        g
        for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]
    return np.asarray(ids, dtype=int)


_CORNERS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T


def _geom_corners(model: Any, data: Any, geoms: np.ndarray) -> np.ndarray:
    """World corners ``(G, 8, 3)`` of the geoms' local bounding boxes."""
    center = model.geom_aabb[geoms, :3]
    half = model.geom_aabb[geoms, 3:]
    local = center[:, None, :] + _CORNERS[None] * half[:, None, :]
    rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
    return data.geom_xpos[geoms][:, None, :] + np.einsum("gij,gkj->gki", rot, local)


def _clearance(point: np.ndarray, boxes: np.ndarray) -> float:
    """Distance in xy from ``point`` to the nearest rectangle of ``boxes`` (0 inside one, inf if none)."""
    if not len(boxes):
        return float("inf")
    dx = np.maximum(np.maximum(boxes[:, 0] - point[0], point[0] - boxes[:, 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[:, 1] - point[1], point[1] - boxes[:, 3]), 0.0)
    return float(np.sqrt(dx * dx + dy * dy).min())


def _yaw_for_closing_axis(axis_xy: np.ndarray, current_yaw: float) -> float:
    """Hand yaw whose fingers close along ``axis_xy``, the one of the two nearest to ``current_yaw``."""
    yaw = float(np.arctan2(-axis_xy[0], axis_xy[1]))
    candidates = [yaw + k * np.pi for k in (-2, -1, 0, 1)]
    candidates = [c for c in candidates if -np.pi / 2 - 1e-6 <= c <= np.pi / 2 + 1e-6] or [yaw]
    return min(candidates, key=lambda c: abs(c - current_yaw))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _mat_to_axis_angle(mat: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (angle in ``[0, pi]``)."""
    cos = np.clip((np.trace(mat) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([mat[2, 1] - mat[1, 2], mat[0, 2] - mat[2, 0], mat[1, 0] - mat[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-6:  # angle close to pi: axis from the diagonal
        axis = np.sqrt(np.clip((np.diag(mat) + 1.0) / 2.0, 0.0, None))
        norm = np.linalg.norm(axis)
    return axis / norm * angle


# --------------------------------------------------------------------------------------------------------
# Goals
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaceGoal:
    """One pick-and-place sub-goal parsed from the BDDL goal: put ``obj`` on / in ``target``.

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


# --------------------------------------------------------------------------------------------------------
# The expert
# --------------------------------------------------------------------------------------------------------


class Phase(enum.Enum):
    """Phases of one pick-and-place, or of one push (a knob turned, a drawer opened or closed)."""

    APPROACH = "approach"
    DESCEND = "descend"
    GRASP = "grasp"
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


@dataclass
class _Grasp:
    pos: np.ndarray  # eef target position
    yaw: float


@dataclass
class ScriptedExpert:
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
        self._drawer_goals: set[PlaceGoal] = set()  # `in` an open drawer: placed where it sticks out

    @property
    def gave_up(self) -> bool:
        """True once a pick failed more than ``max_retries`` times."""
        return self.phase is Phase.DONE and self._goal_idx < len(self.goals)

    # ---- simulator access ----
    @property
    def _base(self) -> Any:
        return self.env.env if hasattr(self.env, "env") else self.env

    @property
    def _model(self) -> Any:
        return self._base.sim.model._model

    @property
    def _data(self) -> Any:
        return self._base.sim.data._data

    def _eef(self) -> tuple[np.ndarray, np.ndarray]:
        """Current eef (grip site) position and rotation matrix."""
        site = self._eef_site
        return self._data.site_xpos[site].copy(), self._data.site_xmat[site].reshape(3, 3).copy()

    def _tilt(self) -> float:
        """Angle (rad) between the fingers' direction and straight down."""
        return float(np.arccos(np.clip(-self._eef()[1][2, 2], -1.0, 1.0)))

    def _eef_yaw(self) -> float:
        closing = self._eef()[1][:, 0]
        return float(np.arctan2(-closing[0], closing[1]))

    def _gripper_width(self) -> float:
        q = self._data.qpos[self._finger_qpos]
        return float(abs(q[0]) + abs(q[1]))

    def _points(self, name: str) -> np.ndarray:
        """World collision-box corners ``(G, 8, 3)`` of object / fixture ``name``."""
        return _geom_corners(self._model, self._data, self._geoms[name])

    def _body_pos(self, name: str) -> np.ndarray:
        return self._data.xpos[self._base.obj_body_id[name]].copy()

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
            if isinstance(g, JointGoal):
                j = self._joint_of(g.target)
                if g.predicate in ("open", "close") and model.jnt_type[j] != 2:  # mjJNT_SLIDE
                    raise NotImplementedError(
                        f"scripted expert: {g.predicate} {g.target!r} (not a drawer) is not done"
                    )
        self._goal_idx = 0
        self._tilted = False
        self._start_goal()

    def _expand_goals(self, goals: list[Goal]) -> list[Goal]:
        """The goals the scene needs beyond the parsed ones: a drawer that something goes ``in`` is opened
        first (LIBERO-Goal "open the top drawer and put the bowl inside" only states the ``In``; an open
        drawer is skipped when its turn comes). An ``on`` goal whose object is a plate (too wide to grasp
        across, too flat for a rim grasp) going to a table region needs a push: not done, it raises."""
        out, opens = [], []
        self._drawer_goals = set()
        for g in goals:
            if not isinstance(g, PlaceGoal):
                out.append(g)
            elif g.predicate == "in" and self._is_drawer(g.target):
                depth = float(
                    np.ptp(self._points(g.obj).reshape(-1, 3)[:, :2] @ self._drawer_out(g.target)[:2])
                )
                opens.append(JointGoal("open", g.target, room=depth + 0.035))
                self._drawer_goals.add(g)
                out.append(g)
            elif g.predicate == "on" and self._is_pushed(g):
                raise NotImplementedError(
                    f"scripted expert: pushing {g.obj!r} over the table to {g.target!r} is not done"
                )
            else:
                out.append(g)
        opens = [g for g in dict.fromkeys(opens) if g not in out]
        first = [g for g in out if isinstance(g, JointGoal) and g.predicate in _FIRST]
        return first + opens + out[len(first) :]

    def _is_drawer(self, target: str) -> bool:
        """Whether ``target`` is a region site that moves with a slide joint (a drawer's inside)."""
        joints = getattr(self._base.object_sites_dict.get(target), "joints", None)
        return bool(joints) and int(self._model.jnt_type[self._model.joint(joints[0]).id]) == 2  # mjJNT_SLIDE

    def _is_pushed(self, goal: PlaceGoal) -> bool:
        """Whether ``goal`` (``on``) slides its object instead of carrying it: a flat object (under 3 cm)
        wider than the open fingers both ways, going to a region on the surface it stands on."""
        if goal.target not in self._base.object_sites_dict or not len(self._geoms.get(goal.obj, ())):
            return False
        pts = self._points(goal.obj).reshape(-1, 3)
        width = float(np.ptp(pts[:, :2], axis=0).min())
        region_z = float(self._base.sim.data.get_site_xpos(goal.target)[2])
        flat = np.ptp(pts[:, 2]) < 0.03 and width > _MAX_OPEN_WIDTH
        return bool(flat and abs(region_z - pts[:, 2].min()) < 0.03)

    def _spread_shared_targets(self) -> dict[PlaceGoal, np.ndarray]:
        """Side-by-side spots for objects that go to the same region (two moka pots on one stove
        burner): evenly spaced along the region's long axis, at most one object width + 1.5 cm apart."""
        base, out = self._base, {}
        groups: dict[str, list[PlaceGoal]] = {}
        for g in self.goals:
            if isinstance(g, PlaceGoal) and g.target in base.object_sites_dict:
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
        self._bad_grasps = []
        if self._goal_idx >= len(self.goals):
            self._set_phase(Phase.DONE)
            return
        goal = self.goals[self._goal_idx]
        if isinstance(goal, PlaceGoal):
            self._set_phase(Phase.APPROACH)
            self._grasp = self._plan_grasp(goal.obj)
        else:
            plan = {"turnon": self._plan_knob, "open": self._plan_open, "close": self._plan_close}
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

    def _z_stalled(self, z: float, window: int = 6, eps: float = 0.002) -> bool:
        """Whether the eef went down less than ``eps`` over the last ``window`` steps of this phase."""
        self._z_history.append(float(z))
        return len(self._z_history) > window and self._z_history[-window - 1] - z < eps

    def _plan_grasp(self, obj: str) -> _Grasp:
        """Grasp pose for ``obj`` from its current collision geometry."""
        corners = self._points(obj)
        pts = corners.reshape(-1, 3)
        top, bottom = pts[:, 2].max(), pts[:, 2].min()
        eef_pos, _ = self._eef()
        z = max(bottom + _FINGER_BELOW_EEF + 0.003, top - _GRASP_DEPTH)
        band = corners[(corners[..., 2].max(1) > z - 0.005) & (corners[..., 2].min(1) < z + 0.012)]
        band_pts = band.reshape(-1, 3)[:, :2] if band.size else pts[:, :2]
        angles = np.linspace(0.0, np.pi, 36, endpoint=False)
        dirs = np.stack([np.cos(angles), np.sin(angles)], 1)
        proj = band_pts @ dirs.T  # (N, A)
        widths = proj.max(0) - proj.min(0)
        k = int(np.argmin(widths))
        if widths[k] > _MAX_OPEN_WIDTH:
            return self._plan_rim_grasp(corners, top, eef_pos, obj)
        # the narrowest direction first, then ever more turned ones that still fit the open fingers: the
        # first whose hand and fingers touch no other object (the palm spans 21 cm along the closing axis)
        best: tuple[int, _Grasp] | None = None
        for off in (0, 1, -1, 2, -2, 3, -3, 4, -4, 5, -5, 6, -6):
            i = (k + off) % len(angles)
            if widths[i] > _MAX_OPEN_WIDTH:
                continue
            axis, perp = dirs[i], np.array([-dirs[i][1], dirs[i][0]])
            pp = band_pts @ perp
            xy = axis * 0.5 * (proj[:, i].max() + proj[:, i].min()) + perp * 0.5 * (pp.max() + pp.min())
            grasp = _Grasp(np.array([xy[0], xy[1], z]), _yaw_for_closing_axis(axis, self._eef_yaw()))
            hits = self._hand_hits(grasp, obj)
            if best is None or hits < best[0]:
                best = (hits, grasp)
            if hits == 0:
                break
        assert best is not None
        return best[1]

    def _hand_hits(self, grasp: _Grasp, obj: str) -> int:
        """How many sample points of the open hand at ``grasp`` fall inside other objects' geoms."""
        close = np.array([-np.sin(grasp.yaw), np.cos(grasp.yaw)])  # the fingers' closing axis in xy
        side = np.array([close[1], -close[0]])
        xy, z = grasp.pos[:2], grasp.pos[2]
        hits = 0
        for along, across, z_low in (
            (np.linspace(-0.105, 0.105, 15), np.linspace(-0.04, 0.04, 5), z + _PALM_ABOVE_EEF),  # the palm
            (np.array([-0.053, -0.045, -0.037, 0.037, 0.045, 0.053]), np.linspace(-0.009, 0.009, 3),
             z - _FINGER_BELOW_EEF),  # the open fingers
        ):  # fmt: skip
            boxes = self._obstacle_boxes(obj, z_low)
            if not len(boxes):
                continue
            pts = xy + along[:, None, None] * close + across[None, :, None] * side
            pts = pts.reshape(-1, 2)
            inside = (pts[:, None, 0] > boxes[None, :, 0] - 0.004) & (
                pts[:, None, 0] < boxes[None, :, 2] + 0.004
            )
            inside &= (pts[:, None, 1] > boxes[None, :, 1] - 0.004) & (
                pts[:, None, 1] < boxes[None, :, 3] + 0.004
            )
            hits += int(inside.any(1).sum())
        return hits

    def _plan_rim_grasp(self, corners: np.ndarray, top: float, eef_pos: np.ndarray, obj: str) -> _Grasp:
        """Grasp a wide object by a rim geom, fingers closing radially: the nearest one to the hand whose
        outer finger stays clear of other objects (else the clearest)."""
        pts = corners.reshape(-1, 3)
        center = 0.5 * (pts[:, :2].max(0) + pts[:, :2].min(0))
        geom_xy = corners[..., :2].mean(1)
        geom_top = corners[..., 2].max(1)
        radius = np.linalg.norm(geom_xy - center, axis=1)
        rim = (geom_top > top - 0.01) & (radius > 0.6 * radius.max())
        if not rim.any():  # the top is a knob or a lid handle near the middle (a moka pot): grasp that
            return self._plan_part_grasp(corners, top, obj)
        idx = np.flatnonzero(rim)
        z = max(top - _RIM_DEPTH, pts[:, 2].min() + _FINGER_BELOW_EEF + 0.003)
        radial = geom_xy[idx] - center
        radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
        boxes = self._obstacle_boxes(obj, z - _FINGER_BELOW_EEF)
        outer = geom_xy[idx] + radial * _FINGER_REACH
        clearance = np.array([_clearance(p, boxes) for p in outer])
        dist = np.linalg.norm(geom_xy[idx] - eef_pos[:2], axis=1)
        grasps = [
            _Grasp(np.array([*geom_xy[i], z]), _yaw_for_closing_axis(radial[n], self._eef_yaw()))
            for n, i in enumerate(idx)
        ]
        palm = np.array([self._hand_hits(g, obj) > 0 for g in grasps])
        tried = np.array(
            [any(np.linalg.norm(g.pos[:2] - b) < 0.015 for b in self._bad_grasps) for g in grasps]
        )
        if tried.all():
            tried[:] = False
        free = (clearance >= _MIN_CLEARANCE) & ~palm & ~tried
        if not free.any():
            free = (clearance >= _MIN_CLEARANCE) & ~tried
        if free.any():
            return grasps[int(np.argmin(np.where(free, dist, np.inf)))]
        return grasps[int(np.argmax(np.where(tried, -np.inf, clearance)))]

    def _plan_part_grasp(self, corners: np.ndarray, top: float, obj: str) -> _Grasp:
        """Grasp the topmost part of an object (e.g. a lid knob) across its narrowest axis, as low as the
        fingertips stay above the object's other geoms."""
        geom_top = corners[..., 2].max(1)
        part = corners[geom_top > top - 0.01].reshape(-1, 3)
        others = corners[geom_top <= top - 0.01]
        angles = np.linspace(0.0, np.pi, 36, endpoint=False)
        dirs = np.stack([np.cos(angles), np.sin(angles)], 1)
        proj = part[:, :2] @ dirs.T
        k = int(np.argmin(proj.max(0) - proj.min(0)))
        axis, perp = dirs[k], np.array([-dirs[k][1], dirs[k][0]])
        pp = part[:, :2] @ perp
        xy = axis * 0.5 * (proj[:, k].max() + proj[:, k].min()) + perp * 0.5 * (pp.max() + pp.min())
        near = np.linalg.norm(others[..., :2].mean(1) - xy, axis=1) < 0.06 if len(others) else []
        below = float(others[near][..., 2].max()) if np.any(near) else -np.inf
        z = max(top - 0.012, below + _FINGER_BELOW_EEF + 0.003)
        return _Grasp(np.array([xy[0], xy[1], z]), _yaw_for_closing_axis(axis, self._eef_yaw()))

    def _obstacle_boxes(self, skip: str, z_low: float) -> np.ndarray:
        """World xy rectangles ``(K, 4)`` = ``[xmin, ymin, xmax, ymax]`` of what reaches above ``z_low``:
        one per movable object (its whole footprint: bowls and ramekins are hollow boxes of walls, and a
        finger must not go inside one), one per collision geom of a fixture (a finger may enter a drawer).
        """
        boxes = []
        for name in self._geoms:
            if name == skip or not len(self._geoms[name]):
                continue
            c = self._points(name)
            keep = c[..., 2].max(1) > z_low
            if not keep.any():
                continue
            if name in self._base.objects_dict:
                flat = c.reshape(-1, 3)[:, :2]
                boxes.append(np.concatenate([flat.min(0), flat.max(0)])[None])
            else:
                c = c[keep]
                boxes.append(np.concatenate([c[..., :2].min(1), c[..., :2].max(1)], axis=1))
        return np.concatenate(boxes) if boxes else np.zeros((0, 4))

    def _target_xy(self, goal: PlaceGoal) -> np.ndarray:
        """Where the carried object's centre must go."""
        base = self._base
        if goal in self._drawer_goals:
            return self._drawer_window_xy(goal)
        if goal.target in base.object_sites_dict:
            return base.sim.data.get_site_xpos(goal.target)[:2] + self._offsets.get(goal, 0.0)
        return self._body_pos(goal.target)[:2]

    def _surface_z(self, xy: np.ndarray, exclude: set[int]) -> float:
        """Height of the first collision surface below ``xy`` that is not in ``exclude`` (a ray cast)."""
        import mujoco

        model, data = self._model, self._data
        z = 2.5
        geomid = np.zeros(1, dtype=np.int32)
        groups = np.ones(6, dtype=np.uint8)
        for _ in range(20):
            dist = mujoco.mj_ray(
                model, data, np.array([xy[0], xy[1], z]), np.array([0.0, 0.0, -1.0]), groups, 1, -1, geomid
            )
            if dist < 0:
                return 0.0
            hit = z - dist
            g = int(geomid[0])
            collides = model.geom_contype[g] or model.geom_conaffinity[g]
            if collides and int(model.geom_bodyid[g]) not in exclude:
                return float(hit)
            z = hit - 1e-4
        return float(z)

    def _obstacle_top(self, skip: str, start_xy: np.ndarray, end_xy: np.ndarray, half_width: float) -> float:
        """Highest collision geom (of every object and fixture but ``skip``) within ``half_width`` of the
        straight xy path from ``start_xy`` to ``end_xy``; ``-inf`` when the corridor is empty."""
        path = start_xy[None] + (end_xy - start_xy)[None] * np.linspace(0.0, 1.0, 16)[:, None]
        top = -np.inf
        for name, geoms in self._geoms.items():
            if name == skip or not len(geoms):
                continue
            c = self._points(name)
            lo, hi = c[..., :2].min(1), c[..., :2].max(1)  # (G, 2) xy boxes
            gap = np.maximum(np.maximum(lo[None] - path[:, None], path[:, None] - hi[None]), 0.0)
            near = np.linalg.norm(gap, axis=-1).min(0) < half_width
            if near.any():
                top = max(top, float(c[near][..., 2].max()))
        return top

    def _held_contacts_other(self, obj: str) -> bool:
        """Whether the carried object touches anything except the robot."""
        model, data = self._model, self._data
        held = self._body_sets[obj]
        for i in range(data.ncon):
            c = data.contact[i]
            b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
            for a, b in ((b1, b2), (b2, b1)):
                if a in held and b not in held and b not in self._robot_bodies:
                    return True
        return False

    # ---- control ----
    def _servo(
        self, target: np.ndarray, yaw: float, gripper: float, max_speed: float, rot: np.ndarray | None = None
    ) -> np.ndarray:
        """Action that moves the eef toward ``target`` / ``yaw`` (top-down; or toward the orientation
        ``rot`` when given, e.g. a hand held sideways at a drawer handle) by at most ``max_speed``."""
        pos, eef_rot = self._eef()
        err = target - pos
        delta = self.config.pos_gain * err
        norm = np.linalg.norm(delta)
        if norm > max_speed:
            delta = delta * (max_speed / norm)
        elif np.linalg.norm(err) > 0.002 and norm < self.config.min_command:
            delta = delta * (min(self.config.min_command, max_speed) / norm)  # beat friction near the goal
        goal_rot = _rot_z(yaw) @ _R_DOWN if rot is None else rot
        rot_err = _mat_to_axis_angle(goal_rot @ eef_rot.T) * self.config.rot_gain
        action = np.concatenate([delta / _POS_SCALE, rot_err / _ROT_SCALE, [gripper]])
        return np.clip(action, -1.0, 1.0)

    def _reached(self, target: np.ndarray, yaw: float | None = None, tol: float | None = None) -> bool:
        pos, _ = self._eef()
        ok = np.linalg.norm(target - pos) < (tol or self.config.pos_tol)
        if yaw is not None:
            ok = ok and abs(self._eef_yaw() - yaw) < self.config.yaw_tol
        return bool(ok)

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

    def _timed_out(self) -> bool:
        return self._phase_steps > self.config.phase_timeout

    def _act_approach(self, goal: PlaceGoal) -> np.ndarray:
        cfg, g = self.config, self._grasp
        pos, _ = self._eef()
        top = self._obstacle_top(goal.obj, pos[:2], g.pos[:2], _FINGER_REACH + 0.015)
        safe_z = max(g.pos[2] + cfg.hover, top + _FINGER_BELOW_EEF + 0.02)
        target = np.array([g.pos[0], g.pos[1], safe_z])
        if np.linalg.norm(target[:2] - pos[:2]) > 0.03 and pos[2] < safe_z - 0.02:
            target = np.array([pos[0], pos[1], safe_z])  # rise first, then move over
        reached = self._reached(np.array([g.pos[0], g.pos[1], safe_z]), g.yaw, tol=0.015)
        if self._tilted and reached:  # the hand comes from a sideways push (a handle): level it first
            reached = self._tilt() < self.config.yaw_tol
        if reached or self._timed_out():
            self._tilted = False
            self._set_phase(Phase.DESCEND)
        return self._servo(target, g.yaw, GRIPPER_OPEN, cfg.max_speed)

    def _act_descend(self, goal: PlaceGoal) -> np.ndarray:
        cfg, g = self.config, self._grasp
        pos, _ = self._eef()
        speed = cfg.fine_speed if pos[2] - g.pos[2] < 0.03 else cfg.max_speed
        stalled = self._z_stalled(pos[2])
        if stalled and pos[2] - g.pos[2] >= 0.02:  # blocked high above the grasp: try another one
            return self._regrasp(goal)
        stuck = stalled and pos[2] - g.pos[2] < 0.02  # close enough: grasp a bit higher
        if self._reached(g.pos, tol=0.006) or stuck or self._timed_out():
            self._set_phase(Phase.GRASP)
        return self._servo(g.pos, g.yaw, GRIPPER_OPEN, speed)

    def _act_grasp(self, goal: PlaceGoal) -> np.ndarray:
        g, cfg = self._grasp, self.config
        width = self._gripper_width()
        stalled = abs(width - getattr(self, "_last_width", width + 1.0)) < 3e-4
        self._last_width = width
        if (self._phase_steps >= cfg.grasp_steps and stalled) or self._phase_steps >= cfg.grasp_max_steps:
            self._obj_z0 = self._body_pos(goal.obj)[2]
            self._eef_z0 = self._eef()[0][2]
            self._set_phase(Phase.LIFT)
        return self._servo(g.pos, g.yaw, GRIPPER_CLOSE, self.config.fine_speed)

    def _carry_z(self, goal: PlaceGoal) -> float:
        """Eef height that keeps the carried object's bottom above every obstacle."""
        pos, _ = self._eef()
        corners = self._points(goal.obj)
        hang = pos[2] - corners[..., 2].min()
        obj_xy = self._body_pos(goal.obj)[:2]
        radius = float(np.linalg.norm(corners[..., :2].reshape(-1, 2) - obj_xy, axis=1).max())
        top = self._obstacle_top(goal.obj, obj_xy, self._target_xy(goal), radius + 0.02)
        z = max(top + hang + self.config.clearance, self._grasp.pos[2] + self.config.min_lift)
        return min(z, self._grasp.pos[2] + self.config.max_lift)  # something lifted along must not run away

    def _act_lift(self, goal: PlaceGoal) -> np.ndarray:
        cfg, g = self.config, self._grasp
        pos, _ = self._eef()
        target = np.array([g.pos[0], g.pos[1], self._carry_z(goal)])
        lifted = pos[2] - self._eef_z0
        if lifted > 0.03:
            obj_rise = self._body_pos(goal.obj)[2] - self._obj_z0
            if obj_rise < 0.5 * lifted or self._gripper_width() < 0.002:
                return self._regrasp(goal)
        if self._reached(target, tol=0.02) or self._timed_out():
            self._set_phase(Phase.TRANSPORT)
        return self._servo(target, g.yaw, GRIPPER_CLOSE, cfg.carry_speed)

    def _regrasp(self, goal: PlaceGoal) -> np.ndarray:
        """Give up the current grasp (it is not planned again) and plan another, up to ``max_retries``."""
        self._bad_grasps.append(self._grasp.pos[:2].copy())
        self._retries += 1
        if self._retries > self.config.max_retries:
            self._set_phase(Phase.DONE)
            return SETTLE_ACTION.copy()
        self._set_phase(Phase.APPROACH)
        self._grasp = self._plan_grasp(goal.obj)
        pos, _ = self._eef()
        return self._servo(pos + np.array([0, 0, 0.02]), self._grasp.yaw, GRIPPER_OPEN, self.config.max_speed)

    def _carry_target(self, goal: PlaceGoal, obj_z_target: float | None) -> np.ndarray:
        """Eef target that puts the carried object's centre over the goal target."""
        pos, _ = self._eef()
        offset = pos[:2] - self._body_pos(goal.obj)[:2]
        xy = self._target_xy(goal) + offset
        z = self._carry_z(goal) if obj_z_target is None else obj_z_target
        return np.array([xy[0], xy[1], z])

    def _act_transport(self, goal: PlaceGoal) -> np.ndarray:
        cfg, g = self.config, self._grasp
        target = self._carry_target(goal, None)
        pos, _ = self._eef()
        if pos[2] < target[2] - 0.03:  # still too low: finish lifting before moving sideways
            target = np.array([pos[0], pos[1], target[2]])
        elif self._reached(target, tol=0.01) or self._timed_out():
            self._place_z = self._plan_place_z(goal)
            self._set_phase(Phase.LOWER)
        return self._servo(target, g.yaw, GRIPPER_CLOSE, cfg.carry_speed)

    def _plan_place_z(self, goal: PlaceGoal) -> float:
        """Eef height at which the carried object's bottom is ``place_clearance`` above the surface
        (or ``drop_height`` above the container's rim, see :class:`ExpertConfig`)."""
        pos, _ = self._eef()
        hang = pos[2] - self._points(goal.obj)[..., 2].min()
        exclude = self._robot_bodies | self._body_sets[goal.obj]
        floor = self._surface_z(self._target_xy(goal), exclude) + self.config.place_clearance
        rim = self._container_rim(goal) if self.config.drop_height > 0 else None
        if rim is not None:
            floor = max(floor, rim + self.config.drop_height)
        return floor + hang

    def _container_rim(self, goal: PlaceGoal) -> float | None:
        """Top of the movable object that holds ``goal.target`` (an ``in`` region site); ``None`` when the
        goal is not ``in``, or the container is a fixture (a drawer: dropping from its top is wrong)."""
        if goal.predicate != "in" or goal.target not in self._base.object_sites_dict:
            return None
        body = int(self._model.site_bodyid[self._model.site(goal.target).id])
        for name in self._base.objects_dict:
            if name != goal.obj and body in self._body_sets[name] and len(self._geoms[name]):
                return float(self._points(name)[..., 2].max())
        return None

    def _act_lower(self, goal: PlaceGoal) -> np.ndarray:
        cfg, g = self.config, self._grasp
        target = self._carry_target(goal, self._place_z)
        pos, _ = self._eef()
        speed = cfg.fine_speed if pos[2] - self._place_z < 0.04 else cfg.carry_speed
        touching = self._phase_steps > 3 and self._held_contacts_other(goal.obj)
        stalled = self._z_stalled(pos[2])  # blocked, e.g. the fingers on a basket rim
        if self._reached(target, tol=0.008) or touching or stalled or self._timed_out():
            self._set_phase(Phase.RELEASE)
        return self._servo(target, g.yaw, GRIPPER_CLOSE, speed)

    def _act_release(self, goal: PlaceGoal) -> np.ndarray:
        pos, _ = self._eef()
        if self._phase_steps >= self.config.release_steps:
            self._set_phase(Phase.RETREAT)
            self._retreat = pos + np.array([0.0, 0.0, 0.08])
        return self._servo(pos, self._grasp.yaw, GRIPPER_OPEN, 0.0)

    def _act_retreat(self, goal: PlaceGoal) -> np.ndarray:
        if self._reached(self._retreat, tol=0.02) or self._timed_out():
            self._goal_idx += 1
            self._start_goal()
        return self._servo(self._retreat, self._grasp.yaw, GRIPPER_OPEN, self.config.max_speed)

    # ---- pushes: turning a knob, closing a drawer ----
    def _joint_of(self, target: str) -> int:
        """MuJoCo joint id of an articulated object or of the drawer behind a region site."""
        base = self._base
        obj = base.object_sites_dict.get(target) or base.get_object(target)
        names = list(getattr(obj, "joints", None) or [])
        if not names:
            raise NotImplementedError(f"scripted expert: {target!r} has no joint to move")
        return int(self._model.joint(names[0]).id)

    def _qpos(self, joint: int) -> float:
        return float(self._data.qpos[self._model.jnt_qposadr[joint]])

    def _body_corners(self, body: int) -> np.ndarray:
        geoms = _collision_geoms(self._model, {body})
        return _geom_corners(self._model, self._data, geoms)

    def _plan_knob(self, goal: JointGoal) -> _PushPlan:
        """Turn a knob (a hinge about the vertical) past its "on" angle: grasp its grip bar at the hinge
        and twist the hand."""
        model, data = self._model, self._data
        j = self._joint_of(goal.target)
        obj = self._base.get_object(goal.target)
        on_at = min(obj.object_properties["articulation"]["default_turnon_ranges"])
        hi = float(model.jnt_range[j][1]) if model.jnt_limited[j] else on_at + 1.0
        goal_q = min(on_at + 0.3, hi - 0.05)
        anchor, axis = data.xanchor[j].copy(), data.xaxis[j].copy()
        if abs(axis[2]) < 0.9:
            raise NotImplementedError(f"scripted expert: {goal.target!r} does not turn about the vertical")
        corners = self._body_corners(int(model.jnt_bodyid[j]))
        tops = corners[..., 2].max(1)
        bar = corners[tops >= tops.max() - 0.02].reshape(-1, 3)
        rel = bar[:, :2] - anchor[:2]
        u = np.linalg.svd(rel - rel.mean(0), full_matrices=False)[2][0]  # the bar's direction in xy
        z = max(float(bar[:, 2].max()) - 0.015, float(tops.min()) + _FINGER_BELOW_EEF + 0.004)
        start = np.array([anchor[0], anchor[1], z])
        yaw0 = _yaw_for_closing_axis(np.array([-u[1], u[0]]), self._eef_yaw())
        q0, turn = self._qpos(j), float(np.sign(axis[2]))

        def yaw() -> float:
            return yaw0 + turn * (self._qpos(j) - q0 + 0.35)

        return _PushPlan(start, lambda: start, lambda: self._qpos(j) >= goal_q, yaw0, yaw, grasp=True)

    def _plan_close(self, goal: JointGoal) -> _PushPlan:
        """Close a drawer (slide joint) by pushing its front face until the joint passes 0."""
        model, data = self._model, self._data
        j = self._joint_of(goal.target)
        if model.jnt_type[j] != 2:  # mjJNT_SLIDE
            raise NotImplementedError(f"scripted expert: closing {goal.target!r} (not a drawer) is not done")
        q0 = self._qpos(j)
        push = data.xaxis[j].copy() * (1.0 if q0 < 0 else -1.0)
        push[2] = 0.0
        push /= np.linalg.norm(push)
        corners = self._body_corners(int(model.jnt_bodyid[j])).reshape(-1, 3)
        along = corners @ push
        front = corners[along < along.min() + 0.01]
        center = 0.5 * (corners.max(0) + corners.min(0))
        face = center + push * (along.min() - center @ push)
        z = float(0.5 * (front[:, 2].max() + front[:, 2].min()))
        start = np.array([face[0], face[1], z]) - push * 0.045
        done_at = 0.002 if q0 < 0 else -0.002

        def target() -> np.ndarray:
            pos, _ = self._eef()
            return start + push * (float((pos - start) @ push) + 0.05)

        def closed() -> bool:
            q = self._qpos(j)
            return q > done_at if q0 < 0 else q < done_at

        # fingers side by side across the push: the hand's long side would hit the drawer's top edge
        yaw = _yaw_for_closing_axis(np.array([-push[1], push[0]]), self._eef_yaw())
        return _PushPlan(start, target, closed, yaw, lambda: yaw)

    def _plan_open(self, goal: JointGoal) -> _PushPlan:
        """Open a drawer (slide joint): grasp its handle bar from the front, the hand level and pointing
        into the drawer, the fingers closing across the bar, and pull along the slide axis until the joint
        is past LIBERO's "open" threshold."""
        model = self._model
        j = self._joint_of(goal.target)
        if model.jnt_type[j] != 2:  # mjJNT_SLIDE
            raise NotImplementedError(f"scripted expert: opening {goal.target!r} (not a drawer) is not done")
        sign, threshold = self._open_threshold(goal.target)
        lo, hi = model.jnt_range[j] if model.jnt_limited[j] else (-np.inf, np.inf)
        goal_q = threshold + 0.01 * sign if goal.room <= 0 else sign * goal.room  # closed at q = 0
        goal_q = float(np.clip(goal_q, lo + 0.004, hi - 0.004))
        threshold = threshold if goal.room <= 0 else goal_q
        out = self._drawer_out(goal.target)
        corners = self._body_corners(int(model.jnt_bodyid[j]))
        front = (corners @ out).max(1)
        bar = corners[front > front.max() - 0.004].reshape(-1, 3)  # the handle's front-most geoms
        grip = 0.5 * (bar.max(0) + bar.min(0))
        side = np.array([-out[1], out[0], 0.0])
        across = np.array([0.0, 0.0, 1.0]) if np.ptp(bar[:, 2]) < np.ptp(bar @ side) else side
        rot = self._hand_rot(-out, across)
        start = grip + out * 0.08  # in front of the handle, at its height

        def target() -> np.ndarray:
            pos, _ = self._eef()
            return grip + out * (max(float((pos - grip) @ out), 0.0) + 0.05)

        def past(q_at: float) -> Callable[[], bool]:
            return lambda: (self._qpos(j) - q_at) * sign > 0

        # back off out of the handle, and toward the robot: turning the hand down again where the handle
        # was can stretch the arm straight (the elbow at its limit, OSC then stalls)
        home = self._data.xpos[self._robot_root][:2] - grip[:2]
        home = np.array([*(home / np.linalg.norm(home)), 0.0])
        back_off = out * 0.07 + home * 0.1 + np.array([0.0, 0.0, 0.03])
        yaw = self._eef_yaw()
        return _PushPlan(
            start, target, past(goal_q), yaw, lambda: yaw, grasp=True, rot=rot, reach=grip,
            back_off=back_off, holds=past(threshold),
        )  # fmt: skip

    def _drawer_out(self, target: str) -> np.ndarray:
        """Unit horizontal direction in which the drawer of region ``target`` opens."""
        j = self._joint_of(target)
        out = self._data.xaxis[j].copy() * self._open_threshold(target)[0]
        out[2] = 0.0
        return out / np.linalg.norm(out)

    def _drawer_window_xy(self, goal: PlaceGoal) -> np.ndarray:
        """Where an object goes in an open drawer: the region's centre moved along the slide to the middle
        of the part that sticks out of the cabinet (between the cabinet's front, where the drawer front
        is when closed, and the inside of the drawer front); the region's centre is under the cabinet."""
        model = self._model
        j = self._joint_of(goal.target)
        sign, _ = self._open_threshold(goal.target)
        out = self._drawer_out(goal.target)
        corners = self._body_corners(int(model.jnt_bodyid[j]))
        tall = np.ptp(corners[..., 2], axis=1) > 0.03  # the front panel and walls, not the handle
        front = float((corners[tall] @ out).max())
        cabinet_front = front - self._qpos(j) * sign  # closed at q = 0
        middle = 0.5 * (cabinet_front + front - 0.015)  # the front panel and its inner wall: 1.5 cm
        site = self._base.sim.data.get_site_xpos(goal.target)
        return (site + out * (middle - float(site @ out)))[:2]

    def _open_threshold(self, target: str) -> tuple[float, float]:
        """``(sign, q)``: the joint value past which LIBERO calls ``target`` open, and the direction (+1:
        opening raises the joint value), from the object's ``default_open_ranges``."""
        base = self._base
        site = base.object_sites_dict.get(target)
        obj = base.get_object(site.parent_name if site is not None else target)
        art = obj.object_properties["articulation"]
        opened, closed = art["default_open_ranges"], art["default_close_ranges"]
        sign = 1.0 if np.mean(opened) > np.mean(closed) else -1.0
        return sign, float(min(opened) if sign > 0 else max(opened))

    def _hand_rot(self, approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
        """Grip-site orientation whose z axis (the fingers' direction) is ``approach`` and whose x axis (the
        closing axis) is ``closing`` up to sign: the sign that turns the hand least from where it is."""
        _, now = self._eef()
        best = None
        for x in (closing, -closing):
            rot = np.stack([x, np.cross(approach, x), approach], axis=1)
            turn = float(np.linalg.norm(_mat_to_axis_angle(rot @ now.T)))
            if best is None or turn < best[0]:
                best = (turn, rot)
        return best[1]

    def _push_aligned(self, target: np.ndarray) -> bool:
        """Whether the eef is at ``target`` with the orientation the push starts with."""
        p = self._push
        if p.rot is None:
            return self._reached(target, p.yaw, tol=0.015)
        turn = float(np.linalg.norm(_mat_to_axis_angle(p.rot @ self._eef()[1].T)))
        return self._reached(target, tol=0.015) and turn < 2.0 * self.config.yaw_tol

    def _push_gripper(self) -> float:
        return GRIPPER_OPEN if self._push.grasp else GRIPPER_CLOSE

    def _act_push_approach(self, goal: JointGoal) -> np.ndarray:
        cfg, p = self.config, self._push
        pos, _ = self._eef()
        top = self._obstacle_top("", pos[:2], p.start[:2], _FINGER_REACH)
        safe_z = max(p.start[2] + cfg.hover, top + _FINGER_BELOW_EEF + 0.03)
        above = np.array([p.start[0], p.start[1], safe_z])
        target = above
        if np.linalg.norm(above[:2] - pos[:2]) > 0.03 and pos[2] < safe_z - 0.02:
            target = np.array([pos[0], pos[1], safe_z])
        if self._push_aligned(above) or self._timed_out():
            self._set_phase(Phase.PUSH_DESCEND)
        return self._servo(target, p.yaw, self._push_gripper(), cfg.max_speed, p.rot)

    def _act_push_descend(self, goal: JointGoal) -> np.ndarray:
        cfg, p = self.config, self._push
        pos, _ = self._eef()
        speed = cfg.fine_speed if pos[2] - p.start[2] < 0.03 else cfg.max_speed
        stuck = self._z_stalled(pos[2]) and pos[2] - p.start[2] < 0.02
        if self._reached(p.start, tol=0.006) or stuck or self._timed_out():
            nxt = Phase.PUSH_REACH if p.reach is not None else Phase.PUSH_GRASP if p.grasp else Phase.PUSH
            self._set_phase(nxt)
        return self._servo(p.start, p.yaw, self._push_gripper(), speed, p.rot)

    def _act_push_reach(self, goal: JointGoal) -> np.ndarray:
        """Move in from the start to the handle (the fingers open around it)."""
        p = self._push
        if self._reached(p.reach, tol=0.006) or self._phase_steps > self.config.phase_timeout // 2:
            self._set_phase(Phase.PUSH_GRASP)
        return self._servo(p.reach, p.yaw, GRIPPER_OPEN, self.config.fine_speed, p.rot)

    def _act_push_grasp(self, goal: JointGoal) -> np.ndarray:
        p = self._push
        if self._phase_steps >= self.config.grasp_max_steps // 2:
            self._set_phase(Phase.PUSH)
        hold = p.start if p.reach is None else p.reach
        return self._servo(hold, p.yaw, GRIPPER_CLOSE, self.config.fine_speed, p.rot)

    def _act_push(self, goal: JointGoal) -> np.ndarray:
        p = self._push
        if p.done() or self._timed_out():
            self._set_phase(Phase.PUSH_RELEASE if p.grasp else Phase.PUSH_RETREAT)
            back_off = np.array([0.0, 0.0, 0.08]) if p.back_off is None else p.back_off
            self._retreat = self._eef()[0] + back_off
        return self._servo(p.target(), p.push_yaw(), GRIPPER_CLOSE, self.config.push_speed, p.rot)

    def _act_push_release(self, goal: JointGoal) -> np.ndarray:
        pos, _ = self._eef()
        if self._phase_steps >= self.config.release_steps:
            self._set_phase(Phase.PUSH_RETREAT)
        return self._servo(pos, self._eef_yaw(), GRIPPER_OPEN, 0.0, self._push.rot)

    def _act_push_retreat(self, goal: JointGoal) -> np.ndarray:
        if self._reached(self._retreat, tol=0.02) or self._timed_out():
            self._tilted = self._push.rot is not None
            self._goal_idx += 1
            self._start_goal()
        p = self._push
        return self._servo(self._retreat, self._eef_yaw(), self._push_gripper(), self.config.max_speed, p.rot)


@dataclass
class _PushPlan:
    start: np.ndarray  # eef position where the push starts
    target: Callable[[], np.ndarray]  # live eef target while pushing
    done: Callable[[], bool]
    yaw: float  # hand yaw on the way to the start
    push_yaw: Callable[[], float]  # live hand yaw while pushing (a twist changes it)
    grasp: bool = False  # grasp at the start, push (twist) holding, then release
    rot: np.ndarray | None = None  # hand orientation throughout, instead of top-down at `yaw` (a handle)
    reach: np.ndarray | None = None  # where the hand moves in from `start` before it grasps (a handle)
    back_off: np.ndarray | None = None  # retreat displacement after the push (default: 8 cm up)
    holds: Callable[[], bool] | None = None  # the goal already holds: skip it (default: `done`)


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` about unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * kx @ kx


# --------------------------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------------------------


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
    env.reset()
    if on_reset is not None:
        on_reset(env)
    if init_state is not None:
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
