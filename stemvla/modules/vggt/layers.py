"""Transformer layers shared by the aggregator and its DINOv2 patch embed: LayerScale, MLP, 2-D RoPE,
self-attention with optional QK-norm, and the pre-norm block.

Example:
    >>> import torch
    >>> blk = Block(8, 2, mlp_ratio=2.0, qkv_bias=True, proj_bias=True, ffn_bias=True, qk_norm=True,
    ...             eps=1e-6, init_values=0.01)
    >>> rope = rope_tables(rope_positions(1, 2, num_special=1), head_dim=4, base=100.0, dtype=torch.float32)
    >>> blk(torch.randn(3, 3, 8), rope).shape
    torch.Size([3, 3, 8])
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

RopeTables = tuple[torch.Tensor, torch.Tensor]


class LayerScale(nn.Module):
    """Per-channel residual scale ``x * gamma``."""

    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))`` with exact (erf) GELU."""

    def __init__(self, dim: int, hidden: int, bias: bool) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def rope_positions(grid_h: int, grid_w: int, num_special: int, device: torch.device | None = None):
    """Integer ``(y, x)`` RoPE positions of one frame, ``[num_special + h*w, 2]``.

    Patches get their row-major grid coordinate plus 1; the special tokens sit at ``(0, 0)``.

    Example:
        >>> rope_positions(1, 2, num_special=1).tolist()
        [[0, 0], [1, 1], [1, 2]]
    """
    ys = torch.arange(grid_h, device=device)
    xs = torch.arange(grid_w, device=device)
    grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(-1, 2) + 1
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    return torch.cat([special, grid], dim=0)


def rope_tables(positions: torch.Tensor, head_dim: int, base: float, dtype: torch.dtype) -> RopeTables:
    """cos/sin tables ``[N, head_dim]`` for 2-D RoPE: first half rotated by y, second half by x.

    Within a half of size d the angles are ``pos * base**(-2j/d)`` for j < d/2, repeated twice
    (rotate-half layout); they are cast to ``dtype`` before cos/sin.
    """
    half = head_dim // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=positions.device).float() / half))
    cos, sin = [], []
    for axis in range(2):
        angles = (positions[:, axis].float()[:, None] * inv_freq[None, :]).to(dtype)
        angles = torch.cat([angles, angles], dim=-1)
        cos.append(angles.cos())
        sin.append(angles.sin())
    return torch.cat(cos, dim=-1), torch.cat(sin, dim=-1)


def apply_rope(x: torch.Tensor, tables: RopeTables) -> torch.Tensor:
    """Rotate ``x [..., N, head_dim]``; each half uses rotate-half (channel k pairs with k + d/2)."""
    cos, sin = tables
    half = x.shape[-1] // 2
    quarter = half // 2
    y1, y2, x1, x2 = x.split(quarter, dim=-1)
    rotated = torch.cat([-y2, y1, -x2, x1], dim=-1)
    return x * cos.to(x.dtype) + rotated * sin.to(x.dtype)


class SelfAttention(nn.Module):
    """Multi-head self-attention (SDPA), with optional per-head QK LayerNorm and 2-D RoPE."""

    def __init__(
        self, dim: int, num_heads: int, *, qkv_bias: bool, proj_bias: bool, qk_norm: bool, eps: float
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        out = F.scaled_dot_product_attention(q.to(v.dtype), k.to(v.dtype), v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    """Pre-norm transformer block: ``x += ls1(attn(norm1(x)))``, ``x += ls2(mlp(norm2(x)))``."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        mlp_ratio: float,
        qkv_bias: bool,
        proj_bias: bool,
        ffn_bias: bool,
        qk_norm: bool,
        eps: float,
        init_values: float,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(
            dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, eps=eps
        )
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))
