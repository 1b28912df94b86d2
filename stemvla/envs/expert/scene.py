"""Simulator access and motion primitives shared by every skill: eef pose, object geometry, obstacles,
ray-cast support heights, contacts, and the servo that turns a target pose into an OSC_POSE action.

Example:
    >>> from stemvla.envs.expert import ScriptedExpert
    >>> expert = ScriptedExpert(env); expert.reset()  # doctest: +SKIP
    >>> expert._eef()[0].shape  # doctest: +SKIP
    (3,)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stemvla.envs.expert.config import _POS_SCALE, _ROT_SCALE
from stemvla.envs.expert.geometry import _R_DOWN, _geom_corners, _mat_to_axis_angle, _rot_z

_MAX_RAY_HITS = 200  # geoms a support-height ray cast passes through at most


class _SceneMixin:
    """Reads the simulator and servos the eef; mixed into :class:`ScriptedExpert`."""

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

    def _z_stalled(self, z: float, window: int = 6, eps: float = 0.002) -> bool:
        """Whether the eef went down less than ``eps`` over the last ``window`` steps of this phase."""
        self._z_history.append(float(z))
        return len(self._z_history) > window and self._z_history[-window - 1] - z < eps

    def _step_moved(self) -> float:
        """How far (m) the eef moved since the previous call in this phase (``inf`` on the first)."""
        pos = self._eef()[0]
        prev, self._prev_eef = getattr(self, "_prev_eef", None), (self._phase_steps, pos)
        if prev is None or prev[0] != self._phase_steps - 1:
            return float("inf")
        return float(np.linalg.norm(pos - prev[1]))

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

    def _surface_z(self, xy: np.ndarray, exclude: set[int]) -> float:
        """Height of the first collision surface below ``xy`` that is not in ``exclude`` (a ray cast)."""
        import mujoco

        model, data = self._model, self._data
        z = 2.5
        geomid = np.zeros(1, dtype=np.int32)
        groups = np.ones(6, dtype=np.uint8)
        # the ray passes every geom above the surface, visual ones included: with the hand over the target
        # the arm, the hand and a tall carried object (an upright book) are some 20, so the cap is generous
        for _ in range(_MAX_RAY_HITS):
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
        self,
        target: np.ndarray,
        yaw: float,
        gripper: float,
        max_speed: float,
        rot: np.ndarray | None = None,
        xy_speed: float | None = None,
    ) -> np.ndarray:
        """Action that moves the eef toward ``target`` / ``yaw`` (top-down; or toward the orientation
        ``rot`` when given, e.g. a hand held sideways at a drawer handle) by at most ``max_speed``.

        ``xy_speed``: clip the horizontal part on its own, to this, and only the vertical one to
        ``max_speed``. A slow descent onto a grasp must still correct sideways drift (a perturbed arm):
        clipped together, a steady push of 1-2 cm per step held the hand 3 cm off the grasp."""
        pos, eef_rot = self._eef()
        err = target - pos
        delta = self.config.pos_gain * err
        if xy_speed is not None:
            flat = float(np.linalg.norm(delta[:2]))
            if flat > xy_speed:
                delta[:2] *= xy_speed / flat
            delta[2] = np.clip(delta[2], -max_speed, max_speed)
            max_speed = max(max_speed, xy_speed)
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

    def _timed_out(self) -> bool:
        return self._phase_steps > self.config.phase_timeout
