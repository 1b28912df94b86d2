"""The diffusion actor: a DiT that predicts the noise, sampled with DDIM (DPPO's chain in RL mode)."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from stemvla.modules.actors.base import ChunkActor
from stemvla.modules.actors.common import ActorKeys, Grid, NestedKey
from stemvla.modules.noise_schedule import (
    BETA_SCHEDULES,
    TIMESTEP_SPACINGS,
    alphas_cumprod,
    ddim_coefficients,
    ddim_timesteps,
)


class DiTActor(ChunkActor):
    """Diffusion-transformer action head: epsilon prediction, DDIM sampling.

    Training (see :class:`~stemvla.objectives.action.DiffusionActionLoss`): ``x_t = sqrt(abar_t) x_0 +
    sqrt(1 - abar_t) eps`` over ``num_train_steps`` (default 100, cosine ``squaredcos_cap_v2``), MSE on
    ``eps``. Sampling: DDIM over ``num_inference_steps`` (default 10) timesteps (``leading`` spacing:
    90, 80, ..., 0; ``trailing`` starts at 99, where the cosine ``abar`` is ~2e-7, and needs
    ``clip_sample``), ``eta`` (default 0, deterministic). ``clip_sample`` clamps each ``x0`` estimate
    and the output chunk to ``[-clip_sample, clip_sample]``.

    RL mode (``return_chain=True``): DPPO's DDIM branch. Step ``k`` is ``N(mu_k, max(sigma_k,
    min_std)^2)`` where ``mu_k = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev - sigma_k^2) eps_hat`` and
    ``sigma_k`` is the DDIM sigma for ``rl_eta`` (default: ``eta``); with ``eta = 0`` the deterministic
    step gets ``min_std`` as exploration noise. ``noise_clip`` clamps the standard-normal draws
    (DPPO: 3); the log-prob stays the untruncated Gaussian density.

    Args:
        cond_dim: ``D`` of the action latents. chunk_len: ``n``. action_dim: ``A`` (default 7).
        num_cond_tokens: ``q`` (number of action latents; default 1).

    Keyword Args:
        hidden_dim, depth, num_heads, mlp_ratio, dropout, adaln: the transformer
            (:class:`~stemvla.modules.dit.ChunkDiT`).
        num_train_steps, beta_schedule, timestep_spacing, num_inference_steps, eta, clip_sample: above.
        return_chain, min_std, rl_eta, noise_clip: RL sampling (above).
        keys: :class:`ActorKeys` or a dict of overrides.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = DiTActor(cond_dim=16, chunk_len=3, num_cond_tokens=2, hidden_dim=32, depth=1)
        >>> td = TensorDict({("latent", "action"): torch.randn(2, 3, 2, 16)}, batch_size=[2, 3])
        >>> actor(td)["vla_action", "chunk"].shape
        torch.Size([2, 3, 3, 7])
    """

    _EXTRA_RUNTIME = ("eta", "rl_eta", "timestep_spacing")

    def __init__(
        self,
        cond_dim: int,
        chunk_len: int,
        action_dim: int = 7,
        num_cond_tokens: int = 1,
        *,
        hidden_dim: int = 256,
        depth: int = 4,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        adaln: bool = True,
        num_train_steps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        timestep_spacing: str = "leading",
        num_inference_steps: int = 10,
        eta: float = 0.0,
        clip_sample: float | None = None,
        return_chain: bool = False,
        min_std: float = 0.1,
        rl_eta: float | None = None,
        noise_clip: float | None = None,
        keys: ActorKeys | Mapping[str, NestedKey] | None = None,
    ) -> None:
        if beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"unknown beta_schedule {beta_schedule!r}; expected one of {BETA_SCHEDULES}")
        super().__init__(
            cond_dim,
            chunk_len,
            action_dim,
            num_cond_tokens,
            hidden_dim=hidden_dim,
            depth=depth,
            num_heads=num_heads,
            mlp_ratio=mlp_ratio,
            dropout=dropout,
            adaln=adaln,
            num_inference_steps=num_inference_steps,
            clip_sample=clip_sample,
            return_chain=return_chain,
            min_std=min_std,
            noise_clip=noise_clip,
            keys=keys,
        )
        self.num_train_steps = int(num_train_steps)
        self.beta_schedule = beta_schedule
        self.timestep_spacing = timestep_spacing
        self.eta = float(eta)
        self.rl_eta = rl_eta
        self._abar64 = alphas_cumprod(self.num_train_steps, beta_schedule)
        self.register_buffer("alphas_cumprod", self._abar64.to(torch.float32), persistent=False)
        self._validate()

    def _validate(self) -> None:
        super()._validate()
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise ValueError(
                f"unknown timestep_spacing {self.timestep_spacing!r}; expected one of {TIMESTEP_SPACINGS}"
            )
        ddim_timesteps(self.num_train_steps, self.num_inference_steps, self.timestep_spacing)

    # ------------------------------------------------------------ training
    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Forward process ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``; ``t [...]`` long.

        Example:
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> x0 = torch.ones(4, 2, 7)
            >>> actor.add_noise(x0, torch.zeros_like(x0), torch.zeros(4, dtype=torch.long)).mean() > 0.99
            tensor(True)
        """
        ab = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)[..., None, None]
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    # ------------------------------------------------------------ sampling
    def _deterministic(self) -> bool:
        return self.eta == 0.0

    def sampling_grid(self, rl: bool, device: torch.device, dtype: torch.dtype) -> Grid:
        ts = ddim_timesteps(self.num_train_steps, self.num_inference_steps, self.timestep_spacing)
        eta = self.eta if not rl or self.rl_eta is None else float(self.rl_eta)
        ab_t, ab_prev, sigma = ddim_coefficients(self._abar64, ts, eta)
        scale = sigma.clamp_min(self.min_std) if rl else sigma
        dir_coef = (1 - ab_prev - sigma**2).clamp_min(0).sqrt()
        g = {
            "t": torch.tensor(ts, dtype=torch.float64),
            "sqrt_ab": ab_t.sqrt(),
            "sqrt_1m_ab": (1 - ab_t).sqrt(),
            "sqrt_ab_prev": ab_prev.sqrt(),
            "dir_coef": dir_coef,
            "scale": scale,
        }
        return {k: v.to(device=device, dtype=dtype) for k, v in g.items()}

    def _transition(
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, grid: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        eps = self.net(x, grid["t"][k], cond)
        sa, s1a = grid["sqrt_ab"][k][:, None, None], grid["sqrt_1m_ab"][k][:, None, None]
        x0 = (x - s1a * eps) / sa
        if self.clip_sample is not None:
            x0 = x0.clamp(-self.clip_sample, self.clip_sample)
            eps = (x - sa * x0) / s1a
        loc = grid["sqrt_ab_prev"][k][:, None, None] * x0 + grid["dir_coef"][k][:, None, None] * eps
        return loc, grid["scale"][k][:, None, None].expand_as(loc)
