"""The DINOv2 ViT/14 with registers that turns images into the aggregator's patch tokens.

Example:
    >>> import torch
    >>> from stemvla.modules.vggt.config import DinoV2Config
    >>> pe = DinoV2PatchEmbed(DinoV2Config(depth=1, num_heads=2), img_size=28, patch_size=14, dim=8,
    ...                       num_register_tokens=2)
    >>> pe(torch.randn(3, 3, 42, 28)).shape
    torch.Size([3, 6, 8])
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from stemvla.modules.vggt.config import DinoV2Config
from stemvla.modules.vggt.layers import Block


class _PatchConv(nn.Module):
    """14x14 stride-14 conv, flattened to tokens ``[N, h*w, C]`` (key ``patch_embed.proj``)."""

    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2PatchEmbed(nn.Module):
    """DINOv2 ViT with registers; returns the normalised patch tokens (``x_norm_patchtokens``)."""

    def __init__(
        self, cfg: DinoV2Config, *, img_size: int, patch_size: int, dim: int, num_register_tokens: int
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)  # unused at inference
        self.patch_embed = _PatchConv(patch_size, dim)
        self.blocks = nn.ModuleList(
            Block(
                dim,
                cfg.num_heads,
                mlp_ratio=cfg.mlp_ratio,
                qkv_bias=cfg.qkv_bias,
                proj_bias=cfg.proj_bias,
                ffn_bias=cfg.ffn_bias,
                qk_norm=False,
                eps=cfg.layernorm_eps,
                init_values=cfg.init_values,
            )
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=cfg.layernorm_eps)

    def resized_pos_embed(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """Position embedding ``[1, 1 + h*w, C]`` (cls first) for a ``grid_h x grid_w`` patch grid.

        The patch part is resized bicubically (antialias on) in float32; the cls entry is kept.
        """
        pos = self.pos_embed
        m = math.isqrt(pos.shape[1] - 1)
        if grid_h == m and grid_w == m:
            return pos
        with _no_autocast(pos.device):
            pos = pos.float()
            grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
            offset = self.cfg.interpolate_offset
            if offset:
                size_kw: dict[str, Any] = {"scale_factor": ((grid_h + offset) / m, (grid_w + offset) / m)}
            else:
                size_kw = {"size": (grid_h, grid_w)}
            grid = F.interpolate(grid, mode="bicubic", antialias=self.cfg.interpolate_antialias, **size_kw)
            grid = grid.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
            return torch.cat([pos[:, :1], grid], dim=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images [N, 3, H, W]`` (already normalised) -> patch tokens ``[N, h*w, C]``."""
        n, _, h, w = images.shape
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(n, -1, -1).to(x.dtype), x], dim=1)
        x = x + self.resized_pos_embed(h // self.patch_size, w // self.patch_size).to(x.dtype)
        registers = self.register_tokens.expand(n, -1, -1).to(x.dtype)
        x = torch.cat([x[:, :1], registers, x[:, 1:]], dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x[:, 1 + self.num_register_tokens :])


@contextlib.contextmanager
def _no_autocast(device: torch.device) -> Iterator[None]:
    """Leave any autocast region: the position-embedding resize runs in float32, as in the reference."""
    if device.type in ("cpu", "cuda"):
        with torch.autocast(device_type=device.type, enabled=False):
            yield
    else:
        yield
