"""Env transforms that turn a torchrl VLA env (``LiberoEnv``, ``ToyVLAEnv``) into StemVLA's schema.

Each piece works on its own on any env that writes the canonical VLA keys:

- :class:`DatasetStateTransform`: ``("observation","state")`` 9-D (pos, quat, gripper) -> the 8-D
  dataset convention (pos, axis-angle, gripper) through :func:`stemvla.robot_state.env_state_to_dataset_state`.
- :func:`frame_history`: ``("history","image")`` ``[T,3,H,W]`` uint8 from torchrl's ``CatFrames``
  (start padding repeats the first frame, as the dataset sampler does) plus ``("history","mask")``
  ``[T]`` bool from a ``StepCounter`` and :class:`HistoryMask` (True = real frame).
- :func:`feature_history`: ``("history","geometry")`` ``[T,P,C]``: a frozen per-frame encoder runs
  once per env step on the new frame only (:class:`ResetModuleTransform`), ``CatFrames`` stacks the
  last T outputs, so a step costs one encoder pass whatever T is.
- :class:`GripperAction`: binarises the gripper command to LIBERO's -1 open / +1 close.

Example:
    >>> from torchrl.envs import ToyVLAEnv, TransformedEnv, Compose
    >>> env = TransformedEnv(ToyVLAEnv(image_shape=(3, 8, 8)), Compose(*frame_history(4)))
    >>> td = env.reset()
    >>> td["history", "image"].shape, td["history", "mask"].tolist()
    (torch.Size([4, 3, 8, 8]), [False, False, False, True])
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Categorical, Composite, Unbounded
from torchrl.envs.transforms import (
    CatFrames,
    ModuleTransform,
    StepCounter,
    Transform,
    UnsqueezeTransform,
)

from stemvla import keys
from stemvla._checks import StemVLAInputError, check_value
from stemvla.robot_state import ENV_STATE_DIM, STATE_DIM, env_state_to_dataset_state

__all__ = [
    "DatasetStateTransform",
    "FeatureHistoryEncoder",
    "GripperAction",
    "HistoryMask",
    "ResetModuleTransform",
    "feature_history",
    "frame_history",
    "GRIPPER_OPEN",
    "GRIPPER_CLOSE",
]

GRIPPER_OPEN = -1.0  # LIBERO / robosuite gripper command: -1 opens
GRIPPER_CLOSE = 1.0  # +1 closes


class DatasetStateTransform(Transform):
    """``("observation","state")`` ``[...,9]`` (eef pos, quat xyzw, gripper qpos) -> ``[...,8]`` (axis-angle).

    The one conversion shared with the dataset loaders, so training and evaluation see the same
    state (the Seer/DreamVLA axis-angle vs Euler bug cannot happen).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("observation", "state"): torch.tensor([0., 0, 0, 0, 0, 0, 1, .04, .04])})
        >>> DatasetStateTransform()._call(td)["observation", "state"].shape
        torch.Size([8])
    """

    def __init__(self, key: NestedKey = keys.STATE) -> None:
        super().__init__(in_keys=[key], out_keys=[key])

    def _apply_transform(self, state: torch.Tensor) -> torch.Tensor:
        check_value(
            state, self.in_keys[0], trailing_shape=(ENV_STATE_DIM,), floating=True, module=type(self).__name__
        )
        return env_state_to_dataset_state(state)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        key = self.in_keys[0]
        spec = observation_spec[key]
        if spec.shape[-1] != ENV_STATE_DIM:
            raise StemVLAInputError(
                f"{type(self).__name__}: spec of {key!r} expected shape [..., {ENV_STATE_DIM}], got {list(spec.shape)}"
            )
        observation_spec[key] = Unbounded(
            shape=(*spec.shape[:-1], STATE_DIM), dtype=spec.dtype, device=spec.device
        )
        return observation_spec


class HistoryMask(Transform):
    """``("history","mask")`` ``[...,T]`` bool from the step count: slot ``i`` is real iff ``i >= T-1-count``.

    torchrl's online ``CatFrames`` writes no validity mask (``mask_key`` is offline only), so this
    derives it from ``StepCounter``'s ``step_count`` (0 after a reset): stateless, and right across
    partial resets and in batched envs because ``StepCounter`` already is. Place it after a
    ``StepCounter``; :func:`frame_history` does.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> HistoryMask(3)._call(TensorDict({"step_count": torch.tensor([1])}))["history", "mask"]
        tensor([False,  True,  True])
    """

    def __init__(
        self,
        history: int,
        *,
        step_count_key: NestedKey = keys.STEP_COUNT,
        out_key: NestedKey = keys.HISTORY_MASK,
    ) -> None:
        if history < 1:
            raise ValueError(f"HistoryMask: history must be >= 1, got {history}")
        super().__init__(in_keys=[step_count_key], out_keys=[out_key])
        self.history = int(history)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        count = next_tensordict.get(self.in_keys[0], default=None)
        if count is None:
            raise StemVLAInputError(
                f"{type(self).__name__}: missing input key {self.in_keys[0]!r}; put a StepCounter before it"
            )
        slots = torch.arange(self.history, device=count.device)
        mask = slots >= (self.history - 1 - count.to(torch.long))  # count [...,1] broadcasts to [...,T]
        next_tensordict.set(self.out_keys[0], mask)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        key = self.in_keys[0]
        if key not in observation_spec.keys(True, True):
            raise StemVLAInputError(
                f"{type(self).__name__}: the env has no {key!r} entry; put a StepCounter before HistoryMask"
            )
        count_spec = observation_spec[key]
        observation_spec[self.out_keys[0]] = Categorical(
            2,
            shape=(*count_spec.shape[:-1], self.history),
            dtype=torch.bool,
            device=count_spec.device,
        )
        return observation_spec


def frame_history(
    history: int,
    *,
    in_key: NestedKey = keys.IMAGE,
    out_key: NestedKey = keys.HISTORY_IMAGE,
    mask_key: NestedKey | None = keys.HISTORY_MASK,
    padding: str = "same",
    step_counter: bool = True,
) -> list[Transform]:
    """Transforms that stack the last ``history`` frames of ``in_key`` into ``out_key`` ``[...,T,C,H,W]``.

    ``padding="same"`` repeats the first frame of the episode in the slots before it, which is what
    the dataset window sampler (``stemvla.data.windows``) does; ``mask_key`` marks real frames.
    ``step_counter=False`` skips the ``StepCounter`` when the env already has one.

    Example:
        >>> [type(t).__name__ for t in frame_history(4)]
        ['StepCounter', 'UnsqueezeTransform', 'CatFrames', 'HistoryMask']
    """
    if history < 1:
        raise ValueError(f"frame_history: history must be >= 1, got {history}")
    out: list[Transform] = []
    if mask_key is not None and step_counter:
        out.append(StepCounter(step_count_key=keys.STEP_COUNT, update_done=False))
    out += [
        UnsqueezeTransform(-4, in_keys=[in_key], out_keys=[out_key]),
        CatFrames(N=history, dim=-4, in_keys=[out_key], out_keys=[out_key], padding=padding),
    ]
    if mask_key is not None:
        out.append(HistoryMask(history, out_key=mask_key))
    return out


class ResetModuleTransform(ModuleTransform):
    """torchrl's ``ModuleTransform`` that also runs on the reset tensordict.

    torchrl 0.15's ``ModuleTransform`` has no ``_reset``: its outputs are missing after ``env.reset()``
    and a following ``CatFrames`` fails (``'NoneType' object has no attribute 'size'``). This adds it.

    Example:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> t = ResetModuleTransform(module=TensorDictModule(torch.nn.Identity(), ["x"], ["y"]), no_grad=True)
        >>> t.in_keys, t.out_keys
        (['x'], ['y'])
    """

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)


class FeatureHistoryEncoder(ResetModuleTransform):
    """Runs a frozen per-frame encoder on the current frame; infers its output spec by probing.

    ``encoder``: a ``TensorDictModuleBase`` reading the current frame (e.g.
    ``VGGTFeatures(enc, in_key=keys.IMAGE, out_key=keys.HISTORY_GEOMETRY)``) or any callable /
    ``nn.Module`` mapping frames ``[...,3,H,W]`` to features ``[...,P,C]`` (e.g.
    ``VGGTFeaturesNet``), which is wrapped to read ``in_key`` and write ``out_key``. Frames are
    passed as the env gives them (uint8). The encoder is put in eval mode and run under no_grad.

    Example:
        >>> import torch
        >>> enc = FeatureHistoryEncoder(lambda x: x.float().flatten(-2).transpose(-1, -2))
        >>> enc.in_keys, enc.out_keys
        ([('observation', 'image')], [('history', 'geometry')])
    """

    def __init__(
        self,
        encoder: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
        *,
        in_key: NestedKey = keys.IMAGE,
        out_key: NestedKey = keys.HISTORY_GEOMETRY,
        device: torch.device | str | None = None,
    ) -> None:
        if isinstance(encoder, TensorDictModuleBase):
            module = encoder
            if keys.HISTORY_IMAGE in [_tuple(k) for k in module.in_keys]:
                raise StemVLAInputError(
                    f"FeatureHistoryEncoder: the encoder reads {keys.HISTORY_IMAGE!r} (all T frames each step); "
                    f"give it the current frame {keys.IMAGE!r} instead, e.g. "
                    "VGGTFeatures(enc, in_key=keys.IMAGE), or pass the bare VGGTFeaturesNet"
                )
        elif callable(encoder):
            module = TensorDictModule(encoder, in_keys=[in_key], out_keys=[out_key])
        else:
            raise TypeError(f"FeatureHistoryEncoder: encoder must be callable, got {type(encoder).__name__}")
        if len(module.out_keys) != 1:
            raise ValueError(f"FeatureHistoryEncoder: the encoder must write one key, got {module.out_keys}")
        if isinstance(module, torch.nn.Module):
            module.eval()
        super().__init__(module=module, no_grad=True, device=device)
        self._probed: dict[tuple, tuple[torch.Size, torch.dtype]] = {}

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_key, out_key = self.in_keys[0], self.out_keys[0]
        if in_key not in observation_spec.keys(True, True):
            raise StemVLAInputError(f"FeatureHistoryEncoder: the env has no {in_key!r} entry to encode")
        frame_spec = observation_spec[in_key]
        cache_key = (tuple(frame_spec.shape), frame_spec.dtype)
        if cache_key not in self._probed:  # torchrl recomputes specs (e.g. after the first reset)
            # one probe pass on a zero frame gives the feature shape and dtype
            probe = TensorDict({in_key: frame_spec.zero()}, batch_size=frame_spec.shape[:-3])
            feats = self._call(probe).get(out_key)
            if feats.ndim < frame_spec.ndim - 3 + 1:
                raise StemVLAInputError(
                    f"FeatureHistoryEncoder: encoder output {out_key!r} has shape {list(feats.shape)}; "
                    "expected per-frame features [..., P, C]"
                )
            self._probed[cache_key] = (feats.shape, feats.dtype)
        shape, dtype = self._probed[cache_key]
        observation_spec[out_key] = Unbounded(shape=shape, dtype=dtype, device=frame_spec.device)
        return observation_spec


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def feature_history(
    encoder: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
    history: int,
    *,
    in_key: NestedKey = keys.IMAGE,
    out_key: NestedKey = keys.HISTORY_GEOMETRY,
    feature_ndim: int = 2,
    padding: str = "same",
    device: torch.device | str | None = None,
) -> list[Transform]:
    """Transforms writing ``out_key`` ``[..., T, *feature]``: encode the new frame, stack the last T.

    ``feature_ndim`` is the number of per-frame feature dims (2 for ``[P, C]``). One encoder pass per
    env step (and one per reset); start padding repeats the first frame's features like
    :func:`frame_history`, and ``("history","mask")`` from :func:`frame_history` applies to both.

    Example:
        >>> [type(t).__name__ for t in feature_history(lambda x: x.float()[..., 0, :, :], 4)]
        ['FeatureHistoryEncoder', 'UnsqueezeTransform', 'CatFrames']
    """
    if history < 1:
        raise ValueError(f"feature_history: history must be >= 1, got {history}")
    enc = FeatureHistoryEncoder(encoder, in_key=in_key, out_key=out_key, device=device)
    frame_key = enc.out_keys[0]
    dim = -(feature_ndim + 1)
    return [
        enc,
        UnsqueezeTransform(dim, in_keys=[frame_key], out_keys=[out_key]),
        CatFrames(N=history, dim=dim, in_keys=[out_key], out_keys=[out_key], padding=padding),
    ]


class GripperAction(Transform):
    """Inverse transform: snap the gripper command (last action dim) to -1 (open) / +1 (close).

    LIBERO's demonstrations use exactly -1 / +1; a diffusion or flow head emits a continuous value,
    which is thresholded at ``threshold`` (> threshold closes), as the OpenVLA-style evaluations do.
    The action spec is unchanged.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.tensor([0.1, 0, 0, 0, 0, 0, 0.3])})
        >>> GripperAction()._inv_call(td)["action"][-1].item()
        1.0
    """

    def __init__(self, *, action_key: NestedKey = keys.ACTION, threshold: float = 0.0) -> None:
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.threshold = float(threshold)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        grip = action[..., -1:]
        snapped = torch.where(
            grip > self.threshold, torch.full_like(grip, GRIPPER_CLOSE), torch.full_like(grip, GRIPPER_OPEN)
        )
        return torch.cat([action[..., :-1], snapped], dim=-1)
