"""What the expert reads from a MuJoCo model: body subtrees, collision boxes, the Panda hand's geometry,
rotations. Pure numpy on a MuJoCo ``model`` / ``data`` pair.

Example:
    >>> import numpy as np
    >>> from stemvla.envs.expert.geometry import _clearance
    >>> _clearance(np.array([0.0, 0.0]), np.array([[0.03, -1.0, 1.0, 1.0]]))
    0.03
"""

from __future__ import annotations

from typing import Any

import numpy as np

# Panda hand geometry relative to the grip site (the eef position), measured on the LIBERO model.
_FINGER_BELOW_EEF = 0.013  # the fingertips reach this far below the eef site
_MAX_OPEN_WIDTH = 0.068  # largest object width the open fingers (~7.8 cm gap) take with margin
_GRASP_DEPTH = 0.028  # how far below an object's top the eef goes for a grasp across the object
_RIM_DEPTH = 0.016  # the same for a rim grasp
_PALM_ABOVE_EEF = 0.022  # the palm's collision box starts this far above the eef site
_FINGER_REACH = 0.045  # distance from the grasp centre to the middle of an open finger
_MIN_CLEARANCE = 0.015  # an open finger this far from other objects does not touch them
# Top-down orientation of the grip site (the frame OSC controls) at yaw 0; the fingers close along the
# site's x axis, here world y.
_R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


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


def _footprint_long_axis(points_xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit xy direction of the long side of the points' footprint (perpendicular to its narrowest width
    over 36 angles) and the footprint's elongation, long side / narrowest width.

    Example:
        >>> axis, ratio = _footprint_long_axis(np.array([[0.0, 0.0], [0.0, 0.1], [0.02, 0.0], [0.02, 0.1]]))
        >>> np.round(np.abs(axis), 3).tolist(), round(ratio, 1)
        ([0.0, 1.0], 5.0)
    """
    angles = np.linspace(0.0, np.pi, 36, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles)], 1)
    proj = points_xy @ dirs.T
    widths = proj.max(0) - proj.min(0)
    k = int(np.argmin(widths))
    axis = np.array([-dirs[k][1], dirs[k][0]])
    along = points_xy @ axis
    return axis, float((along.max() - along.min()) / max(widths[k], 1e-9))


def _turn_onto(axis_xy: np.ndarray, onto_xy: np.ndarray) -> float:
    """Smallest rotation about z (rad, in ``[-pi/2, pi/2)``) that lays the undirected line ``axis_xy`` on
    ``onto_xy``.

    Example:
        >>> round(_turn_onto(np.array([1.0, 0.0]), np.array([0.0, -1.0])), 3)
        -1.571
    """
    turn = float(np.arctan2(onto_xy[1], onto_xy[0]) - np.arctan2(axis_xy[1], axis_xy[0]))
    return (turn + np.pi / 2) % np.pi - np.pi / 2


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


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` about unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * kx @ kx
