"""Per-frame VGGT features: :class:`VGGTFeaturesNet` (tensors) and :class:`VGGTFeatures` (its
TensorDict wrapper, ``("history","image")`` -> ``("history","geometry")``).

Each frame is its own one-frame scene, so features can be computed once and cached per frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from stemvla import keys
from stemvla._checks import NestedKey, StemVLAInputError, check_tensor, check_value
from stemvla.modules.vggt.aggregator import VGGTAggregator

_FRAME_DTYPES = (torch.uint8, torch.float32, torch.float16, torch.bfloat16, torch.float64)
_REDUCE_MODES = ("concat", "mean", "last")


class VGGTFeaturesNet(nn.Module):
    """Per-frame VGGT patch features: ``frames [..., 3, H, W]`` -> ``[..., num_tokens, out_dim]``.

    Each frame is its own one-frame scene (S = 1), so features are cacheable per frame. Frames are
    uint8 (0-255) or float in [0, 1], resized (bilinear, antialias) to ``image_size``; the special
    tokens are dropped; the requested layers are combined by ``reduce`` (``"concat"`` on channels,
    ``"mean"``, or ``"last"``); ``pool`` average-pools the patch grid by an integer factor.

    Example:
        >>> import torch
        >>> from stemvla.modules.vggt import VGGTAggregatorConfig
        >>> enc = VGGTFeaturesNet(VGGTAggregator(VGGTAggregatorConfig.tiny()), image_size=56, pool=2)
        >>> enc(torch.zeros(4, 3, 128, 128, dtype=torch.uint8)).shape
        torch.Size([4, 4, 64])
    """

    def __init__(
        self,
        aggregator: VGGTAggregator,
        *,
        image_size: int | tuple[int, int] = 224,
        layers: Sequence[int] | int | None = None,
        reduce: str = "concat",
        pool: int = 1,
        autocast_dtype: torch.dtype | None = None,
        chunk_size: int | None = None,
    ) -> None:
        super().__init__()
        if reduce not in _REDUCE_MODES:
            raise ValueError(f"VGGTFeaturesNet: reduce must be one of {_REDUCE_MODES}, got {reduce!r}")
        self.aggregator = aggregator
        self.image_size = _pair(image_size)
        self.layers = aggregator.resolve_layers(layers)
        self.reduce = reduce
        self.pool = int(pool)
        self.autocast_dtype = autocast_dtype
        self.chunk_size = chunk_size
        self._check_geometry()

    def _check_geometry(self) -> None:
        p = self.aggregator.config.patch_size
        if any(s % p or s <= 0 for s in self.image_size):
            raise ValueError(f"VGGTFeaturesNet: image_size {self.image_size} must be multiples of {p}")
        if self.pool < 1 or any((s // p) % self.pool for s in self.image_size):
            raise ValueError(
                f"VGGTFeaturesNet: pool {self.pool} must divide the patch grid "
                f"{tuple(s // p for s in self.image_size)}"
            )

    @property
    def grid_size(self) -> tuple[int, int]:
        """Patch grid after pooling."""
        p = self.aggregator.config.patch_size
        return self.image_size[0] // p // self.pool, self.image_size[1] // p // self.pool

    @property
    def num_tokens(self) -> int:
        return self.grid_size[0] * self.grid_size[1]

    @property
    def out_dim(self) -> int:
        per_layer = self.aggregator.out_dim
        return per_layer * len(self.layers) if self.reduce == "concat" else per_layer

    def train(self, mode: bool = True) -> VGGTFeaturesNet:
        """Stays in eval mode while the aggregator is frozen."""
        return super().train(mode and not self.aggregator.frozen)

    def describe(self) -> dict[str, Any]:
        """JSON-able settings that determine the features (for feature-cache keys; add a weights id)."""
        return {
            "aggregator": asdict(self.aggregator.config),
            "image_size": list(self.image_size),
            "layers": list(self.layers),
            "reduce": self.reduce,
            "pool": self.pool,
            "autocast_dtype": None if self.autocast_dtype is None else str(self.autocast_dtype),
        }

    @property
    def _run_layers(self) -> tuple[int, ...]:
        return self.layers[-1:] if self.reduce == "last" else self.layers

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        check_frames(frames, "frames", module=type(self).__name__)
        lead = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:])
        if flat.shape[0] == 0:
            return torch.zeros(*lead, self.num_tokens, self.out_dim, device=frames.device)
        chunk = self.chunk_size or flat.shape[0]
        feats = torch.cat([self._encode(part) for part in flat.split(chunk)], dim=0)
        return feats.reshape(*lead, self.num_tokens, self.out_dim).to(frames.device)

    def _prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 or [0, 1] float ``[N, 3, H, W]`` -> float32 in [0, 1] at ``image_size``."""
        device = self.aggregator.camera_token.device
        x = frames.to(device)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        if tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
        return x

    def _encode(self, frames: torch.Tensor) -> torch.Tensor:
        images = self._prepare(frames)[:, None]
        outs, start = self.aggregator(images, self._run_layers, autocast_dtype=self.autocast_dtype)
        feats = [self._pool(outs[i][:, 0, start:]) for i in self._run_layers]
        if self.reduce == "concat":
            return torch.cat(feats, dim=-1)
        if self.reduce == "mean":
            return torch.stack(feats, dim=0).mean(dim=0)
        return feats[-1]

    def _pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """Average-pool patch tokens ``[N, h*w, D]`` on their grid by ``pool``."""
        if self.pool == 1:
            return tokens
        p = self.aggregator.config.patch_size
        h, w = self.image_size[0] // p, self.image_size[1] // p
        grid = tokens.transpose(1, 2).reshape(tokens.shape[0], -1, h, w)
        grid = F.avg_pool2d(grid, kernel_size=self.pool)
        return grid.flatten(2).transpose(1, 2)


