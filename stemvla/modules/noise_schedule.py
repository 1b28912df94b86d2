"""Noise schedules and sampling grids for the action heads (DDPM/DDIM and flow matching).

Pure functions of python numbers, computed in float64; the actors cast the results to the sample
dtype once per call, so that sampling and :meth:`chain_log_prob` see bit-identical coefficients.

Example:
    >>> from stemvla.modules.noise_schedule import alphas_cumprod, ddim_timesteps
    >>> ab = alphas_cumprod(100, "squaredcos_cap_v2")
    >>> ab.shape, bool(ab[0] > 0.99), bool(ab[-1] < 1e-4)
    (torch.Size([100]), True, True)
    >>> ddim_timesteps(100, 10)
    [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "BETA_SCHEDULES",
    "TIMESTEP_SPACINGS",
    "FLOW_NOISE_METHODS",
    "betas_for_schedule",
    "alphas_cumprod",
    "ddim_timesteps",
    "ddim_coefficients",
    "flow_time_grid",
    "flow_sde_sigma",
]

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear", "scaled_linear")
TIMESTEP_SPACINGS = ("leading", "trailing")
FLOW_NOISE_METHODS = ("fixed", "sde")


def betas_for_schedule(
    num_train_steps: int,
    schedule: str = "squaredcos_cap_v2",
    *,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    max_beta: float = 0.999,
) -> torch.Tensor:
    """DDPM betas ``[T]`` (float64).

    ``squaredcos_cap_v2`` is the cosine schedule of Nichol & Dhariwal (as in DiT / DreamVLA):
    ``beta_i = min(1 - abar((i+1)/T) / abar(i/T), max_beta)`` with
    ``abar(s) = cos((s + 0.008) / 1.008 * pi / 2) ** 2``. ``linear`` and ``scaled_linear`` use
    ``beta_start``/``beta_end``.

    Example:
        >>> [round(b, 6) for b in betas_for_schedule(4, "linear", beta_start=0.1, beta_end=0.4).tolist()]
        [0.1, 0.2, 0.3, 0.4]
    """
    if num_train_steps < 1:
        raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}")
    if schedule == "squaredcos_cap_v2":

        def abar(s: float) -> float:
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [
            min(1.0 - abar((i + 1) / num_train_steps) / abar(i / num_train_steps), max_beta)
            for i in range(num_train_steps)
        ]
        return torch.tensor(betas, dtype=torch.float64)
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, num_train_steps, dtype=torch.float64)
    if schedule == "scaled_linear":
        return torch.linspace(beta_start**0.5, beta_end**0.5, num_train_steps, dtype=torch.float64) ** 2
    raise ValueError(f"unknown beta schedule {schedule!r}; expected one of {BETA_SCHEDULES}")


def alphas_cumprod(
    num_train_steps: int, schedule: str = "squaredcos_cap_v2", **kwargs: float
) -> torch.Tensor:
    """``abar_t = prod_{s<=t} (1 - beta_s)`` for ``t = 0..T-1`` (float64, ``[T]``).

    Example:
        >>> bool((alphas_cumprod(10).diff() < 0).all())
        True
    """
    return torch.cumprod(1.0 - betas_for_schedule(num_train_steps, schedule, **kwargs), dim=0)


def ddim_timesteps(num_train_steps: int, num_inference_steps: int, spacing: str = "leading") -> list[int]:
    """The ``K`` training timesteps visited by DDIM, from the noisiest down.

    ``leading`` (default; the ``"ddimK"`` respacing of DiT/DreamVLA): ``[(K-1)r, ..., r, 0]`` with
    ``r = T // K``: sampling starts from pure noise at a timestep whose marginal still holds signal
    (cosine schedule, T = 100, K = 10: ``sqrt(abar_90) = 0.14``). ``trailing`` starts at ``T-1``
    (``[T-1, ..., T/K - 1]``), where the marginal is pure noise too; it solved more LIBERO episodes
    with the same DiT checkpoint (docs/results/suites.md).

    Example:
        >>> ddim_timesteps(100, 4, "trailing")
        [99, 74, 49, 24]
    """
    if not 1 <= num_inference_steps <= num_train_steps:
        raise ValueError(
            f"num_inference_steps must be in [1, num_train_steps={num_train_steps}], got {num_inference_steps}"
        )
    if spacing == "leading":
        ratio = num_train_steps // num_inference_steps
        return [k * ratio for k in reversed(range(num_inference_steps))]
    if spacing == "trailing":
        step = num_train_steps / num_inference_steps
        return [int(round(num_train_steps - k * step)) - 1 for k in range(num_inference_steps)]
    raise ValueError(f"unknown timestep spacing {spacing!r}; expected one of {TIMESTEP_SPACINGS}")


def ddim_coefficients(
    abar: torch.Tensor, timesteps: list[int], eta: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-step DDIM quantities ``(abar_t, abar_prev, sigma)``, each ``[K]`` float64.

    ``abar_prev`` of the last step is 1 (the clean sample). ``sigma_k = eta * sqrt((1 - abar_prev) /
    (1 - abar_t)) * sqrt(1 - abar_t / abar_prev)`` (Song et al. 2021, eq. 16).

    Example:
        >>> ab = alphas_cumprod(100)
        >>> _, prev, sigma = ddim_coefficients(ab, ddim_timesteps(100, 10), eta=0.0)
        >>> float(prev[-1]), float(sigma.abs().max())
        (1.0, 0.0)
    """
    abar = abar.to(torch.float64)
    ab_t = abar[torch.tensor(timesteps)]
    ab_prev = torch.cat([ab_t[1:], torch.ones(1, dtype=torch.float64)])
    sigma = eta * torch.sqrt((1 - ab_prev) / (1 - ab_t)) * torch.sqrt(1 - ab_t / ab_prev)
    return ab_t, ab_prev, sigma


def flow_time_grid(num_steps: int) -> torch.Tensor:
    """Euler grid for flow matching, ``[K+1]`` float64 from ``t=1`` (noise) to ``t=0`` (action).

    Example:
        >>> flow_time_grid(4).tolist()
        [1.0, 0.75, 0.5, 0.25, 0.0]
    """
    if num_steps < 1:
        raise ValueError(f"num_inference_steps must be >= 1, got {num_steps}")
    return torch.linspace(1.0, 0.0, num_steps + 1, dtype=torch.float64)


def flow_sde_sigma(grid: torch.Tensor, noise_level: float) -> torch.Tensor:
    """Flow-SDE diffusion coefficient per Euler step, ``[K]`` (pi-RL / Flow-GRPO).

    ``sigma_k = noise_level * sqrt(t_k / (1 - t_k))``; at ``t_k = 1`` the denominator uses the next grid
    point so the value stays finite. The step's std is ``sqrt(dt) * sigma_k``.

    Example:
        >>> [round(s, 6) for s in flow_sde_sigma(flow_time_grid(2), 0.5).tolist()]
        [0.707107, 0.5]
    """
    t = grid[:-1]
    t_next = grid[1:]
    denom = 1.0 - torch.where(t >= 1.0, t_next, t)
    return noise_level * torch.sqrt(t / denom)
