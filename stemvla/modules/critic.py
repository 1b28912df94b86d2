"""Value head for on-policy RL: ``V(s)`` on the **detached** backbone action latents.

DPPO-style critic: an MLP on the pooled ``("latent","action") [..., q, D]`` (plus, optionally, the
normalized proprio state), writing ``"state_value" [..., 1]``. The latents are detached, so the critic's
loss never moves the encoders, the backbone or the actor; the critic only sees what the policy sees.

``out_bias_init`` sets the last bias (ReinFlow's fix for a badly initialized critic under sparse
reward: start near the expected return of the base policy).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla.modules.critic import ValueHead
    >>> critic = ValueHead(latent_dim=16, num_tokens=2, hidden_dim=32)
    >>> td = TensorDict({("latent", "action"): torch.randn(5, 2, 16, requires_grad=True)}, [5])
    >>> out = critic(td)
    >>> out["state_value"].shape, out["state_value"].grad_fn is not None
    (torch.Size([5, 1]), True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from stemvla import keys
from stemvla._checks import check_tensor

__all__ = ["ValueHead", "VALUE"]


VALUE = "state_value"  # torchrl's default value key (GAE, ClipPPOLoss)


class ValueHead(TensorDictModuleBase):
    """MLP value head ``[..., q, D] (detached) -> [..., 1]``.

    Args:
        latent_dim: ``D``. num_tokens: ``q`` (the latents are flattened, not averaged).

    Keyword Args:
        hidden_dim: MLP width (default 256). depth: hidden layers (default 2, Mish activations).
        state_dim: if set, the state at ``state_key`` is concatenated to the latents.
        out_bias_init: initial value of the output bias (default 0).
        latent_key, state_key, out_key: tensordict keys.

    Example:
        >>> critic = ValueHead(8, 1, state_dim=4)
        >>> critic.in_keys
        [('latent', 'action'), ('observation', 'state')]
    """

    def __init__(
        self,
        latent_dim: int,
        num_tokens: int = 1,
        *,
        hidden_dim: int = 256,
        depth: int = 2,
        state_dim: int | None = None,
        out_bias_init: float = 0.0,
        latent_key: NestedKey = keys.LATENT_ACTION,
        state_key: NestedKey = keys.STATE,
        out_key: NestedKey = VALUE,
    ) -> None:
        super().__init__()
        self.latent_dim, self.num_tokens, self.state_dim = latent_dim, num_tokens, state_dim
        in_dim = latent_dim * num_tokens + (state_dim or 0)
        layers: list[nn.Module] = [nn.LayerNorm(in_dim)]
        width = in_dim
        for _ in range(depth):
            layers += [nn.Linear(width, hidden_dim), nn.Mish()]
            width = hidden_dim
        last = nn.Linear(width, 1)
        nn.init.zeros_(last.weight)
        nn.init.constant_(last.bias, float(out_bias_init))
        layers.append(last)
        self.mlp = nn.Sequential(*layers)
        self.latent_key, self.state_key = latent_key, state_key
        self.in_keys = [latent_key] + ([state_key] if state_dim else [])
        self.out_keys = [out_key]

    def value(self, latent: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Tensor-level ``V``: ``latent [..., q, D]`` (detached here) and optional ``state [..., S]``."""
        x = latent.detach().flatten(-2)
        if self.state_dim:
            x = torch.cat([x, state.detach().to(x.dtype)], dim=-1)
        return self.mlp(x)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        latent = check_tensor(
            tensordict,
            self.latent_key,
            trailing_shape=(self.num_tokens, self.latent_dim),
            floating=True,
            module=name,
        )
        state = None
        if self.state_dim:
            state = check_tensor(tensordict, self.state_key, trailing_shape=(self.state_dim,), module=name)
        tensordict.set(self.out_keys[0], self.value(latent, state))
        return tensordict

    @classmethod
    def for_policy(cls, policy: nn.Module, **kwargs: object) -> ValueHead:
        """A value head sized for a :class:`~stemvla.policy.StemVLAPolicy`'s action latents.

        Example:
            >>> from stemvla import make_stemvla
            >>> ValueHead.for_policy(make_stemvla("tiny", use_history=False)).num_tokens
            2
        """
        cfg = policy.config
        return cls(cfg.hidden_size, cfg.backbone.num_action_queries, **kwargs)
