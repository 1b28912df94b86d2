"""The diffusion transformer over an action chunk, shared by the DiT and flow-matching actors.

Token layout (DreamVLA/CogACT style): ``[Linear(D->H)(cond) (q tokens), Linear(A->H)(x_t) (n tokens)]``
plus a learned positional embedding of length ``q + n``; plain bidirectional self-attention blocks;
the output of the last ``n`` tokens is projected back to ``A`` (epsilon or velocity).

Time enters through a sinusoidal embedding + MLP. With ``adaln=True`` (default) it drives adaLN-Zero
modulation of every block (DiT), with conditioning vector ``c = temb + mean(cond tokens)``; with
``adaln=False`` the time embedding is added to the conditioning tokens (DreamVLA, no adaLN).

Example:
    >>> import torch
    >>> from stemvla.modules.dit import ChunkDiT
    >>> net = ChunkDiT(action_dim=7, chunk_len=4, cond_dim=16, num_cond_tokens=3, hidden_dim=32,
    ...                depth=1, num_heads=4)
    >>> net(torch.randn(2, 5, 4, 7), torch.rand(2, 5) * 99, torch.randn(2, 5, 3, 16)).shape
    torch.Size([2, 5, 4, 7])
"""

from __future__ import annotations

import math

import torch
from torch import nn

from stemvla.modules.attention import attention

