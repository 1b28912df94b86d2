"""The one robot-state convention StemVLA uses, shared by the env transform and the dataset loaders
(a top-level module, so that the data layer does not import the simulator layer).

LIBERO datasets (original HDF5, LeRobot, OpenVLA, openpi) store the proprioceptive state as
``[eef_pos (3), eef_axis_angle (3), gripper_qpos (2)]`` = 8 values. torchrl's ``LiberoEnv`` emits
``[eef_pos (3), eef_quat xyzw (4), gripper_qpos (2)]`` = 9 values. Seer and DreamVLA trained on
axis-angle but evaluated on Euler angles; using this single function on both sides avoids that bug.

Example:
    >>> import torch
    >>> q = torch.tensor([0.0, 0.0, 0.0, 1.0])  # identity, xyzw
    >>> quat_to_axis_angle(q)
    tensor([0., 0., 0.])
"""

from __future__ import annotations

import numpy as np
import torch

STATE_DIM = 8
ENV_STATE_DIM = 9


def quat_to_axis_angle(quat: torch.Tensor) -> torch.Tensor:
    """Convert quaternions ``[..., 4]`` in robosuite's ``(x, y, z, w)`` order to axis-angle ``[..., 3]``.

    Matches ``robosuite.utils.transform_utils.quat2axisangle``: ``w`` is clipped to ``[-1, 1]`` and a
    rotation angle close to zero maps to the zero vector.
    """
    if quat.shape[-1] != 4:
        raise ValueError(
            f"quat_to_axis_angle: expected quaternions of shape [..., 4], got {list(quat.shape)}"
        )
    xyz = quat[..., :3]
    w = quat[..., 3].clamp(-1.0, 1.0)
    den = torch.sqrt((1.0 - w * w).clamp_min(0.0))
    angle = 2.0 * torch.acos(w)
    small = den < 1e-8  # robosuite uses math.isclose(den, 0.0) on float64
    scale = torch.where(small, torch.zeros_like(den), angle / torch.where(small, torch.ones_like(den), den))
    return xyz * scale.unsqueeze(-1)


def env_state_to_dataset_state(state9: torch.Tensor) -> torch.Tensor:
    """Map torchrl ``LiberoEnv`` state ``[..., 9]`` (pos, quat xyzw, gripper) to the dataset's ``[..., 8]``."""
    if state9.shape[-1] != ENV_STATE_DIM:
        raise ValueError(
            f"env_state_to_dataset_state: expected ('observation','state') of shape [..., {ENV_STATE_DIM}] "
            f"(eef pos, eef quat, gripper qpos), got {list(state9.shape)}"
        )
    pos, quat, grip = state9[..., :3], state9[..., 3:7], state9[..., 7:9]
    return torch.cat([pos, quat_to_axis_angle(quat), grip], dim=-1)


def dataset_state(ee_pos: np.ndarray, ee_axis_angle: np.ndarray, gripper_qpos: np.ndarray) -> np.ndarray:
    """Assemble the 8-value state from HDF5 columns (``ee_states[:, :3]``, ``ee_states[:, 3:]``, ``gripper_states``)."""
    return np.concatenate([ee_pos, ee_axis_angle, gripper_qpos], axis=-1).astype(np.float32)
