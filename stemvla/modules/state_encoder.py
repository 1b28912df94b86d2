"""State encoder: "attention plus MLP" over the robot state, one token ``TOKENS_STATE [..., 1, D]``.

Our reading of the paper's one-line description: each of the ``state_dim`` values (8 for LIBERO:
eef position, eef axis-angle, gripper qpos) becomes its own token, ``x_i * w_i + b_i`` with a
learned per-dimension scale ``w_i`` and offset ``b_i`` (the offset doubles as the dimension's
identity embedding); one pre-norm self-attention layer lets the dimensions interact (e.g. gripper
with position), the tokens are mean-pooled, and an MLP maps the pooled vector to ``D``. Optional
fixed normalisation statistics (``set_normalization``) standardise the raw values first.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> from stemvla.modules.state_encoder import StateEncoder, StateEncoderConfig
    >>> enc = StateEncoder(StateEncoderConfig(out_dim=16, token_dim=8, heads=2, mlp_hidden=32))
    >>> enc(TensorDict({keys.STATE: torch.zeros(2, 3, 8)}, [2, 3]))[keys.TOKENS_STATE].shape
    torch.Size([2, 3, 1, 16])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from stemvla import keys
from stemvla._checks import NestedKey, check_tensor, check_value


@dataclass
class StateEncoderConfig:
    """Sizes of a :class:`StateEncoder`.

    Attributes:
        out_dim: output token width ``D``.
        state_dim: number of state values (one token each).
        token_dim: width of the per-dimension tokens inside the attention layer.
        heads: attention heads (must divide ``token_dim``).
        mlp_hidden: hidden width of the output MLP.
    """

    out_dim: int = 384
    state_dim: int = 8
    token_dim: int = 64
    heads: int = 4
    mlp_hidden: int = 256


class StateEncoderNet(nn.Module):
    """Tensor-level state encoder: ``[..., state_dim]`` float -> ``[..., 1, D]``.

    Example:
        >>> net = StateEncoderNet(StateEncoderConfig(out_dim=4, token_dim=8, heads=2, mlp_hidden=16))
        >>> net(torch.zeros(8)).shape
        torch.Size([1, 4])
    """

    def __init__(self, config: StateEncoderConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or StateEncoderConfig()
        self.value_scale = nn.Parameter(torch.randn(cfg.state_dim, cfg.token_dim) * cfg.token_dim**-0.5)
        self.value_offset = nn.Parameter(torch.randn(cfg.state_dim, cfg.token_dim) * 0.02)
        self.norm_attn = nn.LayerNorm(cfg.token_dim)
        self.attn = nn.MultiheadAttention(cfg.token_dim, cfg.heads, batch_first=True)
        self.mlp = nn.Sequential(
            nn.LayerNorm(cfg.token_dim),
            nn.Linear(cfg.token_dim, cfg.mlp_hidden),
            nn.GELU(),
            nn.Linear(cfg.mlp_hidden, cfg.out_dim),
        )
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))

    @torch.no_grad()
    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor, eps: float = 1e-6) -> None:
        """Standardise inputs with fixed statistics (stored in the state dict)."""
        self.state_mean.copy_(torch.as_tensor(mean, dtype=self.state_mean.dtype))
        self.state_std.copy_(torch.as_tensor(std, dtype=self.state_std.dtype).clamp_min(eps))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        check_value(
            state, "state", trailing_shape=(self.config.state_dim,), floating=True, module="StateEncoderNet"
        )
        lead = state.shape[:-1]
        x = ((state - self.state_mean) / self.state_std).reshape(-1, self.config.state_dim, 1)
        tokens = x.to(self.value_scale.dtype) * self.value_scale + self.value_offset  # [B, S, d]
        h = self.norm_attn(tokens)
        tokens = tokens + self.attn(h, h, h, need_weights=False)[0]
        out = self.mlp(tokens.mean(dim=1))
        return out.reshape(*lead, 1, self.config.out_dim)


class StateEncoder(TensorDictModuleBase):
    """TensorDict state encoder: ``STATE [..., state_dim]`` -> ``TOKENS_STATE [..., 1, D]``.

    Example:
        >>> from tensordict import TensorDict
        >>> enc = StateEncoder(StateEncoderConfig(out_dim=4, token_dim=8, heads=2, mlp_hidden=16))
        >>> enc(TensorDict({keys.STATE: torch.zeros(8)}))[keys.TOKENS_STATE].shape
        torch.Size([1, 4])
    """

    def __init__(
        self,
        config: StateEncoderConfig | None = None,
        *,
        state_key: NestedKey = keys.STATE,
        out_key: NestedKey = keys.TOKENS_STATE,
    ) -> None:
        super().__init__()
        self.net = StateEncoderNet(config)
        self.config = self.net.config
        self.in_keys = [state_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = check_tensor(
            tensordict,
            self.in_keys[0],
            trailing_shape=(self.config.state_dim,),
            floating=True,
            module=type(self).__name__,
        )
        tensordict.set(self.out_keys[0], self.net(state))
        return tensordict
