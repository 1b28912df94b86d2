"""History encoder: a frozen per-frame feature encoder (VGGT) followed by a :class:`VideoFormerNet`.

It reads either raw history frames ``HISTORY_IMAGE [..., T, 3, H, W]`` (uint8, or float in
``[0, 1]``) and runs the frozen feature encoder on each frame, or cached features
``HISTORY_GEOMETRY [..., T, P, Cg]`` and skips that pass (the cache wins when both are present),
plus the optional ``HISTORY_MASK [..., T]`` (True = real frame). It writes
``TOKENS_HISTORY [..., T*q, D]``.

The feature encoder is any ``nn.Module`` mapping frames ``[N, 3, H, W]`` to ``[N, P, Cg]`` with
attributes ``out_dim`` (``Cg``) and ``num_tokens`` (``P``), e.g.
:class:`stemvla.modules.vggt.VGGTFeaturesNet`. With ``feature_encoder=None`` the block is
cache-only. The feature encoder is frozen by default: ``requires_grad=False``, kept in eval mode by
``train()`` and run under ``torch.no_grad()``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> from stemvla.modules.history_encoder import HistoryEncoder
    >>> from stemvla.modules.video_former import VideoFormerConfig
    >>> cfg = VideoFormerConfig(in_dim=6, dim=8, depth=1, heads=2, dim_head=4, latents_per_frame=2, max_frames=4)
    >>> enc = HistoryEncoder(cfg)  # cache-only
    >>> td = TensorDict({keys.HISTORY_GEOMETRY: torch.randn(2, 4, 5, 6)}, [2])
    >>> enc(td)[keys.TOKENS_HISTORY].shape
    torch.Size([2, 8, 8])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from stemvla import keys
from stemvla._checks import NestedKey, StemVLAInputError, check_tensor, check_value
from stemvla.modules.video_former import VideoFormerConfig, VideoFormerNet, read_history_mask

_FRAME_DTYPES = (torch.uint8, torch.float32, torch.float16, torch.bfloat16)


class HistoryEncoderNet(nn.Module):
    """Tensor-level history encoder: frames ``[..., T, 3, H, W]`` or features ``[..., T, P, Cg]`` -> tokens.

    Example:
        >>> net = HistoryEncoderNet(VideoFormerConfig(in_dim=6, dim=8, depth=1, heads=2, dim_head=4,
        ...                                           latents_per_frame=2, max_frames=4))
        >>> net(features=torch.randn(3, 5, 6)).shape
        torch.Size([6, 8])
    """

    def __init__(
        self,
        video_former: VideoFormerNet | VideoFormerConfig | None = None,
        feature_encoder: nn.Module | None = None,
        *,
        freeze_feature_encoder: bool = True,
        frames_per_chunk: int | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(video_former, VideoFormerNet):
            video_former = VideoFormerNet(video_former)
        self.video_former = video_former
        self.feature_encoder = feature_encoder
        self.freeze_feature_encoder = freeze_feature_encoder
        self.frames_per_chunk = frames_per_chunk
        if feature_encoder is not None:
            out_dim = getattr(feature_encoder, "out_dim", None)
            if out_dim is not None and out_dim != video_former.config.in_dim:
                raise ValueError(
                    f"HistoryEncoderNet: feature_encoder.out_dim={out_dim} does not match "
                    f"VideoFormer in_dim={video_former.config.in_dim}"
                )
            if freeze_feature_encoder:
                feature_encoder.requires_grad_(False)
                feature_encoder.eval()

    def train(self, mode: bool = True) -> HistoryEncoderNet:
        super().train(mode)
        if self.feature_encoder is not None and self.freeze_feature_encoder:
            self.feature_encoder.eval()
        return self

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Per-frame features: ``[..., 3, H, W]`` -> ``[..., P, Cg]`` (what ``HISTORY_GEOMETRY`` caches)."""
        if self.feature_encoder is None:
            raise StemVLAInputError(
                "HistoryEncoderNet: no feature_encoder (cache-only mode); pass cached features "
                f"under {keys.HISTORY_GEOMETRY!r} instead of raw frames"
            )
        lead = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:])
        chunk = self.frames_per_chunk or max(flat.shape[0], 1)
        with torch.set_grad_enabled(not self.freeze_feature_encoder and torch.is_grad_enabled()):
            feats = torch.cat([self.feature_encoder(part) for part in flat.split(chunk)], dim=0)
        return feats.reshape(*lead, *feats.shape[-2:])

    def forward(
        self,
        frames: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``features`` if given, else ``encode_frames(frames)``; then the VideoFormer -> ``[..., T*q, D]``."""
        if features is None:
            if frames is None:
                raise StemVLAInputError("HistoryEncoderNet: pass frames or features")
            features = self.encode_frames(frames)
        return self.video_former(features, mask)


class HistoryEncoder(TensorDictModuleBase):
    """TensorDict history encoder: ``HISTORY_GEOMETRY`` or ``HISTORY_IMAGE`` (+ ``HISTORY_MASK``) -> ``TOKENS_HISTORY``.

    Args:
        video_former: a :class:`VideoFormerNet` or its config.
        feature_encoder: frozen per-frame encoder (e.g. ``VGGTFeaturesNet``); ``None`` = cache-only.

    Keyword Args:
        freeze_feature_encoder: freeze it (default ``True``).
        frames_per_chunk: frames per feature-encoder call (bounds memory); ``None`` = all at once.
        image_key, geometry_key, mask_key, out_key: tensordict keys.

    Example:
        >>> from tensordict import TensorDict
        >>> class MeanPatches(nn.Module):  # stand-in feature encoder: 4 patches of 6 channels
        ...     out_dim, num_tokens = 6, 4
        ...     def forward(self, x):
        ...         x = x.float().view(x.shape[0], 3, 2, x.shape[-2] // 2, 2, x.shape[-1] // 2).mean((3, 5))
        ...         return torch.cat([x, x], 1).flatten(2).transpose(1, 2)
        >>> cfg = VideoFormerConfig(in_dim=6, dim=8, depth=1, heads=2, dim_head=4, latents_per_frame=2, max_frames=4)
        >>> enc = HistoryEncoder(cfg, MeanPatches())
        >>> td = TensorDict({keys.HISTORY_IMAGE: torch.zeros(2, 4, 3, 8, 8, dtype=torch.uint8)}, [2])
        >>> enc(td)[keys.TOKENS_HISTORY].shape
        torch.Size([2, 8, 8])
    """

    def __init__(
        self,
        video_former: VideoFormerNet | VideoFormerConfig | None = None,
        feature_encoder: nn.Module | None = None,
        *,
        freeze_feature_encoder: bool = True,
        frames_per_chunk: int | None = None,
        image_key: NestedKey = keys.HISTORY_IMAGE,
        geometry_key: NestedKey = keys.HISTORY_GEOMETRY,
        mask_key: NestedKey = keys.HISTORY_MASK,
        out_key: NestedKey = keys.TOKENS_HISTORY,
    ) -> None:
        super().__init__()
        self.net = HistoryEncoderNet(
            video_former,
            feature_encoder,
            freeze_feature_encoder=freeze_feature_encoder,
            frames_per_chunk=frames_per_chunk,
        )
        self.image_key = image_key
        self.geometry_key = geometry_key
        self.mask_key = mask_key
        in_keys = [geometry_key, mask_key]
        if feature_encoder is not None:
            in_keys.insert(0, image_key)
        self.in_keys = in_keys
        self.out_keys = [out_key]

    @property
    def config(self) -> VideoFormerConfig:
        return self.net.video_former.config

    @property
    def feature_encoder(self) -> nn.Module | None:
        return self.net.feature_encoder

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        present = tensordict.keys(include_nested=True)
        cg = self.config.in_dim
        if self.geometry_key in present or self.net.feature_encoder is None:
            if self.geometry_key not in present:
                raise StemVLAInputError(
                    f"{name}: missing input key {self.geometry_key!r} (cached features [..., T, P, {cg}]); "
                    f"this encoder has no feature_encoder, so raw frames {self.image_key!r} cannot be used"
                )
            features = check_tensor(
                tensordict, self.geometry_key, trailing_shape=(None, None, cg), floating=True, module=name
            )
        else:
            frames = check_tensor(
                tensordict,
                self.image_key,
                trailing_shape=(None, 3, None, None),
                dtype=_FRAME_DTYPES,
                module=name,
            )
            features = self.net.encode_frames(frames)
            check_value(
                features, f"features of {self.image_key!r}", trailing_shape=(None, None, cg), module=name
            )
        mask = read_history_mask(tensordict, self.mask_key, features.shape[:-2], module=name)
        tensordict.set(self.out_keys[0], self.net(features=features, mask=mask))
        return tensordict
