"""Skills on articulated objects: turning a knob, opening a drawer by its handle, closing it by its front.

Example:
    >>> from stemvla.envs.expert import ScriptedExpert
    >>> expert = ScriptedExpert(env); expert.reset()  # doctest: +SKIP
    >>> expert._qpos(expert._joint_of("wooden_cabinet_1_middle_region"))  # doctest: +SKIP
    0.0
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stemvla.envs.expert.config import GRIPPER_CLOSE, GRIPPER_OPEN, Phase
from stemvla.envs.expert.geometry import (
    _FINGER_BELOW_EEF,
    _FINGER_REACH,
    _collision_geoms,
    _geom_corners,
    _mat_to_axis_angle,
    _subtree_bodies,
    _yaw_for_closing_axis,
)
from stemvla.envs.expert.goals import JointGoal, PlaceGoal

# The hand pushes a drawer shut with its fingers pitched this far from straight down toward the drawer:
# top-down at a bottom drawer's front (z ~0.95), the forearm lands on the cabinet's top before the drawer
# is in; pitched, the wrist and forearm stay behind the fingertips, in front of the cabinet.
_CLOSE_PITCH = np.pi / 4
# A drawer handle between the fingers keeps them this far apart (the bar is ~1.7 cm; closed on nothing
# they meet); an eef this far from the handle has slipped off it.
_HANDLE_MIN_WIDTH = 0.008
_HANDLE_SLIP = 0.03
# The open fingers go in around a handle only once the eef is this close to the line it comes in on:
# further off, a finger lands on the bar.
_REACH_LINE_TOL = 0.01
# A hinged door is pushed this far out along its width (the handle sits near the free edge), the target
# turned this much further along the door's arc than the door is.
_DOOR_PUSH_AT = 0.6
_DOOR_LEAD = 0.15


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
    replan: Callable[[], _PushPlan] | None = None  # a push that ended short is planned again (a drag)
    held: Callable[[], bool] | None = None  # the fingers still hold the handle (else: let go, grasp again)


class _ArticulationMixin:
    """Moves joints (knobs, drawers) through the push phases; mixed into :class:`ScriptedExpert`."""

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
        """Close a drawer (slide joint) by pushing its front face with the closed fingertips, the hand
        pitched toward the drawer (``_CLOSE_PITCH``), until the joint passes 0."""
        model, data = self._model, self._data
        j = self._joint_of(goal.target)
        if model.jnt_type[j] == 3:  # mjJNT_HINGE
            return self._plan_close_door(goal)
        if model.jnt_type[j] != 2:  # mjJNT_SLIDE
            raise NotImplementedError(
                f"scripted expert: closing {goal.target!r}: expected a slide (drawer) or hinge (door) joint, "
                f"got MuJoCo joint type {int(model.jnt_type[j])}"
            )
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
        approach = push * np.sin(_CLOSE_PITCH) - np.array([0.0, 0.0, np.cos(_CLOSE_PITCH)])
        # fingers side by side across the push: the hand's long side would hit the drawer's top edge
        rot = self._hand_rot(approach, np.array([-push[1], push[0], 0.0]))
        start = start - approach * _FINGER_BELOW_EEF  # the fingertips, not the eef, at the front's height
        # straight up, the fingertips would catch the handle of the drawer above
        back_off = -push * 0.06 + np.array([0.0, 0.0, 0.03])

        def target() -> np.ndarray:
            pos, _ = self._eef()
            return start + push * (float((pos - start) @ push) + 0.05)

        def closed() -> bool:
            q = self._qpos(j)
            return q > done_at if q0 < 0 else q < done_at

        yaw = _yaw_for_closing_axis(np.array([-push[1], push[0]]), self._eef_yaw())
        return _PushPlan(start, target, closed, yaw, lambda: yaw, rot=rot, back_off=back_off)

    def _door_frame(self, goal: JointGoal) -> tuple[int, np.ndarray, float, np.ndarray, np.ndarray, int]:
        """``(joint, hinge xy, spin, corners, corners' xy from the hinge, leaf)`` of a hinged door: ``spin``
        is the door's world yaw per unit of joint, ``leaf`` the index of its widest geom."""
        model, data = self._model, self._data
        j = self._joint_of(goal.target)
        if abs(data.xaxis[j][2]) < 0.9:
            raise NotImplementedError(f"scripted expert: {goal.target!r} does not turn about the vertical")
        corners = _geom_corners(
            model, data, _collision_geoms(model, _subtree_bodies(model, int(model.jnt_bodyid[j])))
        )
        rel = corners[..., :2] - data.xanchor[j][:2]
        leaf = int(np.argmax(np.ptp(np.linalg.norm(rel, axis=-1), axis=1)))
        return j, data.xanchor[j][:2].copy(), float(np.sign(data.xaxis[j][2])), corners, rel, leaf

    @staticmethod
    def _turned(hinge: np.ndarray, offset: np.ndarray, angle: float, z: float) -> np.ndarray:
        """The point ``offset`` from ``hinge`` (xy) turned by ``angle`` about the vertical, at height ``z``."""
        c, s = np.cos(angle), np.sin(angle)
        return np.array(
            [hinge[0] + c * offset[0] - s * offset[1], hinge[1] + s * offset[0] + c * offset[1], z]
        )

    def _plan_close_door(self, goal: JointGoal) -> _PushPlan:
        """Close a hinged door (a vertical hinge: the microwave) by pushing its outer face with the closed
        fingertips, the hand top-down, at ``_DOOR_PUSH_AT`` of the door's width from the hinge. The push
        follows the door's arc: the target is the contact point turned ``_DOOR_LEAD`` further on, and the
        hand's yaw turns with the door (fingers side by side along it)."""
        j, hinge, spin, corners, rel, leaf = self._door_frame(goal)
        q0 = self._qpos(j)
        closes_up = q0 < 0  # LIBERO's doors are closed at q = 0
        turn = spin * (1.0 if closes_up else -1.0)  # the world yaw sign of the closing
        far = rel[leaf][np.argmax(np.linalg.norm(rel[leaf], axis=1))]
        width = float(np.linalg.norm(far))
        along = far / width
        normal = turn * np.array([-along[1], along[0]])  # where the door's points move as it closes
        face = float((rel[leaf] @ normal).min())  # the outer face, pushed from outside
        z = float(0.5 * (corners[leaf, :, 2].max() + corners[leaf, :, 2].min())) + _FINGER_BELOW_EEF
        contact = along * width * _DOOR_PUSH_AT + normal * (face - 0.012)

        def at(q: float, lead: float = 0.0, out: float = 0.0) -> np.ndarray:
            return self._turned(hinge, contact - normal * out, spin * (q - q0) + turn * lead, z)

        start = at(q0, out=0.03)
        done_at = -0.002 if closes_up else 0.002
        yaw0 = _yaw_for_closing_axis(along, self._eef_yaw())

        def closed() -> bool:
            return self._qpos(j) > done_at if closes_up else self._qpos(j) < done_at

        def yaw() -> float:
            return yaw0 + spin * (self._qpos(j) - q0)

        back_off = at(0.0, out=0.06) - at(0.0) + np.array([0.0, 0.0, 0.03])  # off the closed door's face
        return _PushPlan(
            start, lambda: at(self._qpos(j), lead=_DOOR_LEAD), closed, yaw0, yaw, back_off=back_off
        )

    def _plan_open(self, goal: JointGoal) -> _PushPlan:
        """Open a drawer (slide joint): grasp its handle bar from the front, the hand level and pointing
        into the drawer, the fingers closing across the bar, and pull along the slide axis until the joint
        is past LIBERO's "open" threshold."""
        model = self._model
        j = self._joint_of(goal.target)
        if model.jnt_type[j] == 3:  # mjJNT_HINGE
            return self._plan_open_door(goal)
        if model.jnt_type[j] != 2:  # mjJNT_SLIDE
            raise NotImplementedError(
                f"scripted expert: opening {goal.target!r}: expected a slide (drawer) or hinge (door) joint, "
                f"got MuJoCo joint type {int(model.jnt_type[j])}"
            )
        sign, threshold = self._open_threshold(goal.target)
        lo, hi = model.jnt_range[j] if model.jnt_limited[j] else (-np.inf, np.inf)
        goal_q = threshold + 0.01 * sign if goal.room <= 0 else sign * goal.room  # closed at q = 0
        goal_q = float(np.clip(goal_q, lo + 0.004, hi - 0.004))
        if goal.room > 0:
            # opened for an object: a drawer LIBERO already calls open is open enough (the level hand cannot
            # reach a bottom drawer's handle: its 21 cm along the closing axis, vertical, hits the table)
            threshold = sign * min(sign * threshold, sign * goal_q)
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

        q_plan = self._qpos(j)

        def held() -> bool:
            # the handle moves with the drawer; fingers closed on nothing, or a hand that left the handle
            # (it slipped off while pulling), hold nothing
            handle = grip + out * ((self._qpos(j) - q_plan) * sign)
            near = np.linalg.norm(self._eef()[0] - handle) < _HANDLE_SLIP
            return near and self._gripper_width() > _HANDLE_MIN_WIDTH

        # back off out of the handle, and toward the robot: turning the hand down again where the handle
        # was can stretch the arm straight (the elbow at its limit, OSC then stalls)
        home = self._data.xpos[self._robot_root][:2] - grip[:2]
        home = np.array([*(home / np.linalg.norm(home)), 0.0])
        back_off = out * 0.07 + home * 0.1 + np.array([0.0, 0.0, 0.03])
        yaw = self._eef_yaw()
        return _PushPlan(
            start, target, past(goal_q), yaw, lambda: yaw, grasp=True, rot=rot, reach=grip,
            back_off=back_off, holds=past(threshold), replan=lambda: self._plan_open(goal), held=held,
        )  # fmt: skip

    def _plan_open_door(self, goal: JointGoal) -> _PushPlan:
        """Open a hinged door (a vertical hinge: the microwave) by its handle: a vertical bar standing off
        the door's outer face. The hand, top-down, its fingers closing across the bar (along the door),
        grasps the bar's top, where the palm clears the bar's upper standoff, and pulls it along the
        door's arc, the target turned ``_DOOR_LEAD`` further on, the yaw turning with the door, until the
        joint is past LIBERO's "open" threshold."""
        j, hinge, spin, corners, rel, leaf = self._door_frame(goal)
        sign, threshold = self._open_threshold(goal.target)
        goal_q = threshold + 0.1 * sign
        q0 = self._qpos(j)
        turn = spin * sign  # the world yaw sign of the opening
        reach = np.linalg.norm(rel, axis=-1)
        tall = np.ptp(corners[..., 2], axis=1) > 0.5 * np.ptp(corners[leaf, :, 2])
        tall[leaf] = False
        if not tall.any():
            raise NotImplementedError(f"scripted expert: {goal.target!r} has no handle bar to pull")
        bar = int(np.flatnonzero(tall)[np.argmax(reach[tall].mean(1))])  # the tall geom furthest out
        grip = corners[bar].mean(0)
        grip[2] = corners[bar, :, 2].max() - 0.02 + _FINGER_BELOW_EEF
        along = rel[leaf][np.argmax(reach[leaf])]
        along = along / np.linalg.norm(along)

        def at(q: float, lead: float = 0.0) -> np.ndarray:
            return self._turned(hinge, grip[:2] - hinge, spin * (q - q0) + turn * lead, grip[2])

        yaw0 = _yaw_for_closing_axis(along, self._eef_yaw())

        def past() -> bool:
            return (self._qpos(j) - goal_q) * sign > 0

        def held() -> bool:
            near = np.linalg.norm(self._eef()[0] - at(self._qpos(j))) < _HANDLE_SLIP
            return near and self._gripper_width() > _HANDLE_MIN_WIDTH

        return _PushPlan(
            grip, lambda: at(self._qpos(j), lead=_DOOR_LEAD), past, yaw0,
            lambda: yaw0 + spin * (self._qpos(j) - q0), grasp=True,
            holds=lambda: (self._qpos(j) - threshold) * sign > 0, held=held,
            replan=lambda: self._plan_open_door(goal),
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
        # backing out of a handle to grasp it again: the hand is at the start's height, nothing to stall on
        stuck = self._z_stalled(pos[2]) and pos[2] - p.start[2] < 0.02 and not self._regrip
        tol = 2.0 * _REACH_LINE_TOL if self._regrip else 0.006
        if self._reached(p.start, tol=tol) or stuck or self._timed_out():
            nxt = Phase.PUSH_REACH if p.reach is not None else Phase.PUSH_GRASP if p.grasp else Phase.PUSH
            self._set_phase(nxt)
            self._regrip = False
        fine = cfg.carry_speed if speed == cfg.fine_speed else None
        return self._servo(p.start, p.yaw, self._push_gripper(), speed, p.rot, xy_speed=fine)

    def _reach_error(self) -> np.ndarray:
        """The eef's offset from the handle in the hand's frame: along the closing axis, along the bar (the
        fingers' width across it), along the fingers (the depth still to go in)."""
        p = self._push
        return p.rot.T @ (p.reach - self._eef()[0])

    def _act_push_reach(self, goal: JointGoal) -> np.ndarray:
        """Move in from the start to the handle (the fingers open around it). Off the line in along the
        closing axis (pushed there, e.g. by action noise), it first goes back onto the line at its depth: a
        finger would land on the bar. The bar is long, so an offset along it does not matter."""
        cfg, p = self.config, self._push
        err = self._reach_error()
        close, bar, depth = np.abs(err)
        gated = close > _REACH_LINE_TOL
        there = close < 0.006 and depth < 0.008 and bar < 0.02
        near = close < _REACH_LINE_TOL and depth < 0.012 and bar < 0.03
        if there or (near and self._phase_steps > cfg.phase_timeout // 4) or self._timed_out():
            self._set_phase(Phase.PUSH_GRASP)
        step = err.copy()
        if gated:
            step[2] = min(step[2], 0.0)
        target = self._eef()[0] + p.rot @ step
        return self._servo(target, p.yaw, GRIPPER_OPEN, cfg.carry_speed, p.rot)

    def _act_push_grasp(self, goal: JointGoal) -> np.ndarray:
        p = self._push
        if self._phase_steps >= self.config.grasp_max_steps // 2:
            if p.held is not None and not p.held():
                self._let_go_to_regrip()
            else:
                self._set_phase(Phase.PUSH)
        hold = p.start if p.reach is None else p.reach
        return self._servo(hold, p.yaw, GRIPPER_CLOSE, self.config.carry_speed, p.rot)

    def _let_go_to_regrip(self) -> None:
        """Open the hand and, if retries are left, back out to the start and grasp the handle again."""
        self._regrip = self._retries < self.config.max_retries
        self._retries += self._regrip
        self._set_phase(Phase.PUSH_RELEASE)
        back_off = np.array([0.0, 0.0, 0.08]) if self._push.back_off is None else self._push.back_off
        self._retreat = self._eef()[0] + back_off

    def _act_push(self, goal: JointGoal) -> np.ndarray:
        p = self._push
        if p.done() or self._timed_out():
            self._set_phase(Phase.PUSH_RELEASE if p.grasp else Phase.PUSH_RETREAT)
            back_off = np.array([0.0, 0.0, 0.08]) if p.back_off is None else p.back_off
            self._retreat = self._eef()[0] + back_off
        elif p.held is not None and self._phase_steps > 2 and not p.held():
            self._let_go_to_regrip()
        return self._servo(p.target(), p.push_yaw(), GRIPPER_CLOSE, self.config.push_speed, p.rot)

    def _act_push_release(self, goal: JointGoal) -> np.ndarray:
        pos, _ = self._eef()
        if self._phase_steps >= self.config.release_steps:
            if self._regrip and self._push.replan is not None:
                # planned again: the handle moved with what the drawer opened before the fingers slipped
                self._push = self._push.replan()
                self._set_phase(Phase.PUSH_DESCEND)
            else:
                self._set_phase(Phase.PUSH_RETREAT)
        return self._servo(pos, self._eef_yaw(), GRIPPER_OPEN, 0.0, self._push.rot)

    def _act_push_retreat(self, goal: JointGoal) -> np.ndarray:
        p = self._push
        if self._reached(self._retreat, tol=0.02) or self._timed_out():
            self._tilted = p.rot is not None
            if p.replan is not None and not (p.holds or p.done)() and self._retries < self.config.max_retries:
                self._retries += 1  # the object slipped from the fingers: start again from where it is
                self._push = p.replan()
                self._set_phase(Phase.PUSH_APPROACH)
            else:
                self._goal_idx += 1
                self._start_goal()
            p = self._push
        return self._servo(self._retreat, self._eef_yaw(), self._push_gripper(), self.config.max_speed, p.rot)
