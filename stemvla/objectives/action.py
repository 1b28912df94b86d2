"""Behaviour-cloning losses of the action heads: epsilon MSE (DiT) and velocity MSE (flow matching).

Both return one loss entry, ``"loss_action"``, so a combined loss treats either actor alike (torchrl
sums every ``loss_*`` entry; there is no alias). The condition ``("latent","action")`` is read from the
input tensordict and is **not** detached: the gradient reaches the backbone that wrote it.

Padding: ``action_is_pad [..., n]`` (True = step past the episode end) is excluded from the mean.
Padded targets are also replaced by the last valid action of the chunk before noising, because
the transformer attends across the chunk: without it the padded values would still leak into the
valid steps' predictions. Masks that torchrl reads itself (``("collector","mask")``) apply too.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla.modules.actors import DiTActor
    >>> from stemvla.objectives.action import DiffusionActionLoss
    >>> actor = DiTActor(cond_dim=16, chunk_len=4, num_cond_tokens=3, hidden_dim=32, depth=1)
    >>> loss = DiffusionActionLoss(actor)
    >>> td = TensorDict({("latent", "action"): torch.randn(2, 3, 16),
    ...                  ("vla_action", "chunk"): torch.rand(2, 4, 7) * 2 - 1,
    ...                  "action_is_pad": torch.tensor([[False] * 4, [False, False, True, True]])}, [2])
    >>> out = loss(td)
    >>> list(out.keys()), out["loss_action"].shape
    (['loss_action'], torch.Size([]))
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from stemvla import keys as K
from stemvla._checks import StemVLAInputError, check_tensor
from stemvla.modules.actors import ChunkActor, DiTActor, FlowMatchingActor

__all__ = ["DiffusionActionLoss", "FlowMatchingActionLoss", "default_action_loss", "hold_last_valid"]


def hold_last_valid(chunk: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """Replace padded steps of ``chunk [..., n, A]`` (``pad [..., n]`` True) by the last valid step.

    Steps with no valid step before them (a fully padded chunk) become zeros.

    Example:
        >>> c = torch.arange(4.0).view(1, 4, 1)
        >>> hold_last_valid(c, torch.tensor([[False, True, False, True]])).flatten().tolist()
        [0.0, 0.0, 2.0, 2.0]
    """
    n = chunk.shape[-2]
    pos = torch.arange(n, device=chunk.device).expand(pad.shape)
    last = torch.where(pad, torch.full_like(pos, -1), pos).cummax(dim=-1).values
    held = chunk.gather(-2, last.clamp_min(0)[..., None].expand(chunk.shape))
    return torch.where((last < 0)[..., None], torch.zeros_like(chunk), held)


FLOW_TIME_SAMPLING = ("uniform", "beta")  # FlowMatchingActionLoss(time_sampling=...)


class _ChunkActionLoss(LossModule):
    """Shared key handling, checks, padding and reduction; subclasses give the elementwise error."""

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the action losses.

        Attributes:
            action: target chunk ``[..., n, A]`` (normalized). Defaults to ``("vla_action","chunk")``.
            condition: action latents ``[..., q, D]``. Defaults to ``("latent","action")`` (or the
                actor's condition key, if it was changed).
            pad_mask: bool ``[..., n]``, True = padded; an absent entry means no padding
                (``set_keys(pad_mask=None)`` resets to the default, as in torchrl). Defaults to
                ``"action_is_pad"``.
        """

        action: NestedKey = K.ACTION_CHUNK
        condition: NestedKey = K.LATENT_ACTION
        pad_mask: NestedKey | None = K.ACTION_IS_PAD

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_action"]
    _actor_type: type = ChunkActor

    actor_network: ChunkActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self, actor_network: ChunkActor, *, repeated_diffusion_steps: int = 1, reduction: str = "mean"
    ) -> None:
        if not isinstance(actor_network, self._actor_type):
            raise TypeError(
                f"{type(self).__name__} needs a {self._actor_type.__name__}, got {type(actor_network).__name__}"
            )
        if repeated_diffusion_steps < 1:
            raise ValueError(f"repeated_diffusion_steps must be >= 1, got {repeated_diffusion_steps}")
        super().__init__()
        self.reduction = reduction
        self.repeated_diffusion_steps = int(repeated_diffusion_steps)
        self.convert_to_functional(actor_network, "actor_network")
        if actor_network.keys.condition != self.default_keys.condition:
            self.tensor_keys.condition = actor_network.keys.condition

    def _forward_value_estimator_keys(self, **kwargs: object) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [self.tensor_keys.action, self.tensor_keys.condition]
        if self.tensor_keys.pad_mask is not None:
            keys.append(self.tensor_keys.pad_mask)
        return keys

    @in_keys.setter
    def in_keys(self, value: list[NestedKey]) -> None:  # LossModule assigns it; keys stay derived
        pass

    def _elementwise(
        self, x0: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        """Squared error ``[R, *B, n, A]`` for ``R = repeated_diffusion_steps`` noise draws."""
        raise NotImplementedError

    @staticmethod
    def _draw(
        fn: Callable[..., torch.Tensor],
        shape: tuple[int, ...],
        generator: torch.Generator | None,
        device: torch.device,
        **kw: object,
    ) -> torch.Tensor:
        """``fn(size=shape, ...)`` on ``generator``'s device (then moved), or on ``device``."""
        if generator is None:
            return fn(size=shape, device=device, **kw)
        return fn(size=shape, generator=generator, device=generator.device, **kw).to(device)

    def forward(
        self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        """Same as :meth:`compute`."""
        return self.compute(tensordict, generator=generator)

    def compute(
        self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        """Loss on a tensordict holding the target chunk and the condition (e.g. written upstream by
        the backbone in the same tensordict; gradients flow into it). ``generator`` fixes ``t`` and
        the noise. Returns ``TensorDict({"loss_action": scalar})`` (per-element with
        ``reduction="none"``).
        """
        name = type(self).__name__
        actor = self.actor_network
        n, a = actor.chunk_len, actor.action_dim
        x0 = check_tensor(
            tensordict, self.tensor_keys.action, trailing_shape=(n, a), floating=True, module=name
        )
        cond = check_tensor(
            tensordict,
            self.tensor_keys.condition,
            trailing_shape=(actor.num_cond_tokens, actor.cond_dim),
            floating=True,
            module=name,
        )
        lead = x0.shape[:-2]
        if cond.shape[:-2] != lead:
            raise StemVLAInputError(
                f"{name}: input {self.tensor_keys.condition!r} has batch dims {list(cond.shape[:-2])}, expected "
                f"those of {self.tensor_keys.action!r}: {list(lead)}"
            )
        pad = None
        if self.tensor_keys.pad_mask is not None and self.tensor_keys.pad_mask in tensordict.keys(True, True):
            pad = check_tensor(
                tensordict, self.tensor_keys.pad_mask, trailing_shape=(n,), dtype=torch.bool, module=name
            )
            if pad.shape[:-1] != lead:
                raise StemVLAInputError(
                    f"{name}: input {self.tensor_keys.pad_mask!r} expected shape {[*lead, n]}, got {list(pad.shape)}"
                )
            x0 = hold_last_valid(x0, pad)
        dtype = x0.dtype if x0.dtype in (torch.float32, torch.float64) else torch.float32
        with self.actor_network_params.to_module(self.actor_network):
            err = self._elementwise(x0.to(dtype), cond, generator).mean(0)
        loss = self._reduce_loss(err, tensordict, mask=None if pad is None else ~pad)
        return TensorDict({"loss_action": loss}, batch_size=[])


class DiffusionActionLoss(_ChunkActionLoss):
    """Epsilon-prediction MSE for :class:`~stemvla.modules.actors.DiTActor` (DiT / DreamVLA).

    ``t ~ U{0..T-1}``, ``eps ~ N(0, I)``, ``x_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps``, loss
    ``mean ||net(x_t, t, cond) - eps||^2`` over valid (unpadded) elements.

    Args:
        actor_network: the :class:`DiTActor`; its parameters are the loss's parameters.

    Keyword Args:
        repeated_diffusion_steps: noise draws per sample (DreamVLA: 8), averaged. Default 1.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from stemvla.modules.actors import DiTActor
        >>> loss = DiffusionActionLoss(DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1),
        ...                            repeated_diffusion_steps=4)
        >>> loss.set_keys(action="target")
        >>> td = TensorDict({"target": torch.zeros(3, 2, 7), ("latent", "action"): torch.randn(3, 1, 8)}, [3])
        >>> loss(td, generator=torch.Generator().manual_seed(0))["loss_action"] > 0
        tensor(True)
    """

    _actor_type = DiTActor
    actor_network: DiTActor

    def _elementwise(
        self, x0: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        actor = self.actor_network
        r = self.repeated_diffusion_steps
        lead = x0.shape[:-2]
        t = self._draw(torch.randint, (r, *lead), generator, x0.device, low=0, high=actor.num_train_steps)
        noise = self._draw(torch.randn, (r, *x0.shape), generator, x0.device, dtype=x0.dtype)
        x_t = actor.add_noise(x0.expand(r, *x0.shape), noise, t)
        eps = actor.net(x_t, t.to(x0.dtype), cond.expand(r, *cond.shape))
        return (eps - noise) ** 2


class FlowMatchingActionLoss(_ChunkActionLoss):
    """Conditional flow-matching MSE for :class:`~stemvla.modules.actors.FlowMatchingActor`.

    ``t ~ p(t)``, ``noise ~ N(0, I)``, ``x_t = (1 - t) a + t noise``, loss
    ``mean ||v(x_t, t, cond) - (noise - a)||^2`` over valid elements. Arguments as
    :class:`DiffusionActionLoss`, plus:

    Keyword Args:
        time_sampling: ``p(t)``. ``"uniform"`` (default): ``U[0, 1)``. ``"beta"``: openpi's pi0
            choice, ``0.001 + 0.999 * Beta(time_beta_alpha, 1)``, which puts more training on the
            noisy end (``t = 1`` is pure noise here as in pi0; density ``~ t^(alpha - 1)``).
        time_beta_alpha: the Beta's first parameter (pi0: 1.5; mean ``alpha / (alpha + 1)``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from stemvla.modules.actors import FlowMatchingActor
        >>> loss = FlowMatchingActionLoss(FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1))
        >>> td = TensorDict({("vla_action", "chunk"): torch.zeros(2, 2, 7),
        ...                  ("latent", "action"): torch.randn(2, 1, 8)}, [2])
        >>> loss(td)["loss_action"].shape
        torch.Size([])
    """

    _actor_type = FlowMatchingActor
    actor_network: FlowMatchingActor

    def __init__(
        self,
        actor_network: FlowMatchingActor,
        *,
        repeated_diffusion_steps: int = 1,
        reduction: str = "mean",
        time_sampling: str = "uniform",
        time_beta_alpha: float = 1.5,
    ) -> None:
        if time_sampling not in FLOW_TIME_SAMPLING:
            raise ValueError(f"time_sampling must be one of {FLOW_TIME_SAMPLING}, got {time_sampling!r}")
        if not time_beta_alpha > 0:
            raise ValueError(f"time_beta_alpha must be > 0, got {time_beta_alpha}")
        super().__init__(
            actor_network, repeated_diffusion_steps=repeated_diffusion_steps, reduction=reduction
        )
        self.time_sampling = time_sampling
        self.time_beta_alpha = float(time_beta_alpha)

    def sample_time(
        self,
        shape: tuple[int, ...],
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Training flow times of ``shape`` from ``time_sampling``.

        Example:
            >>> from stemvla.modules.actors import FlowMatchingActor
            >>> loss = FlowMatchingActionLoss(FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1),
            ...                               time_sampling="beta")
            >>> t = loss.sample_time((100_000,), torch.Generator().manual_seed(0))
            >>> round(float(t.mean()), 2), bool(t.min() >= 0.001)
            (0.6, True)
        """
        u = self._draw(torch.rand, shape, generator, torch.device(device), dtype=dtype)
        if self.time_sampling == "uniform":
            return u
        # Beta(alpha, 1) by its inverse CDF (u ** (1 / alpha)): unlike torch.distributions.Beta it
        # draws from the given generator, so a seeded loss stays reproducible
        return 0.001 + 0.999 * u.pow(1.0 / self.time_beta_alpha)

    def _elementwise(
        self, x0: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        actor = self.actor_network
        r = self.repeated_diffusion_steps
        lead = x0.shape[:-2]
        t = self.sample_time((r, *lead), generator, x0.device, x0.dtype)
        noise = self._draw(torch.randn, (r, *x0.shape), generator, x0.device, dtype=x0.dtype)
        x_t = actor.interpolate(x0.expand(r, *x0.shape), noise, t)
        v = actor.velocity(x_t, t, cond.expand(r, *cond.shape))
        return (v - (noise - x0)) ** 2


def default_action_loss(actor: TensorDictModuleBase, **kwargs: Any) -> LossModule:
    """The behaviour-cloning loss of an actor: diffusion for a DiT, flow matching for a flow actor,
    ``actor.make_loss(**kwargs)`` for any other actor that has one.

    ``kwargs`` go to the loss (``repeated_diffusion_steps=8``, the flow loss's ``time_sampling``).

    Example:
        >>> from stemvla.modules.actors import FlowMatchingActor
        >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
        >>> default_action_loss(actor, time_sampling="beta").time_sampling
        'beta'
    """
    if isinstance(actor, DiTActor):
        return DiffusionActionLoss(actor, **kwargs)
    if isinstance(actor, FlowMatchingActor):
        return FlowMatchingActionLoss(actor, **kwargs)
    if hasattr(actor, "make_loss"):
        return actor.make_loss(**kwargs)
    raise TypeError(f"no default loss for actor {type(actor).__name__}; pass action_loss= to StemVLALoss")
