"""Flamingo-style Perceiver resampler: a learned set of latents summarises a variable token set.

Each layer lets the latents cross-attend to ``[tokens; latents]`` (the Flamingo / Seer variant, so
latents also exchange information with each other), then applies a feed-forward block; both are
pre-norm residual updates. A final LayerNorm closes the stack. The output always has
``num_latents`` tokens, whatever the number of input tokens.

Example:
    >>> import torch
    >>> from stemvla.modules.resampler import PerceiverResamplerNet, PerceiverResamplerConfig
    >>> cfg = PerceiverResamplerConfig(dim=32, depth=2, num_latents=4, heads=2, dim_head=16)
    >>> PerceiverResamplerNet(cfg)(torch.randn(2, 3, 50, 32)).shape
    torch.Size([2, 3, 4, 32])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from stemvla._checks import NestedKey, check_tensor, check_value
from stemvla.modules.attention import attention


@dataclass
class PerceiverResamplerConfig:
    """Sizes of a :class:`PerceiverResamplerNet`.

    Attributes:
        dim: token width of inputs, latents and outputs.
        depth: number of (cross-attention, feed-forward) layers.
        num_latents: number of output tokens.
        heads: attention heads.
        dim_head: width of one head (``heads * dim_head`` need not equal ``dim``).
        ff_mult: hidden width of the feed-forward block as a multiple of ``dim``.
    """

    dim: int = 768
    depth: int = 3
    num_latents: int = 6
    heads: int = 8
    dim_head: int = 64
    ff_mult: int = 4


def feed_forward(dim: int, mult: int = 4) -> nn.Sequential:
    """Pre-norm two-layer GELU MLP ``dim -> mult*dim -> dim``.

    Example:
        >>> feed_forward(8)(torch.zeros(2, 8)).shape
        torch.Size([2, 8])
    """
    return nn.Sequential(
        nn.LayerNorm(dim),
        nn.Linear(dim, dim * mult),
        nn.GELU(),
        nn.Linear(dim * mult, dim),
    )


class PerceiverAttention(nn.Module):
    """Latents (queries) attend to ``[media; latents]`` (keys/values); returns the latent update.

    ``media_mask`` (bool ``[B, N]``, True = attend) hides media tokens; the latents themselves are
    always visible, so a fully masked row is still well defined.

    Example:
        >>> attn = PerceiverAttention(dim=16, heads=2, dim_head=8)
        >>> attn(torch.randn(3, 10, 16), torch.randn(3, 4, 16)).shape
        torch.Size([3, 4, 16])
    """

    def __init__(self, dim: int, heads: int = 8, dim_head: int = 64) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.dim_head = dim_head
        self.norm_media = nn.LayerNorm(dim)
        self.norm_latents = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.heads, self.dim_head).transpose(1, 2)

    def forward(
        self, media: torch.Tensor, latents: torch.Tensor, media_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``media [B, N, dim]``, ``latents [B, L, dim]`` -> update ``[B, L, dim]``."""
        media = self.norm_media(media)
        latents = self.norm_latents(latents)
        q = self._split(self.to_q(latents))
        k, v = self.to_kv(torch.cat([media, latents], dim=1)).chunk(2, dim=-1)
        k, v = self._split(k), self._split(v)
        attn_mask = None
        if media_mask is not None:
            keep_latents = media_mask.new_ones(media_mask.shape[0], latents.shape[1])
            attn_mask = torch.cat([media_mask, keep_latents], dim=1)[:, None, None, :]
        out = attention(q, k, v, attn_mask=attn_mask)
        b, _, n, _ = out.shape
        return self.to_out(out.transpose(1, 2).reshape(b, n, self.heads * self.dim_head))


class PerceiverResamplerNet(nn.Module):
    """Resample ``[..., N, dim]`` tokens to ``[..., num_latents, dim]`` with learned latents.

    Any number of leading dims (including none); an optional bool ``mask [..., N]`` (True = real
    token) hides padding tokens.

    Example:
        >>> cfg = PerceiverResamplerConfig(dim=16, depth=1, num_latents=3, heads=2, dim_head=8)
        >>> PerceiverResamplerNet(cfg)(torch.randn(7, 16)).shape
        torch.Size([3, 16])
    """

    def __init__(self, config: PerceiverResamplerConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or PerceiverResamplerConfig()
        self.latents = nn.Parameter(torch.randn(config.num_latents, config.dim) * 0.02)
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [
                    PerceiverAttention(config.dim, config.heads, config.dim_head),
                    feed_forward(config.dim, config.ff_mult),
                ]
            )
            for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(config.dim)

    @property
    def num_latents(self) -> int:
        return self.config.num_latents

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        check_value(tokens, "tokens", trailing_shape=(None, self.config.dim), module="PerceiverResamplerNet")
        lead, (n, d) = tokens.shape[:-2], tokens.shape[-2:]
        x = tokens.reshape(-1, n, d)
        if mask is not None:
            check_value(mask, "mask", trailing_shape=(n,), dtype=torch.bool, module="PerceiverResamplerNet")
            mask = mask.reshape(-1, n)
        latents = self.latents.to(x.dtype).expand(x.shape[0], -1, -1)
        for attn, ff in self.layers:
            latents = latents + attn(x, latents, mask)
            latents = latents + ff(latents)
        return self.norm(latents).reshape(*lead, self.num_latents, d)


class PerceiverResampler(TensorDictModuleBase):
    """TensorDict wrapper: reads ``in_key`` ``[..., N, dim]``, writes ``out_key`` ``[..., L, dim]``.

    Example:
        >>> from tensordict import TensorDict
        >>> cfg = PerceiverResamplerConfig(dim=16, depth=1, num_latents=3, heads=2, dim_head=8)
        >>> mod = PerceiverResampler(cfg, in_key="x", out_key="y")
        >>> mod(TensorDict({"x": torch.randn(2, 9, 16)}, [2]))["y"].shape
        torch.Size([2, 3, 16])
    """

    def __init__(
        self, config: PerceiverResamplerConfig | None = None, *, in_key: NestedKey, out_key: NestedKey
    ) -> None:
        super().__init__()
        self.resampler = PerceiverResamplerNet(config)
        self.in_keys = [in_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = check_tensor(
            tensordict,
            self.in_keys[0],
            trailing_shape=(None, self.resampler.config.dim),
            floating=True,
            module=type(self).__name__,
        )
        tensordict.set(self.out_keys[0], self.resampler(x))
        return tensordict
