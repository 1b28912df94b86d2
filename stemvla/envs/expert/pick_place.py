"""The pick-and-place skill: grasp planning (across an object, by a rim, by a top part) and the phases
approach, descend, grasp, lift, transport, lower, release and retreat.

Example:
    >>> from stemvla.envs.expert import ScriptedExpert
    >>> expert = ScriptedExpert(env); expert.reset()  # doctest: +SKIP
    >>> expert._plan_grasp("cream_cheese_1").pos.shape  # doctest: +SKIP
    (3,)
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from stemvla.envs.expert.config import GRIPPER_CLOSE, GRIPPER_OPEN, SETTLE_ACTION, Phase
from stemvla.envs.expert.geometry import (
    _FINGER_BELOW_EEF,
    _FINGER_REACH,
    _GRASP_DEPTH,
    _MAX_OPEN_WIDTH,
    _MIN_CLEARANCE,
    _PALM_ABOVE_EEF,
    _RIM_DEPTH,
    _clearance,
    _footprint_long_axis,
    _turn_onto,
    _yaw_for_closing_axis,
)
from stemvla.envs.expert.goals import PlaceGoal

# A rim geom this many times longer along the radius than across is a handle bar, grasped across.
_HANDLE_ELONGATION = 3.0


@dataclass
class _Grasp:
    pos: np.ndarray  # eef target position
    yaw: float


class _PickPlaceMixin:
    """Picks an object and places it on / in a target; mixed into :class:`ScriptedExpert`."""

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
        """Grasp a wide object by a rim geom, fingers closing radially (across a handle bar that sticks out):
        the nearest one to the hand whose outer finger stays clear of other objects (else the clearest)."""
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
        boxes = self._obstacle_boxes(obj, z - _FINGER_BELOW_EEF)
        spots, closings, outers, order = [], [], [], []
        for i in idx:
            radial = geom_xy[i] - center
            radial /= max(float(np.linalg.norm(radial)), 1e-9)
            across = np.array([-radial[1], radial[0]])
            if not self._is_handle_bar(corners[i], radial):  # a wall: the outer finger goes outside it
                spots.append(geom_xy[i])
                outers.append([geom_xy[i] + radial * _FINGER_REACH])
                closings.append(radial)
                order.append(float(np.linalg.norm(geom_xy[i] - eef_pos[:2])))  # the nearest to the hand
                continue
            # a handle: closed along its length, the fingers meet past its end; grasped across, anywhere
            # along it (another object may stand by its middle), both fingers beside it; the middle first,
            # then nearer the object (the further out, the more the object turns in the fingers as it lifts)
            half = 0.5 * float(np.ptp(corners[i][:, :2] @ radial)) - 0.015
            # or turned by up to 45 degrees where the palm (21 cm along the closing axis) would land on
            # another object beside the handle (a moka pot)
            near = float(np.linalg.norm(geom_xy[i] - eef_pos[:2]))
            offsets = [t for t in (0.0, -0.02, 0.02, -0.04, 0.04) if abs(t) <= max(half, 0.0)]
            for rank, (t, turn) in enumerate(itertools.product(offsets, (0.0, 0.4, -0.4, 0.8, -0.8))):
                c, s_ = np.cos(turn), np.sin(turn)
                closing = np.array([c * across[0] - s_ * across[1], s_ * across[0] + c * across[1]])
                order.append(near + 1e-3 * rank)
                spots.append(geom_xy[i] + radial * t)
                outers.append([spots[-1] + closing * _FINGER_REACH, spots[-1] - closing * _FINGER_REACH])
                closings.append(closing)
        clearance = np.array([min(_clearance(p, boxes) for p in o) for o in outers])
        dist = np.asarray(order)
        grasps = [
            _Grasp(np.array([*xy, z]), _yaw_for_closing_axis(c, self._eef_yaw()))
            for xy, c in zip(spots, closings)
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

    @staticmethod
    def _is_handle_bar(geom: np.ndarray, radial: np.ndarray) -> bool:
        """Whether a rim geom (its 8 corners) at ``radial`` from the object's centre is a bar that sticks out
        along the radius (a frying pan's handle, the pan's top) rather than a wall."""
        across = np.array([-radial[1], radial[0]])
        length, width = np.ptp(geom[:, :2] @ radial), np.ptp(geom[:, :2] @ across)
        return bool(length > _HANDLE_ELONGATION * width and width < _MAX_OPEN_WIDTH)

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

    def _target_xy(self, goal: PlaceGoal) -> np.ndarray:
        """Where the carried object's centre must go."""
        base = self._base
        if goal in self._drawer_goals:
            return self._drawer_window_xy(goal)
        if goal.target in base.object_sites_dict:
            site = base.sim.data.get_site_xpos(goal.target)[:2] + self._offsets.get(goal, 0.0)
            return self._centre_footprint(goal, site)
        return self._body_pos(goal.target)[:2]

    def _region_half(self, goal: PlaceGoal) -> np.ndarray | None:
        """World half-extents (x, y, z) of the box LIBERO's ``In`` check uses for region ``goal.target``
        (``abs(site_xmat @ size)``, as ``SiteObject.in_box``); ``None`` for other goals and for a drawer,
        whose placement is its own (:meth:`_drawer_window_xy`)."""
        site = self._base.object_sites_dict.get(goal.target)
        if goal.predicate != "in" or goal in self._drawer_goals or getattr(site, "size", None) is None:
            return None
        mat = self._base.sim.data.get_site_xmat(goal.target)
        return np.abs(mat @ np.asarray(site.size, dtype=float))

    def _centre_footprint(self, goal: PlaceGoal, site_xy: np.ndarray) -> np.ndarray:
        """Where the object's body must go for its footprint, not its body origin, to be centred between
        the walls around an ``in`` region: a caddy compartment is barely longer than a book, its region
        site is not midway between its walls, and a book's origin is not in its middle; either puts the
        book's end on a wall. The body, which is what ``In`` checks, stays 1 cm inside the region's box."""
        half = self._region_half(goal)
        if half is None:
            return site_xy
        pts = self._points(goal.obj).reshape(-1, 3)[:, :2]
        shift = self._body_pos(goal.obj)[:2] - 0.5 * (pts.min(0) + pts.max(0))
        room = np.maximum(half[:2] - 0.01, 0.0)
        return site_xy + np.clip(self._between_walls(goal, site_xy)[0] - site_xy + shift, -room, room)

    def _tight_fit(self, goal: PlaceGoal) -> bool:
        """Whether the carried object, as it is turned now, has less than 3 cm to spare along x or y
        between the walls around an ``in`` region (a book in a caddy compartment; not a can in a basket)."""
        if self._region_half(goal) is None:
            return False
        site = self._base.sim.data.get_site_xpos(goal.target)[:2]
        gap = self._between_walls(goal, site)[1]
        return bool(np.any(gap - np.ptp(self._points(goal.obj).reshape(-1, 3)[:, :2], axis=0) < 0.03))

    def _between_walls(self, goal: PlaceGoal, site_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Midpoint and distance, along x and along y, between the nearest walls on either side of
        ``site_xy`` of the object or fixture that holds region ``goal.target`` (collision boxes that rise
        above the region's floor and cross the line through the site); the site's coordinate and an
        infinite distance where one side has none."""
        holder = self._holder_of(goal.target)
        gap = np.full(2, np.inf)
        if holder is None:
            return site_xy, gap
        floor = float(self._base.sim.data.get_site_xpos(goal.target)[2] - self._region_half(goal)[2])
        boxes = self._points(holder)
        boxes = boxes[boxes[..., 2].max(1) > floor + 0.02]
        lo, hi = boxes[..., :2].min(1), boxes[..., :2].max(1)
        mid = site_xy.copy()
        for axis, other in ((0, 1), (1, 0)):
            crosses = (lo[:, other] < site_xy[other]) & (hi[:, other] > site_xy[other])
            below = hi[crosses & (hi[:, axis] <= site_xy[axis]), axis]
            above = lo[crosses & (lo[:, axis] >= site_xy[axis]), axis]
            if below.size and above.size:
                mid[axis] = 0.5 * (below.max() + above.min())
                gap[axis] = above.min() - below.max()
        return mid, gap

    def _holder_of(self, region: str) -> str | None:
        """The object or fixture whose body carries region site ``region`` (a caddy, a basket)."""
        body = int(self._model.site_bodyid[self._model.site(region).id])
        for name, bodies in self._body_sets.items():
            if body in bodies and len(self._geoms[name]):
                return name
        return None

    def _place_yaw(self, goal: PlaceGoal) -> float:
        """Hand yaw to carry and place ``goal.obj`` with: turned so that an elongated object's long side
        runs along an ``in`` region's long side (a book into a caddy compartment narrower than the book
        is long), or along the nearer side of a square one (a slanted book takes more room than the
        compartment has to spare); the grasp yaw otherwise. Of the two turns that do it, the one that
        keeps the hand's yaw within ``[-pi/2, pi/2]`` (as every grasp yaw) and turns it least."""
        yaw, half = self._grasp.yaw, self._region_half(goal)
        if half is None:
            return yaw
        axis, elongation = _footprint_long_axis(self._points(goal.obj).reshape(-1, 3)[:, :2])
        if elongation < 2.0:
            return yaw
        if max(half[:2]) < 1.5 * min(half[:2]):  # a square region: along the nearer of its sides
            side = np.array([1.0, 0.0]) if abs(axis[0]) >= abs(axis[1]) else np.array([0.0, 1.0])
        else:
            side = np.array([1.0, 0.0]) if half[0] > half[1] else np.array([0.0, 1.0])
        turn = _turn_onto(axis, side)
        turns = [turn + k * np.pi for k in (-1, 0, 1) if abs(yaw + turn + k * np.pi) <= np.pi / 2 + 1e-6]
        return yaw + min(turns or [turn], key=abs)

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
        # sideways correction at its own speed only in the slow last centimetres: higher up, it would take
        # the hand straight over the grasp, past the edge of an open drawer the proportional path misses
        fine = cfg.carry_speed if speed == cfg.fine_speed else None
        return self._servo(g.pos, g.yaw, GRIPPER_OPEN, speed, xy_speed=fine)

    def _act_grasp(self, goal: PlaceGoal) -> np.ndarray:
        g, cfg = self._grasp, self.config
        width = self._gripper_width()
        stalled = abs(width - getattr(self, "_last_width", width + 1.0)) < 3e-4
        self._last_width = width
        if (self._phase_steps >= cfg.grasp_steps and stalled) or self._phase_steps >= cfg.grasp_max_steps:
            self._obj_z0 = self._body_pos(goal.obj)[2]
            self._eef_z0 = self._eef()[0][2]
            self._lift_xy = g.pos[:2].copy()
            self._slide = self._plan_slide(goal)
            self._set_phase(Phase.LIFT if self._slide is None else Phase.SLIDE)
        return self._servo(g.pos, g.yaw, GRIPPER_CLOSE, cfg.fine_speed, xy_speed=cfg.carry_speed)

    def _plan_slide(self, goal: PlaceGoal) -> np.ndarray | None:
        """Where the eef drags the grasped object along the table before it lifts: out from under an
        overhang (an open drawer stands over a bowl in front of its cabinet, and the hand's top would hit
        the drawer's bottom). ``None`` when nothing overhangs the hand or the object."""
        if goal.predicate == "clear":
            pos, _ = self._eef()
            return np.array([*(pos[:2] + self._clear_shift[goal]), pos[2] + 0.005])
        if goal not in self._drawer_goals:
            return None
        pos, rot = self._eef()
        out = self._drawer_out(goal.target)[:2]
        side = np.array([-out[1], out[0]])
        close = rot[:2, 0] / max(float(np.linalg.norm(rot[:2, 0])), 1e-9)
        across = np.array([close[1], -close[0]])
        palm = [pos[:2] + a * close + b * across for a in (-0.105, 0.105) for b in (-0.04, 0.04)]
        foot = np.concatenate([np.asarray(palm), self._points(goal.obj).reshape(-1, 3)[:, :2]])
        f_out, f_side = foot @ out, foot @ side
        drawer = self._body_corners(int(self._model.jnt_bodyid[self._joint_of(goal.target)]))
        bottom = drawer[..., 2].min(1)
        front = -np.inf
        for g in drawer[(bottom > pos[2]) & (bottom < pos[2] + 0.15)]:  # above the grasp, below the lift
            g_out, g_side = g[:, :2] @ out, g[:, :2] @ side
            if g_side.max() > f_side.min() and g_side.min() < f_side.max() and g_out.max() > f_out.min():
                front = max(front, float(g_out.max()))
        if front == -np.inf or front - float(f_out.min()) + 0.02 > 0.12:  # nothing over it / too far to drag
            return None
        dist = front - float(f_out.min()) + 0.02
        return np.array([pos[0] + out[0] * dist, pos[1] + out[1] * dist, pos[2] + 0.005])

    def _act_slide(self, goal: PlaceGoal) -> np.ndarray:
        g = self._grasp
        if self._reached(self._slide, tol=0.01) or self._timed_out():
            self._lift_xy = self._slide[:2].copy()
            self._obj_z0 = self._body_pos(goal.obj)[2]
            self._eef_z0 = self._eef()[0][2]
            self._set_phase(Phase.RELEASE if goal.predicate == "clear" else Phase.LIFT)
        return self._servo(self._slide, g.yaw, GRIPPER_CLOSE, self.config.max_speed)

    def _plan_clearance(self, obj: str, target: str, room: float) -> np.ndarray | None:
        """How far (xy) to slide ``obj`` over the table so that drawer ``target``, opened by ``room``,
        does not stand over it; ``None`` when the hand can still grasp it by the rim outside the drawer.
        The shortest slide (1 cm steps, 16 directions, those nearest the drawer's opening direction
        first) whose object footprint stays 2 cm from the open drawer and 1 cm from everything else."""
        out = self._drawer_out(target)[:2]
        j = self._joint_of(target)
        sign, _ = self._open_threshold(target)
        opening = max(room - self._qpos(j) * sign, 0.0)
        drawer = self._body_corners(int(self._model.jnt_bodyid[j])).reshape(-1, 3)[:, :2] + out * opening
        pts = self._points(obj).reshape(-1, 3)
        if float((pts[:, :2] @ out).max() - (drawer @ out).max()) >= _FINGER_REACH + 0.005:
            return None
        d_lo, d_hi = drawer.min(0) - 0.02, drawer.max(0) + 0.02
        lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
        others = self._obstacle_boxes(obj, float(pts[:, 2].min()) + 0.005)
        angles = np.linspace(-np.pi, np.pi, 16, endpoint=False)
        angles = angles[np.argsort(np.abs(angles))]
        dirs = [np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ out for a in angles]
        for dist in np.arange(0.01, 0.161, 0.01):
            for u in dirs:
                a, b = lo + u * dist, hi + u * dist
                if np.all(b > d_lo) and np.all(a < d_hi):
                    continue  # still under the open drawer
                hit = (others[:, 0] < b[0] + 0.01) & (others[:, 2] > a[0] - 0.01)
                hit &= (others[:, 1] < b[1] + 0.01) & (others[:, 3] > a[1] - 0.01)
                if not hit.any():
                    return u * dist
        return None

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
        target = np.array([self._lift_xy[0], self._lift_xy[1], self._carry_z(goal)])
        lifted = pos[2] - self._eef_z0
        if lifted > 0.03:
            obj_rise = self._body_pos(goal.obj)[2] - self._obj_z0
            if obj_rise < 0.5 * lifted or self._gripper_width() < 0.002:
                return self._regrasp(goal)
        if self._reached(target, tol=0.02) or self._timed_out():
            self._grasp.yaw = self._place_yaw(goal)  # from here on the hand turns to the placing yaw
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
        elif self._ready_to_lower(goal, target) or self._timed_out():
            self._place_z = self._plan_place_z(goal)
            self._set_phase(Phase.LOWER)
        return self._servo(target, g.yaw, GRIPPER_CLOSE, cfg.carry_speed)

    def _ready_to_lower(self, goal: PlaceGoal, target: np.ndarray) -> bool:
        """Whether the eef is over the carry target, at the placing yaw. Where the object comes down
        between walls with little to spare (:meth:`_tight_fit`), it must also be 4 mm close, not 1 cm,
        and have stopped: a hand that only passes the target runs on
        by some millimetres as it starts lowering, and puts the book's end on a wall."""
        moved = self._step_moved()
        if not self._tight_fit(goal):  # the yaw only where the hand may have turned (an `in` region)
            return self._reached(
                target, None if self._region_half(goal) is None else self._grasp.yaw, tol=0.01
            )
        return self._reached(target, self._grasp.yaw, tol=0.004) and moved < 0.001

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
        name = self._container_of(goal)
        return None if name is None else float(self._points(name)[..., 2].max())

    def _container_of(self, goal: PlaceGoal) -> str | None:
        """The movable object (a basket) whose region ``goal.target`` is, or ``None``."""
        if goal.predicate != "in" or goal.target not in self._base.object_sites_dict:
            return None
        body = int(self._model.site_bodyid[self._model.site(goal.target).id])
        for name in self._base.objects_dict:
            if name != goal.obj and body in self._body_sets[name] and len(self._geoms[name]):
                return name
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
        # between close walls the sideways correction keeps its own speed all the way down: the arm drifts
        # sideways as it lowers fast, and a book in a caddy compartment has millimetres to spare
        fine = cfg.carry_speed if speed == cfg.fine_speed or self._tight_fit(goal) else None
        return self._servo(target, g.yaw, GRIPPER_CLOSE, speed, xy_speed=fine)

    def _act_release(self, goal: PlaceGoal) -> np.ndarray:
        pos, _ = self._eef()
        if self._phase_steps >= self.config.release_steps and goal.predicate == "clear":
            self._goal_idx += 1  # the next goal's approach rises first: no retreat (it costs ~15 steps)
            self._start_goal()
        elif self._phase_steps >= self.config.release_steps:
            self._set_phase(Phase.RETREAT)
            self._retreat = pos + np.array([0.0, 0.0, 0.08])
            self._container = self._container_of(goal)
            self._container_z0 = self._body_pos(self._container)[2] if self._container else 0.0
            self._unhooked = False
        return self._servo(pos, self._grasp.yaw, GRIPPER_OPEN, 0.0)

    def _act_retreat(self, goal: PlaceGoal) -> np.ndarray:
        pos, _ = self._eef()
        if self._container and not self._unhooked:
            center = self._body_pos(self._container)
            if center[2] - self._container_z0 > 0.01:
                # the palm (21 cm) is wedged between the basket's walls and lifts it (an object placed
                # off the basket's centre, LIBERO-10 task 1): put it down, centre the hand over it, rise
                self._unhooked = True
                low = pos[2] - (center[2] - self._container_z0) - 0.01
                self._unhook = [np.array([pos[0], pos[1], low]), np.array([center[0], center[1], low])]
                self._retreat = np.array([center[0], center[1], low + 0.1])
        if self._container and self._unhooked and self._unhook:
            if self._reached(self._unhook[0], tol=0.01) or self._phase_steps > self.config.phase_timeout // 2:
                self._unhook.pop(0)
                self._phase_steps = 0
            if self._unhook:
                return self._servo(self._unhook[0], self._grasp.yaw, GRIPPER_OPEN, self.config.fine_speed)
        if self._reached(self._retreat, tol=0.02) or self._timed_out():
            self._goal_idx += 1
            self._start_goal()
        return self._servo(self._retreat, self._grasp.yaw, GRIPPER_OPEN, self.config.max_speed)
