"""StemVLA losses in torchrl ``LossModule`` style (``loss_*`` outputs, ``set_keys``)."""

from stemvla.objectives.action import DiffusionActionLoss, FlowMatchingActionLoss, default_action_loss
from stemvla.objectives.foresight import FutureGeometryLoss, FutureImageLoss
from stemvla.objectives.rl import ChainActor, DenoisingPPOLoss, add_values, group_advantage
from stemvla.objectives.stemvla_loss import StemVLALoss, total_loss

__all__ = [
    "ChainActor",
    "DenoisingPPOLoss",
    "DiffusionActionLoss",
    "FlowMatchingActionLoss",
    "FutureGeometryLoss",
    "FutureImageLoss",
    "StemVLALoss",
    "add_values",
    "default_action_loss",
    "group_advantage",
    "total_loss",
]
