"""LIBERO as a torchrl environment, its transforms, chunk executors and the scripted expert.

The simulator itself is the ``libero`` extra (``pip install -e ".[libero]"``); importing this package
works without it, and :func:`has_libero` tells whether the simulator is installed.
"""

from stemvla.envs.chunking import ChunkExecutor, macro_step, receding_horizon
from stemvla.envs.libero import (
    SUITE_MAX_STEPS,
    has_libero,
    make_libero_env,
    num_tasks,
    task_init_states,
    task_instruction,
    task_names,
)
from stemvla.envs.transforms import (
    DatasetStateTransform,
    FeatureHistoryEncoder,
    GripperAction,
    HistoryMask,
    ResetModuleTransform,
    feature_history,
    frame_history,
)
from stemvla.robot_state import dataset_state, env_state_to_dataset_state, quat_to_axis_angle

__all__ = [
    "SUITE_MAX_STEPS",
    "ChunkExecutor",
    "DatasetStateTransform",
    "FeatureHistoryEncoder",
    "GripperAction",
    "HistoryMask",
    "ResetModuleTransform",
    "dataset_state",
    "env_state_to_dataset_state",
    "feature_history",
    "frame_history",
    "has_libero",
    "macro_step",
    "make_libero_env",
    "num_tasks",
    "quat_to_axis_angle",
    "receding_horizon",
    "task_init_states",
    "task_instruction",
    "task_names",
]
