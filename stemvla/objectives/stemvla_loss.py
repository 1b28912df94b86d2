"""StemVLALoss: the paper's training objective, an action loss plus the two foresight losses.

``L = w_action * L_action + w_geometry * L_FSGWP + w_image * L_pixel`` with default weights
1.0 / 0.1 / 0.1. The action loss is any LossModule that writes ``loss_action`` (diffusion for the DiT
actor, flow matching for the flow actor); the foresight terms are skipped when the policy has no
such head (ablations). Weights are buffers and can be changed at run time with :meth:`set_coeffs`.

Example:
    >>> import torch
    >>> from stemvla.policy import make_stemvla
    >>> from stemvla.objectives.stemvla_loss import StemVLALoss
    >>> from stemvla.synthetic import synthetic_batch
    >>> policy = make_stemvla("tiny")
    >>> loss_fn = StemVLALoss(policy)
    >>> losses = loss_fn(synthetic_batch(policy.config, batch_size=2))
    >>> sorted(k for k in losses.keys() if k.startswith("loss_"))
    ['loss_action', 'loss_geometry', 'loss_image']
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from stemvla import keys
from stemvla.objectives.action import default_action_loss
from stemvla.objectives.foresight import FutureGeometryLoss, FutureImageLoss


class StemVLALoss(LossModule):
    """Combined StemVLA objective over a :class:`~stemvla.policy.StemVLAPolicy`.

    Args:
        policy: the policy; its training path writes latents and head predictions.
        action_loss: the actor's loss; default: :func:`~stemvla.objectives.action.default_action_loss` of
            ``policy.actor``.
        action_coeff, geometry_coeff, image_coeff: loss weights (paper: 1.0 / 0.1 / 0.1).
    """

    @dataclass
    class _AcceptedKeys:
        action: NestedKey = keys.ACTION_CHUNK
        pad_mask: NestedKey = keys.ACTION_IS_PAD
        geometry_target: NestedKey = keys.TARGET_FUTURE_GEOMETRY
        image_target: NestedKey = keys.TARGET_FUTURE_IMAGE

    default_keys = _AcceptedKeys

    def __init__(
        self,
        policy: torch.nn.Module,
        action_loss: LossModule | None = None,
        *,
        action_coeff: float = 1.0,
        geometry_coeff: float = 0.1,
        image_coeff: float = 0.1,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.action_loss = action_loss if action_loss is not None else default_action_loss(policy.actor)
        self.geometry_loss = FutureGeometryLoss() if policy.geometry_head is not None else None
        self.image_loss = FutureImageLoss() if policy.image_head is not None else None
        self.register_coeff_buffer("action_coeff", float(action_coeff))
        self.register_coeff_buffer("geometry_coeff", float(geometry_coeff))
        self.register_coeff_buffer("image_coeff", float(image_coeff))
        self._sync_keys()

    def _sync_keys(self) -> None:
        tk = self.tensor_keys
        self.action_loss.set_keys(action=tk.action, pad_mask=tk.pad_mask)
        if self.geometry_loss is not None:
            self.geometry_loss.set_keys(target=tk.geometry_target)
        if self.image_loss is not None:
            self.image_loss.set_keys(target=tk.image_target)
        self.in_keys = list(
            dict.fromkeys([*self.policy.in_keys, tk.action, tk.pad_mask, *self._target_keys()])
        )
        self.out_keys = (
            ["loss_action"]
            + (["loss_geometry"] if self.geometry_loss is not None else [])
            + (["loss_image"] if self.image_loss is not None else [])
        )

    def _target_keys(self) -> list[NestedKey]:
        out = []
        if self.geometry_loss is not None:
            out.append(self.tensor_keys.geometry_target)
        if self.image_loss is not None:
            out.append(self.tensor_keys.image_target)
        return out

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._sync_keys()

    def set_coeffs(
        self, *, action: float | None = None, geometry: float | None = None, image: float | None = None
    ) -> None:
        """Change the loss weights in place (e.g. from a schedule)."""
        for name, value in (("action_coeff", action), ("geometry_coeff", geometry), ("image_coeff", image)):
            if value is not None:
                getattr(self, name).fill_(float(value))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        work = self.policy.forward_train(td, geometry_target_key=self.tensor_keys.geometry_target)
        out = TensorDict({}, [])
        act = self.action_loss(work)
        out["loss_action"] = self.action_coeff * act["loss_action"]
        for k, v in act.items():
            if not k.startswith("loss_"):
                out[f"action_{k}"] = v
        if self.geometry_loss is not None:
            geo = self.geometry_loss(work)
            out["loss_geometry"] = self.geometry_coeff * geo["loss_geometry"]
            out["geometry_mse"] = geo["mse"]
        if self.image_loss is not None:
            img = self.image_loss(work)
            out["loss_image"] = self.image_coeff * img["loss_image"]
            out["image_mse"] = img["mse"]
        return out


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of every ``loss_*`` entry, the torchrl convention."""
    return sum(v for k, v in losses.items() if isinstance(k, str) and k.startswith("loss_"))