def _pair(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    h, w = size
    return int(h), int(w)


def check_frames(frames: torch.Tensor, key: NestedKey, *, module: str) -> torch.Tensor:
    """Frames must be ``[..., 3, H, W]``, uint8 or float in [0, 1], finite."""
    check_value(frames, key, trailing_shape=(3, None, None), dtype=_FRAME_DTYPES, module=module)
    if frames.is_floating_point() and frames.numel() and (frames.min() < 0 or frames.max() > 1):
        raise StemVLAInputError(
            f"{module}: input {key!r} is float with values in [{float(frames.min()):.3g}, "
            f"{float(frames.max()):.3g}]; expected [0, 1] (pass uint8 for 0-255 images)"
        )
    return frames


class VGGTFeatures(TensorDictModuleBase):
    """TensorDict wrapper of :class:`VGGTFeaturesNet`: ``in_key`` frames -> ``out_key`` features.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from stemvla import keys
        >>> from stemvla.modules.vggt import VGGTAggregatorConfig
        >>> enc = VGGTFeaturesNet(VGGTAggregator(VGGTAggregatorConfig.tiny()), image_size=28)
        >>> td = TensorDict({keys.HISTORY_IMAGE: torch.zeros(2, 3, 3, 64, 64, dtype=torch.uint8)}, [2])
        >>> VGGTFeatures(enc)(td)[keys.HISTORY_GEOMETRY].shape
        torch.Size([2, 3, 4, 64])
    """

    def __init__(
        self,
        encoder: VGGTFeaturesNet,
        in_key: NestedKey = keys.HISTORY_IMAGE,
        out_key: NestedKey = keys.HISTORY_GEOMETRY,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.in_keys = [in_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        key = self.in_keys[0]
        frames = check_tensor(
            tensordict, key, trailing_shape=(3, None, None), dtype=_FRAME_DTYPES, module=name
        )
        check_frames(frames, key, module=name)
        tensordict.set(self.out_keys[0], self.encoder(frames))
        return tensordict
