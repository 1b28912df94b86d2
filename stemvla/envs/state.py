"""Moved to :mod:`stemvla.robot_state` (shared by the env and the data layer); re-exported here."""

from stemvla.robot_state import (
    ENV_STATE_DIM,
    STATE_DIM,
    dataset_state,
    env_state_to_dataset_state,
    quat_to_axis_angle,
)

__all__ = ["ENV_STATE_DIM", "STATE_DIM", "dataset_state", "env_state_to_dataset_state", "quat_to_axis_angle"]
