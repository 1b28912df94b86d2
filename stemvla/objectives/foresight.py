"""Foresight losses: future spatial-geometry features (FSGWP, eq. 6) and future pixels.

Both are mean squared errors between a head's prediction and the label of frame t+n that the
dataset (or the feature precompute) wrote. They read no network: the policy writes the predictions.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla.objectives.foresight import FutureGeometryLoss
    >>> td = TensorDict({("prediction", "future_geometry"): torch.zeros(2, 4, 8),
    ...                  ("target", "future_geometry"): torch.ones(2, 4, 8)}, batch_size=[2])
    >>> FutureGeometryLoss()(td)["loss_geometry"]
    tensor(1.)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from stemvla import keys
from stemvla._checks import StemVLAInputError, check_tensor
from stemvla.modules.heads import image_target


class _ForesightLoss(LossModule):
    """MSE between ``prediction`` and ``target``; an optional per-sample ``valid`` mask."""

    loss_name = "loss"

    def __init__(self, coeff: float = 1.0, reduction: str = "mean") -> None:
        super().__init__()
        self.reduction = reduction
        self.register_coeff_buffer("coeff", float(coeff))
        self.in_keys = [self.tensor_keys.prediction, self.tensor_keys.target]
        self.out_keys = [self.loss_name]

    def _loss_mask_keys(self):  # masks handled here, per sample
        return ()

    def _set_in_keys(self) -> None:
        self.in_keys = [self.tensor_keys.prediction, self.tensor_keys.target]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def _target(self, td: TensorDictBase, pred: torch.Tensor) -> torch.Tensor:
        return check_tensor(td, self.tensor_keys.target, floating=True, module=type(self).__name__)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        pred = check_tensor(td, self.tensor_keys.prediction, floating=True, module=name)
        target = self._target(td, pred).to(pred.dtype)
        if target.shape != pred.shape:
            raise StemVLAInputError(
                f"{name}: target {self.tensor_keys.target!r} has shape {list(target.shape)}, expected the "
                f"prediction's shape {list(pred.shape)}"
            )
        err = (pred - target).pow(2).flatten(td.batch_dims).mean(-1)  # per-sample MSE
        valid = td.get(self.tensor_keys.valid, None) if self.tensor_keys.valid is not None else None
        if valid is not None:
            valid = valid.reshape(err.shape).bool()
            mse = torch.where(valid, err, torch.zeros_like(err)).sum() / valid.sum().clamp_min(1)
        else:
            mse = err.mean()
        return TensorDict({self.loss_name: self.coeff * mse, "mse": mse.detach()}, [])


class FutureGeometryLoss(_ForesightLoss):
    """Eq. 6 of the paper: MSE over the predicted VGGT feature map of frame t+n (default weight 0.1 in
    :class:`StemVLALoss`). See the module docstring for an example."""

    loss_name = "loss_geometry"

    @dataclass
    class _AcceptedKeys:
        prediction: NestedKey = keys.PRED_FUTURE_GEOMETRY
        target: NestedKey = keys.TARGET_FUTURE_GEOMETRY
        valid: NestedKey | None = None

    default_keys = _AcceptedKeys


class FutureImageLoss(_ForesightLoss):
    """MSE between the predicted future frame ``[3, S, S]`` in [0, 1] and frame t+n (uint8 or float),
    resized to the prediction's size.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("prediction", "future_image"): torch.zeros(2, 3, 8, 8),
        ...                  ("target", "future_image"): torch.zeros(2, 3, 16, 16, dtype=torch.uint8)}, [2])
        >>> FutureImageLoss()(td)["loss_image"]
        tensor(0.)
    """

    loss_name = "loss_image"

    @dataclass
    class _AcceptedKeys:
        prediction: NestedKey = keys.PRED_FUTURE_IMAGE
        target: NestedKey = keys.TARGET_FUTURE_IMAGE
        valid: NestedKey | None = None

    default_keys = _AcceptedKeys

    def _target(self, td: TensorDictBase, pred: torch.Tensor) -> torch.Tensor:
        frames = check_tensor(
            td, self.tensor_keys.target, trailing_shape=(3, None, None), module=type(self).__name__
        )
        return image_target(frames, pred.shape[-1])
