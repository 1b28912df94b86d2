"""Dragging a flat object over the table: a plate, too wide for the open fingers and too flat for a rim
grasp, is moved by the closed fingertips pressed on its floor, through the push phases.

Example:
    >>> from stemvla.envs.expert import ScriptedExpert
    >>> expert = ScriptedExpert(env); expert.reset()  # doctest: +SKIP
    >>> expert.goals  # doctest: +SKIP
    [PlaceGoal(predicate='drag', obj='plate_1', target='main_table_stove_front_region')]
"""

from __future__ import annotations

import numpy as np

from stemvla.envs.expert.articulation import _PushPlan
from stemvla.envs.expert.geometry import _MAX_OPEN_WIDTH, _clearance, _yaw_for_closing_axis
from stemvla.envs.expert.goals import PlaceGoal

# Top-down, the closed fingers' collision meshes reach this far below the eef site (what touches the
# plate's floor; the finger pads sit higher).
_CLOSED_TIP_BELOW_EEF = 0.007
# The eef aims this far below where the fingertips touch the floor: OSC's stiffness turns it into the
# normal force whose friction (fingers 1.0 against the plate's 0.95 on the table) drags the plate along.
_DRAG_PRESS = 0.01
# The object's centre ends this far inside the target region's edges (LIBERO's table regions are 8 x 8
# cm; the object's centre has to end inside) ...
_DRAG_MARGIN = 0.02
# ... within this distance of the path's end. A corner of the path counts as passed this close.
_DRAG_TOL, _CORNER_TOL = 0.01, 0.015
# Fingertips this far (xy) from the object's centre have slid off its floor onto the rim: start again.
_DRAG_SLIP = 0.04
# The eef target runs at most this far ahead in xy: the servo clips the whole displacement to one speed,
# and a far target would leave next to nothing of the press (the fingers lost the floor and tipped the
# plate up on its rim).
_DRAG_LEAD = 0.03


