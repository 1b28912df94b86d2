"""VideoFormer (VPP ``Video_Former_3D`` style): per-frame perceiver latents + temporal attention.

Input: per-frame features ``[..., T, P, Cg]`` (e.g. VGGT tokens) and an optional bool mask
``[..., T]`` (True = real frame, False = padding). Steps:

1. an input MLP ``Cg -> 2D -> D`` plus a learned time position embedding per frame index;
2. learned latents, distinct per frame index, ``(max_frames, q, D)``;
3. ``depth`` layers of
   (a) per-frame perceiver cross-attention: frame t's latents attend to ``[frame t tokens; latents]``,
   (b) temporal self-attention across the T frames for each latent index,
   (c) a feed-forward block,
   all pre-norm residual updates (VPP's temporal attention has no norm; we add one for stability);
4. a final LayerNorm -> ``[..., T*q, D]`` (frame-major: frame 0's q tokens first).

Masking: a padded frame's own tokens are hidden from its latents, and padded frames are hidden as
temporal keys (each latent still sees itself, so an all-padded sample is well defined). Hence the
content of padded frames never changes any output.

Example:
    >>> import torch
    >>> from stemvla.modules.video_former import VideoFormerNet, VideoFormerConfig
    >>> vf = VideoFormerNet(VideoFormerConfig(in_dim=12, dim=16, depth=1, heads=2, dim_head=8,
    ...                                    latents_per_frame=3, max_frames=4))
    >>> vf(torch.randn(2, 4, 5, 12)).shape
    torch.Size([2, 12, 16])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from stemvla import keys
from stemvla._checks import NestedKey, StemVLAInputError, check_tensor, check_value
from stemvla.modules.attention import attention
from stemvla.modules.resampler import PerceiverAttention, feed_forward


@dataclass
class VideoFormerConfig:
    """Sizes of a :class:`VideoFormerNet`.

    Attributes:
        in_dim: per-token feature width ``Cg`` of the input.
        dim: output token width ``D``.
        depth: number of (spatial, temporal, feed-forward) layers.
        heads: attention heads of both the spatial and the temporal attention.
        dim_head: width of one attention head (both attentions).
        latents_per_frame: ``q``, output tokens per frame.
        max_frames: largest ``T`` (size of the time embedding and of the latent table).
        ff_mult: feed-forward hidden width as a multiple of ``dim``.
    """

    in_dim: int = 2048
    dim: int = 384
    depth: int = 6
    heads: int = 8
    dim_head: int = 64
    latents_per_frame: int = 14
    max_frames: int = 16
    ff_mult: int = 4


class TemporalAttention(nn.Module):
    """Pre-norm multi-head self-attention over ``[B, T, dim]`` with a bool key mask ``[B, T]``.

    Each position always attends to itself, so rows with every key masked stay finite.

    Example:
        >>> TemporalAttention(16, heads=2, dim_head=8)(torch.randn(3, 5, 16)).shape
        torch.Size([3, 5, 16])
    """

    def __init__(self, dim: int, heads: int = 8, dim_head: int = 64) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.dim_head = dim_head
        self.norm = nn.LayerNorm(dim)
        self.to_qkv = nn.Linear(dim, 3 * inner, bias=True)
        self.to_out = nn.Linear(inner, dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        b, t, _ = x.shape
        q, k, v = (
            self.to_qkv(self.norm(x))
            .view(b, t, 3, self.heads, self.dim_head)
            .permute(2, 0, 3, 1, 4)
            .unbind(0)
        )
        attn_mask = None
        if key_mask is not None:
            eye = torch.eye(t, dtype=torch.bool, device=x.device)
            attn_mask = (key_mask[:, None, :] | eye)[:, None]  # [B, 1, T, T]
        out = attention(q, k, v, attn_mask=attn_mask)
        return self.to_out(out.transpose(1, 2).reshape(b, t, self.heads * self.dim_head))


class VideoFormerNet(nn.Module):
    """Tensor-level VideoFormerNet: ``[..., T, P, Cg]`` (+ mask ``[..., T]``) -> ``[..., T*q, D]``.

    Example:
        >>> vf = VideoFormerNet(VideoFormerConfig(in_dim=6, dim=8, depth=1, heads=2, dim_head=4,
        ...                                    latents_per_frame=2, max_frames=3))
        >>> vf(torch.randn(3, 7, 6), mask=torch.tensor([False, True, True])).shape
        torch.Size([6, 8])
    """

    def __init__(self, config: VideoFormerConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or VideoFormerConfig()
        self.input_mlp = nn.Sequential(
            nn.Linear(cfg.in_dim, 2 * cfg.dim), nn.GELU(), nn.Linear(2 * cfg.dim, cfg.dim)
        )
        self.time_pos = nn.Parameter(torch.randn(cfg.max_frames, 1, cfg.dim) * 0.02)
        self.latents = nn.Parameter(torch.randn(cfg.max_frames, cfg.latents_per_frame, cfg.dim) * 0.02)
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [
                    PerceiverAttention(cfg.dim, cfg.heads, cfg.dim_head),
                    TemporalAttention(cfg.dim, cfg.heads, cfg.dim_head),
                    feed_forward(cfg.dim, cfg.ff_mult),
                ]
            )
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(cfg.dim)

    def num_tokens(self, num_frames: int) -> int:
        """Output tokens for ``num_frames`` frames (``T * q``)."""
        return num_frames * self.config.latents_per_frame

    def forward(self, features: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        cfg = self.config
        name = "VideoFormerNet"
        check_value(features, "features", trailing_shape=(None, None, cfg.in_dim), floating=True, module=name)
        lead, (t, p, c) = features.shape[:-3], features.shape[-3:]
        if t > cfg.max_frames:
            raise StemVLAInputError(
                f"{name}: input 'features' has T={t} frames, expected at most max_frames={cfg.max_frames}"
            )
        x = features.reshape(-1, t, p, c).to(self.time_pos.dtype)
        b = x.shape[0]
        if mask is not None:
            check_value(mask, "mask", trailing_shape=(t,), dtype=torch.bool, module=name)
            mask = mask.reshape(-1, t).expand(b, t)
        media = (self.input_mlp(x) + self.time_pos[:t]).reshape(b * t, p, cfg.dim)
        media_mask = None if mask is None else mask.reshape(b * t, 1).expand(b * t, p)
        q = cfg.latents_per_frame
        lat = self.latents[:t].expand(b, t, q, cfg.dim).reshape(b * t, q, cfg.dim)
        time_mask = None if mask is None else mask.repeat_interleave(q, dim=0)  # [(b q), t]
        for spatial, temporal, ff in self.layers:
            lat = lat + spatial(media, lat, media_mask)
            lat_t = lat.view(b, t, q, cfg.dim).transpose(1, 2).reshape(b * q, t, cfg.dim)
            lat_t = lat_t + temporal(lat_t, time_mask)
            lat = lat_t.view(b, q, t, cfg.dim).transpose(1, 2).reshape(b * t, q, cfg.dim)
            lat = lat + ff(lat)
        return self.norm(lat).reshape(*lead, t * q, cfg.dim)


class VideoFormer(TensorDictModuleBase):
    """TensorDict VideoFormerNet: ``HISTORY_GEOMETRY [..., T, P, Cg]`` (+ ``HISTORY_MASK``) -> ``TOKENS_HISTORY``.

    Example:
        >>> from tensordict import TensorDict
        >>> from stemvla import keys
        >>> mod = VideoFormer(VideoFormerConfig(in_dim=6, dim=8, depth=1, heads=2, dim_head=4,
        ...                                           latents_per_frame=2, max_frames=3))
        >>> mod(TensorDict({keys.HISTORY_GEOMETRY: torch.randn(4, 3, 5, 6)}, [4]))[keys.TOKENS_HISTORY].shape
        torch.Size([4, 6, 8])
    """

    def __init__(
        self,
        config: VideoFormerConfig | None = None,
        *,
        features_key: NestedKey = keys.HISTORY_GEOMETRY,
        mask_key: NestedKey = keys.HISTORY_MASK,
        out_key: NestedKey = keys.TOKENS_HISTORY,
    ) -> None:
        super().__init__()
        self.former = VideoFormerNet(config)
        self.config = self.former.config
        self.in_keys = [features_key, mask_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        features_key, mask_key = self.in_keys
        features = check_tensor(
            tensordict,
            features_key,
            trailing_shape=(None, None, self.config.in_dim),
            floating=True,
            module=name,
        )
        mask = read_history_mask(tensordict, mask_key, features.shape[:-2], module=name)
        tensordict.set(self.out_keys[0], self.former(features, mask))
        return tensordict


def read_history_mask(
    tensordict: TensorDictBase, key: NestedKey, frames_shape: torch.Size, *, module: str
) -> torch.Tensor | None:
    """``tensordict[key]`` checked as bool ``[..., T]`` matching ``frames_shape = [..., T]``; ``None`` if absent.

    Example:
        >>> from tensordict import TensorDict
        >>> read_history_mask(TensorDict(), "mask", torch.Size([2, 4]), module="Demo") is None
        True
    """
    if key not in tensordict.keys(include_nested=True):
        return None
    mask = check_tensor(tensordict, key, trailing_shape=(frames_shape[-1],), dtype=torch.bool, module=module)
    if mask.shape != frames_shape:
        raise StemVLAInputError(
            f"{module}: input {key!r} expected shape {list(frames_shape)}, got {list(mask.shape)}"
        )
    return mask