__all__ = ["ChunkDiT", "TimestepEmbedder", "DiTBlock", "timestep_embedding"]


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding ``[..., dim]`` of (possibly fractional) timesteps ``t [...]``.

    Example:
        >>> timestep_embedding(torch.tensor([0.0, 10.0]), 8).shape
        torch.Size([2, 8])
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[..., None] * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[..., :1])], dim=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """Sinusoidal features followed by ``Linear -> SiLU -> Linear`` (DiT).

    Example:
        >>> TimestepEmbedder(32)(torch.tensor([3.0])).shape
        torch.Size([1, 32])
    """

    def __init__(self, hidden_dim: int, frequency_dim: int = 256) -> None:
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(
            nn.Linear(frequency_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        w = self.mlp[0].weight
        return self.mlp(timestep_embedding(t, self.frequency_dim).to(w.dtype))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """Pre-LN self-attention + MLP block, optionally with adaLN-Zero modulation from ``c [B, H]``.

    Example:
        >>> DiTBlock(32, 4)(torch.randn(2, 6, 32), torch.randn(2, 32)).shape
        torch.Size([2, 6, 32])
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        adaln: bool = True,
    ) -> None:
        super().__init__()
        if hidden_dim % num_heads:
            raise ValueError(f"hidden_dim={hidden_dim} must be divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.dropout = dropout
        self.adaln = adaln
        self.norm1 = nn.LayerNorm(hidden_dim, elementwise_affine=not adaln, eps=1e-6)
        self.qkv = nn.Linear(hidden_dim, 3 * hidden_dim)
        self.proj = nn.Linear(hidden_dim, hidden_dim)
        self.norm2 = nn.LayerNorm(hidden_dim, elementwise_affine=not adaln, eps=1e-6)
        mlp_hidden = int(hidden_dim * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(hidden_dim, mlp_hidden),
            nn.GELU(approximate="tanh"),
            nn.Dropout(dropout),
            nn.Linear(mlp_hidden, hidden_dim),
        )
        if adaln:
            self.ada = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 6 * hidden_dim))
            nn.init.zeros_(self.ada[1].weight)
            nn.init.zeros_(self.ada[1].bias)

    def _attn(self, x: torch.Tensor) -> torch.Tensor:
        b, s, h = x.shape
        q, k, v = self.qkv(x).view(b, s, 3, self.num_heads, h // self.num_heads).permute(2, 0, 3, 1, 4)
        drop = self.dropout if self.training else 0.0
        out = attention(q, k, v, dropout_p=drop)
        return self.proj(out.transpose(1, 2).reshape(b, s, h))

    def forward(self, x: torch.Tensor, c: torch.Tensor | None = None) -> torch.Tensor:
        if not self.adaln:
            x = x + self._attn(self.norm1(x))
            return x + self.mlp(self.norm2(x))
        sh1, sc1, g1, sh2, sc2, g2 = self.ada(c).chunk(6, dim=-1)
        x = x + g1[:, None] * self._attn(_modulate(self.norm1(x), sh1, sc1))
        return x + g2[:, None] * self.mlp(_modulate(self.norm2(x), sh2, sc2))


class ChunkDiT(nn.Module):
    """Tensor-level denoiser ``net(x_t [..., n, A], t [...], cond [..., q, D]) -> [..., n, A]``.

    Any number of leading batch dims (``t`` and ``cond`` broadcast to those of ``x_t``). ``t`` is the
    float time fed to the sinusoidal embedding (DiT actor: the training timestep index; flow actor:
    ``1000 * t``). Inputs are cast to the parameters' dtype; the output has ``x_t``'s dtype.

    Args:
        action_dim: ``A``. chunk_len: ``n``. cond_dim: ``D``. num_cond_tokens: ``q``.

    Keyword Args:
        hidden_dim, depth, num_heads, mlp_ratio, dropout: transformer size (dropout 0 keeps the
            network deterministic, which the RL ratio check relies on).
        adaln: adaLN-Zero modulation (see the module docstring).

    Example:
        >>> net = ChunkDiT(7, 4, 16, 2, hidden_dim=32, depth=1, num_heads=4, adaln=False)
        >>> net(torch.randn(4, 7), torch.tensor(5.0), torch.randn(2, 16)).shape
        torch.Size([4, 7])
    """

    def __init__(
        self,
        action_dim: int,
        chunk_len: int,
        cond_dim: int,
        num_cond_tokens: int,
        *,
        hidden_dim: int = 256,
        depth: int = 4,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        adaln: bool = True,
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.chunk_len = chunk_len
        self.cond_dim = cond_dim
        self.num_cond_tokens = num_cond_tokens
        self.adaln = adaln
        self.action_proj = nn.Linear(action_dim, hidden_dim)
        self.cond_proj = nn.Linear(cond_dim, hidden_dim)
        self.t_embed = TimestepEmbedder(hidden_dim)
        self.pos_embed = nn.Parameter(torch.zeros(1, num_cond_tokens + chunk_len, hidden_dim))
        nn.init.normal_(self.pos_embed, std=0.02)
        self.blocks = nn.ModuleList(
            DiTBlock(hidden_dim, num_heads, mlp_ratio, dropout, adaln) for _ in range(depth)
        )
        self.final_norm = nn.LayerNorm(hidden_dim, elementwise_affine=not adaln, eps=1e-6)
        if adaln:
            self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 2 * hidden_dim))
            nn.init.zeros_(self.final_ada[1].weight)
            nn.init.zeros_(self.final_ada[1].bias)
        self.out = nn.Linear(hidden_dim, action_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        n, a, q = self.chunk_len, self.action_dim, self.num_cond_tokens
        lead = x.shape[:-2]
        w = self.action_proj.weight
        t = torch.as_tensor(t, device=x.device).expand(lead).reshape(-1)
        cond = cond.expand(*lead, q, self.cond_dim).reshape(-1, q, self.cond_dim).to(w.dtype)
        xs = x.reshape(-1, n, a).to(w.dtype)
        temb = self.t_embed(t)
        c_tok = self.cond_proj(cond)
        if not self.adaln:
            c_tok = c_tok + temb[:, None]
            c = None
        else:
            c = temb + c_tok.mean(1)
        h = torch.cat([c_tok, self.action_proj(xs)], dim=1) + self.pos_embed
        for blk in self.blocks:
            h = blk(h, c)
        h = self.final_norm(h[:, q:])
        if self.adaln:
            shift, scale = self.final_ada(c).chunk(2, dim=-1)
            h = _modulate(h, shift, scale)
        return self.out(h).reshape(*lead, n, a).to(x.dtype)