class _DragMixin:
    """Plans a drag (fingertips on an object's floor) for the push phases; mixed into
    :class:`ScriptedExpert`."""

    def _is_dragged(self, goal: PlaceGoal) -> bool:
        """Whether ``goal`` (``on``) slides its object instead of carrying it: a flat object (under 3 cm)
        wider than the open fingers both ways, going to a region on the surface it stands on."""
        if goal.target not in self._base.object_sites_dict or not len(self._geoms.get(goal.obj, ())):
            return False
        pts = self._points(goal.obj).reshape(-1, 3)
        width = float(np.ptp(pts[:, :2], axis=0).min())
        region_z = float(self._base.sim.data.get_site_xpos(goal.target)[2])
        flat = np.ptp(pts[:, 2]) < 0.03 and width > _MAX_OPEN_WIDTH
        return bool(flat and abs(region_z - pts[:, 2].min()) < 0.03)

    def _object_center(self, obj: str) -> np.ndarray:
        """Centre (xy) of ``obj``'s collision footprint."""
        pts = self._points(obj).reshape(-1, 3)[:, :2]
        return 0.5 * (pts.max(0) + pts.min(0))

    def _drag_path(self, obj: str, region: str) -> list[np.ndarray]:
        """Waypoints (xy) of ``obj``'s centre into ``region``: of the straight and the L-shaped paths (along
        the region's axes) to 3 x 3 points of the region (``_DRAG_MARGIN`` inside), the one whose swept
        footprint (a disc) overlaps other objects and fixtures least, then the shortest. A plate dragged
        straight to the region's centre pushed the cream cheese ahead of it into the stove and stuck."""
        data = self._base.sim.data
        pts = self._points(obj).reshape(-1, 3)
        radius = 0.5 * float(np.ptp(pts[:, :2], axis=0).min())
        boxes = self._obstacle_boxes(obj, float(pts[:, 2].min()) + 0.005)
        half = np.maximum(
            np.asarray(self._base.object_sites_dict[region].size, dtype=float)[:2] - _DRAG_MARGIN, 0
        )
        center, axes = data.get_site_xpos(region)[:2], data.get_site_xmat(region)[:2, :2]
        start = self._body_pos(obj)[:2]
        local0 = axes.T @ (start - center)
        best: tuple[float, float, list[np.ndarray]] | None = None
        for a in (-1.0, 0.0, 1.0):
            for b in (-1.0, 0.0, 1.0):
                end = half * np.array([a, b])
                corners = [np.array([end[0], local0[1]]), np.array([local0[0], end[1]])]
                for path in ([end], [corners[0], end], [corners[1], end]):
                    path = [center + axes @ p for p in path]
                    cost, length = self._sweep_cost(start, path, radius, boxes)
                    if best is None or (round(cost, 5), length) < (round(best[0], 5), best[1]):
                        best = (cost, length, path)
        assert best is not None
        return best[2]

    @staticmethod
    def _sweep_cost(
        start: np.ndarray, path: list[np.ndarray], radius: float, boxes: np.ndarray
    ) -> tuple[float, float]:
        """``(overlap, length)`` of a disc of ``radius`` moved from ``start`` through ``path``: overlap sums
        how deep (m) the disc reaches into the nearest box, every 5 mm of the way."""
        cost, length = 0.0, 0.0
        for a, b in zip([start, *path[:-1]], path):
            seg = float(np.linalg.norm(b - a))
            length += seg
            for t in np.linspace(0.0, 1.0, max(int(seg / 0.005), 1) + 1)[1:]:
                cost += max(radius - _clearance(a + (b - a) * t, boxes), 0.0) * 0.005
        return cost, length

    def _plan_drag(self, goal: PlaceGoal) -> _PushPlan:
        """Drag ``goal.obj`` along :meth:`_drag_path` into its target region: the closed fingertips go down
        onto the floor at the object's centre (the descent stalls there, before any sideways move) and
        press while the hand moves the object toward the next waypoint. The hand's lead is measured from the
        object, so a small slip is made up for; fingertips that slid off the floor end the drag, and it is
        planned again. Pushing the rim from outside either wedged the fingertips under its overhang (it
        tipped the plate up) or had no room for the palm by the cabinet; pushing it from inside, the fingers
        rode up its inner slope."""
        center = self._object_center(goal.obj)
        path = self._drag_path(goal.obj, goal.target)
        floor = self._surface_z(center, self._robot_bodies)
        press_z = floor + _CLOSED_TIP_BELOW_EEF - _DRAG_PRESS
        start = np.array([center[0], center[1], press_z])
        away = path[0] - center
        away = away / max(float(np.linalg.norm(away)), 1e-9)
        yaw = _yaw_for_closing_axis(np.array([-away[1], away[0]]), self._eef_yaw())  # fingers side by side

        def obj_xy() -> np.ndarray:
            return self._body_pos(goal.obj)[:2]

        def target() -> np.ndarray:
            if len(path) > 1 and np.linalg.norm(obj_xy() - path[0]) < _CORNER_TOL:
                path.pop(0)
            pos, _ = self._eef()
            ahead = path[0] - obj_xy()
            ahead *= min(1.0, _DRAG_LEAD / max(float(np.linalg.norm(ahead)), 1e-9))
            return np.array([pos[0] + ahead[0], pos[1] + ahead[1], press_z])

        def there() -> bool:
            return len(path) == 1 and float(np.linalg.norm(obj_xy() - path[0])) < _DRAG_TOL

        def there_or_slipped() -> bool:
            return there() or float(np.linalg.norm(self._eef()[0][:2] - obj_xy())) > _DRAG_SLIP

        replan = lambda: self._plan_drag(goal)  # noqa: E731
        return _PushPlan(start, target, there_or_slipped, yaw, lambda: yaw, holds=there, replan=replan)
