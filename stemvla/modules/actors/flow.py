"""The flow-matching actor: velocity prediction, Euler sampling (ReinFlow or Flow-SDE chains in RL mode)."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from stemvla.modules.actors.base import ChunkActor
from stemvla.modules.actors.common import ActorKeys, Grid, NestedKey
from stemvla.modules.noise_schedule import FLOW_NOISE_METHODS, flow_sde_sigma, flow_time_grid


class FlowMatchingActor(ChunkActor):
    """Flow-matching action head: velocity prediction, Euler integration.

    Convention (pi0-style): ``x_t = (1 - t) x_0 + t * noise`` with ``t = 1`` pure noise and ``t = 0``
    the action; the net predicts ``v = noise - x_0`` (its time input is ``1000 t``). Sampling integrates
    ``x_{t-dt} = x_t - dt * v(x_t, t)`` on ``t = 1, 1-1/K, ..., 0`` (``num_inference_steps = K``,
    default 10). ``clip_sample`` clamps the output chunk.

    RL mode (``return_chain=True``), ``noise_method``:

    - ``"fixed"`` (default; ReinFlow with a fixed, state-independent std): ``x_{t-dt} ~ N(x_t - dt v,
      max(noise_std, min_std)^2)``, default ``noise_std = 0.1``.
    - ``"sde"`` (Flow-SDE, pi-RL/RLinf with every step stochastic): with ``x0 = x_t - t v``,
      ``x1 = x_t + (1 - t) v``, ``sigma_t = noise_level sqrt(t / (1 - t))`` (default 0.5),
      ``loc = x0 (1 - t') + x1 (t' - sigma_t^2 dt / (2 t))``, ``std = max(sqrt(dt) sigma_t, min_std)``.

    A loss that wants RLinf's "one random stochastic step" can restrict :meth:`chain_log_prob` with
    ``steps=[k]``. Arguments as :class:`DiTActor` where shared.

    Example:
        >>> import torch
        >>> actor = FlowMatchingActor(cond_dim=16, chunk_len=3, hidden_dim=32, depth=1)
        >>> actor.sample(torch.randn(16))["chunk"].shape
        Traceback (most recent call last):
        ...
        stemvla._checks.StemVLAInputError: FlowMatchingActor: input ('latent', 'action') expected shape [..., 1, 16], got [16]
        >>> actor.sample(torch.randn(1, 16))["chunk"].shape
        torch.Size([3, 7])
    """

    _EXTRA_RUNTIME = ("noise_method", "noise_std", "noise_level")
    TIME_SCALE = 1000.0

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
        num_inference_steps: int = 10,
        clip_sample: float | None = None,
        return_chain: bool = False,
        min_std: float = 0.1,
        noise_method: str = "fixed",
        noise_std: float = 0.1,
        noise_level: float = 0.5,
        noise_clip: float | None = None,
        keys: ActorKeys | Mapping[str, NestedKey] | None = None,
    ) -> None:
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
        self.noise_method = noise_method
        self.noise_std = float(noise_std)
        self.noise_level = float(noise_level)
        self._validate()

    def _validate(self) -> None:
        super()._validate()
        if self.noise_method not in FLOW_NOISE_METHODS:
            raise ValueError(
                f"unknown noise_method {self.noise_method!r}; expected one of {FLOW_NOISE_METHODS}"
            )

    # ------------------------------------------------------------ training
    @staticmethod
    def interpolate(x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = (1 - t) x0 + t noise`` with ``t [...]`` in ``[0, 1]``; the velocity target is ``noise - x0``.

        Example:
            >>> FlowMatchingActor.interpolate(torch.zeros(2, 1, 1), torch.ones(2, 1, 1), torch.tensor([0.25, 1.0]))
            tensor([[[0.2500]],
            <BLANKLINE>
                    [[1.0000]]])
        """
        t = t.to(x0.dtype)[..., None, None]
        return (1 - t) * x0 + t * noise

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The velocity net at flow time ``t [...]`` in ``[0, 1]`` (``net`` gets ``1000 t``).

        Example:
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> actor.velocity(torch.randn(5, 2, 7), torch.rand(5), torch.randn(5, 1, 8)).shape
            torch.Size([5, 2, 7])
        """
        return self.net(x_t, t * self.TIME_SCALE, cond)

    # ------------------------------------------------------------ sampling
    def _deterministic(self) -> bool:
        return True

    def sampling_grid(self, rl: bool, device: torch.device, dtype: torch.dtype) -> Grid:
        grid = flow_time_grid(self.num_inference_steps)
        t, t_next = grid[:-1], grid[1:]
        dt = t - t_next
        g = {"t": t, "t_next": t_next, "dt": dt}
        if not rl:
            g["scale"] = torch.zeros_like(t)
        elif self.noise_method == "fixed":
            g["scale"] = torch.full_like(t, max(self.noise_std, self.min_std))
        else:
            sigma = flow_sde_sigma(grid, self.noise_level)
            g["sigma2"] = sigma**2
            g["scale"] = (dt.sqrt() * sigma).clamp_min(self.min_std)
        g["sde"] = torch.tensor(float(rl and self.noise_method == "sde"), dtype=torch.float64)
        return {k: v.to(device=device, dtype=dtype) for k, v in g.items()}

    def _transition(
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, grid: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        t = grid["t"][k]
        v = self.velocity(x, t, cond)
        t, dt = t[:, None, None], grid["dt"][k][:, None, None]
        if bool(grid["sde"]):
            t_next = grid["t_next"][k][:, None, None]
            x0 = x - t * v
            x1 = x + (1 - t) * v
            loc = x0 * (1 - t_next) + x1 * (t_next - grid["sigma2"][k][:, None, None] * dt / (2 * t))
        else:
            loc = x - dt * v
        return loc, grid["scale"][k][:, None, None].expand_as(loc)

    def transition(
        self,
        x: torch.Tensor,
        k: torch.Tensor,
        cond: torch.Tensor,
        grid: Grid,
        *,
        x0_clip: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`ChunkActor.transition`; with ``x0_clip`` the predicted action ``x_t - t v`` is
        clamped to ``[-x0_clip, x0_clip]`` before the Euler step (the flow counterpart of the DiT's
        per-step ``x0`` clamp, ReinFlow's ``denoised_clip_value``). Without it, negative advantages push
        the Gaussian means outwards without bound and the flow policy saturates. Flow-SDE transitions
        are left as they are.

        Example:
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> grid = actor.sampling_grid(True, torch.device("cpu"), torch.float32)
            >>> x, k = torch.full((1, 2, 7), 5.0), torch.zeros(1, dtype=torch.long)  # step 0: t = 1
            >>> loc, _ = actor.transition(x, k, torch.randn(1, 1, 8), grid, x0_clip=1.0)
            >>> x0 = x - (x - loc) / grid["dt"][0]  # the action this step moves towards
            >>> bool(x0.abs().max() <= 1.0 + 1e-5)
            True
        """
        if x0_clip is None or bool(grid["sde"]):
            return self._transition(x, k, cond, grid)
        t = grid["t"][k]
        v = self.velocity(x, t, cond)
        t3, dt = t[:, None, None], grid["dt"][k][:, None, None]
        x0 = (x - t3 * v).clamp(-x0_clip, x0_clip)
        loc = x - dt * (x - x0) / t3
        return loc, grid["scale"][k][:, None, None].expand_as(loc)
