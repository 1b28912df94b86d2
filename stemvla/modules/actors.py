"""Action heads: a DiT (epsilon prediction, DDIM sampling) and a flow-matching actor (Euler sampling).

Both read the backbone's action latents ``("latent","action") [..., q, D]`` and write a normalized
action chunk ``("vla_action","chunk") [..., n, A]``; any number of leading batch dims (also none).
Both wrap the same tensor-level transformer, :class:`~stemvla.modules.dit.ChunkDiT`, at ``actor.net``.

**RL support** (DPPO for the DiT, ReinFlow / Flow-SDE for the flow head). With ``return_chain=True``
sampling turns every denoising step ``k = 0..K-1`` (``x_K -> ... -> x_0``) into a Gaussian transition
``x_{k+1} ~ N(loc_k(x_k, cond), scale_k^2)`` with ``scale_k >= min_std`` (DPPO floor, 0.1), and also
writes

- ``ACTION_CHAIN  [..., K+1, n, A]``: ``x_K, ..., x_0`` (chain index 0 is the initial noise, the last
  entry is the chunk);
- ``ACTION_CHAIN_LOG_PROB [..., K, n]``: per-step, **per-chunk-step** Gaussian log-densities, summed
  over the action dims ``A`` only, so that a loss can keep the executed prefix of the chunk and
  choose a sum or a mean (DPPO averages, RLinf sums);
- ``ACTION_NOISE [..., n, A]``: ``x_K``.

:meth:`chain_log_prob` recomputes the same numbers, differentiably, from ``cond`` and a stored chain
(``steps=slice(K - K', None)`` keeps only the last ``K'`` denoising steps, DPPO's fine-tuned ones);
:meth:`chain_dist` returns the per-step ``Normal`` (entropy, KL). Sampling itself runs under
``torch.no_grad``. The network has no dropout by default, which keeps the first PPO ratio at 1.
:class:`ChainActor` is the rollout sampler of DPPO (a frozen copy runs the early denoising steps); it
drives an actor through its public sampling API (:meth:`~_ChunkActor.denoise`,
:meth:`~_ChunkActor.transition`, :meth:`~_ChunkActor.sampling_grid`).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> from stemvla.modules.actors import DiTActor
    >>> actor = DiTActor(cond_dim=16, chunk_len=4, num_cond_tokens=3, hidden_dim=32, depth=1)
    >>> td = TensorDict({keys.LATENT_ACTION: torch.randn(2, 3, 16)}, batch_size=[2])
    >>> actor(td, seed=0)[keys.ACTION_CHUNK].shape
    torch.Size([2, 4, 7])
    >>> rl = actor.get_new_version(return_chain=True)
    >>> out = rl(td, seed=0)
    >>> out[keys.ACTION_CHAIN].shape, out[keys.ACTION_CHAIN_LOG_PROB].shape
    (torch.Size([2, 11, 4, 7]), torch.Size([2, 10, 4]))
    >>> lp = rl.chain_log_prob(td[keys.LATENT_ACTION], out[keys.ACTION_CHAIN])
    >>> bool(torch.allclose(lp, out[keys.ACTION_CHAIN_LOG_PROB], atol=1e-4))
    True
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from stemvla import keys as K
from stemvla._checks import StemVLAInputError, check_tensor, check_value
from stemvla.modules.dit import ChunkDiT
from stemvla.modules.noise_schedule import (
    BETA_SCHEDULES,
    FLOW_NOISE_METHODS,
    TIMESTEP_SPACINGS,
    alphas_cumprod,
    ddim_coefficients,
    ddim_timesteps,
    flow_sde_sigma,
    flow_time_grid,
)

__all__ = ["ActorKeys", "ChainActor", "DiTActor", "FlowMatchingActor", "gaussian_log_prob"]

NestedKey = str | tuple[str, ...]
Steps = slice | Sequence[int] | None
Grid = dict[str, torch.Tensor]

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_log_prob(x: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Elementwise ``log N(x; loc, scale^2)`` (the one formula used for sampling and re-evaluation).

    Example:
        >>> round(float(gaussian_log_prob(torch.zeros(()), torch.zeros(()), torch.ones(()))), 4)
        -0.9189
    """
    return -((x - loc) ** 2) / (2 * scale**2) - torch.log(scale) - _LOG_SQRT_2PI


@dataclass
class ActorKeys:
    """Tensordict keys of an actor; pass an instance or a dict of overrides as ``keys=``.

    Example:
        >>> ActorKeys(condition="cond").chunk
        ('vla_action', 'chunk')
    """

    condition: NestedKey = K.LATENT_ACTION
    chunk: NestedKey = K.ACTION_CHUNK
    chain: NestedKey = K.ACTION_CHAIN
    chain_log_prob: NestedKey = K.ACTION_CHAIN_LOG_PROB
    noise: NestedKey = K.ACTION_NOISE


class _ChunkActor(TensorDictModuleBase):
    """Shared machinery: keys, input checks, the sampling loop, chain log-probabilities."""

    net: ChunkDiT

    def __init__(
        self,
        cond_dim: int,
        chunk_len: int,
        action_dim: int,
        num_cond_tokens: int,
        *,
        hidden_dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float,
        dropout: float,
        adaln: bool,
        num_inference_steps: int,
        clip_sample: float | None,
        return_chain: bool,
        min_std: float,
        noise_clip: float | None,
        keys: ActorKeys | Mapping[str, NestedKey] | None,
    ) -> None:
        super().__init__()
        self.net = ChunkDiT(
            action_dim,
            chunk_len,
            cond_dim,
            num_cond_tokens,
            hidden_dim=hidden_dim,
            depth=depth,
            num_heads=num_heads,
            mlp_ratio=mlp_ratio,
            dropout=dropout,
            adaln=adaln,
        )
        self.cond_dim = cond_dim
        self.chunk_len = chunk_len
        self.action_dim = action_dim
        self.num_cond_tokens = num_cond_tokens
        self.num_inference_steps = int(num_inference_steps)
        self.clip_sample = clip_sample
        self.return_chain = bool(return_chain)
        self.min_std = float(min_std)
        self.noise_clip = noise_clip
        if min_std <= 0:
            raise ValueError(f"min_std must be > 0 (the RL std floor), got {min_std}")
        if keys is None:
            keys = ActorKeys()
        elif isinstance(keys, Mapping):
            keys = ActorKeys(**keys)
        self.keys = dataclasses.replace(keys)
        self._update_keys()

    # ------------------------------------------------------------------ keys
    def _update_keys(self) -> None:
        self.in_keys = [self.keys.condition]
        out = [self.keys.chunk]
        if self.return_chain:
            out += [self.keys.chain, self.keys.chain_log_prob, self.keys.noise]
        self.out_keys = out

    def set_keys(self, **kwargs: NestedKey) -> None:
        """Change tensordict keys in place (names of :class:`ActorKeys`); ``None`` resets to default.

        Example:
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> actor.set_keys(chunk="my_chunk"); actor.out_keys
            ['my_chunk']
        """
        fields = {f.name for f in dataclasses.fields(ActorKeys)}
        for name, value in kwargs.items():
            if name not in fields:
                raise ValueError(f"{name!r} is not an actor key; accepted keys are {sorted(fields)}")
            setattr(self.keys, name, getattr(ActorKeys(), name) if value is None else value)
        self._update_keys()

    _RUNTIME = ("return_chain", "num_inference_steps", "min_std", "noise_clip", "clip_sample")

    def get_new_version(self, **kwargs: object) -> _ChunkActor:
        """Shallow copy that shares ``net`` (and the schedule) with changed runtime settings.

        Accepted: ``return_chain``, ``num_inference_steps``, ``min_std``, ``noise_clip``,
        ``clip_sample``, ``keys`` and the subclass's sampling options (``eta``/``rl_eta`` for the DiT,
        ``noise_method``/``noise_std``/``noise_level`` for the flow actor).

        Example:
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> rl = actor.get_new_version(return_chain=True)
            >>> rl.net is actor.net, len(rl.out_keys), len(actor.out_keys)
            (True, 4, 1)
        """
        allowed = set(self._RUNTIME) | set(self._EXTRA_RUNTIME) | {"keys"}
        bad = set(kwargs) - allowed
        if bad:
            raise ValueError(f"get_new_version: unknown settings {sorted(bad)}; accepted {sorted(allowed)}")
        new = copy.copy(self)
        for attr in ("_modules", "_parameters", "_buffers", "_forward_hooks", "_forward_pre_hooks"):
            new.__dict__[attr] = copy.copy(self.__dict__[attr])
        new.keys = dataclasses.replace(self.keys)
        for name, value in kwargs.items():
            if name == "keys":
                value = ActorKeys(**value) if isinstance(value, Mapping) else dataclasses.replace(value)
            setattr(new, name, value)
        new._validate()
        new._update_keys()
        return new

    _EXTRA_RUNTIME: tuple[str, ...] = ()

    def _validate(self) -> None:
        if self.min_std <= 0:
            raise ValueError(f"min_std must be > 0 (the RL std floor), got {self.min_std}")
        if self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1, got {self.num_inference_steps}")

    # ---------------------------------------------------------------- checks
    @property
    def _name(self) -> str:
        return type(self).__name__

    def _check_cond(self, cond: torch.Tensor, key: NestedKey | None = None) -> torch.Tensor:
        return check_value(
            cond,
            self.keys.condition if key is None else key,
            trailing_shape=(self.num_cond_tokens, self.cond_dim),
            floating=True,
            module=self._name,
        )

    def _check_chain(self, cond: torch.Tensor, chain: torch.Tensor) -> torch.Tensor:
        chain = check_value(
            chain,
            self.keys.chain,
            trailing_shape=(self.num_inference_steps + 1, self.chunk_len, self.action_dim),
            floating=True,
            module=self._name,
        )
        if chain.shape[:-3] != cond.shape[:-2]:
            raise StemVLAInputError(
                f"{self._name}: input {self.keys.chain!r} has batch dims {list(chain.shape[:-3])}, expected "
                f"those of {self.keys.condition!r}: {list(cond.shape[:-2])}"
            )
        return chain

    # ------------------------------------------------------ subclass hooks
    def sampling_grid(self, rl: bool, device: torch.device, dtype: torch.dtype) -> Grid:
        """The per-step coefficients :meth:`transition` reads (``rl``: the RL transitions' stds).

        Example:
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> actor.sampling_grid(True, torch.device("cpu"), torch.float32)["t"].shape
            torch.Size([10])
        """
        raise NotImplementedError

    def _transition(
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, grid: Grid
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def transition(
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, grid: Grid, *, x0_clip: float | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of ``x_{k+1} | x_k``; ``x [M, n, A]``, ``k [M]`` long, ``cond [M, q, D]``,
        ``grid`` from :meth:`sampling_grid`. ``x0_clip`` applies to the flow actor only (see
        :meth:`FlowMatchingActor.transition`); the DiT clamps its ``x0`` estimate with ``clip_sample``.

        Example:
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> grid = actor.sampling_grid(True, torch.device("cpu"), torch.float32)
            >>> loc, scale = actor.transition(torch.randn(3, 2, 7), torch.zeros(3, dtype=torch.long),
            ...                               torch.randn(3, 1, 8), grid)
            >>> loc.shape, float(scale.min())
            (torch.Size([3, 2, 7]), 0.10000000149011612)
        """
        return self._transition(x, k, cond, grid)

    def _deterministic(self) -> bool:
        """True when plain (non-RL) sampling injects no noise after ``x_K``."""
        raise NotImplementedError

    # -------------------------------------------------------------- sampling
    @staticmethod
    def _randn(
        shape: tuple[int, ...], generator: torch.Generator | None, device: torch.device, dtype: torch.dtype
    ) -> torch.Tensor:
        if generator is None:
            return torch.randn(shape, device=device, dtype=dtype)
        return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype).to(device)

    def _flat_cond(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Size, torch.dtype]:
        """``cond [..., q, D]`` -> ``(cond [M, q, D], lead dims, sampling dtype)`` (float64 stays)."""
        cond = self._check_cond(cond)
        dtype = torch.float64 if cond.dtype == torch.float64 else torch.float32
        return cond.reshape(-1, self.num_cond_tokens, self.cond_dim), cond.shape[:-2], dtype

    def _draw(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        k: int,
        *,
        explore: bool,
        generator: torch.Generator | None,
        dtype: torch.dtype,
    ) -> torch.Tensor:
        """``x_{k+1}``: ``loc``, or with ``explore`` ``loc + scale * z`` (``z`` clamped to
        ``noise_clip``); the last step is clamped to ``clip_sample``."""
        x = loc
        if explore:
            z = self._randn(tuple(loc.shape), generator, loc.device, dtype)
            if self.noise_clip is not None:
                z = z.clamp(-self.noise_clip, self.noise_clip)
            x = loc + scale * z
        if k == self.num_inference_steps - 1 and self.clip_sample is not None:
            x = x.clamp(-self.clip_sample, self.clip_sample)
        return x

    @staticmethod
    def _chain_output(
        chain: list[torch.Tensor], log_probs: list[torch.Tensor], lead: torch.Size, rl: bool
    ) -> dict[str, torch.Tensor]:
        """``{"chunk"}`` and, with ``rl``, ``"chain"``, ``"chain_log_prob"``, ``"noise"`` in ``lead`` shape."""
        n, a = chain[0].shape[-2:]
        out = {"chunk": chain[-1].reshape(*lead, n, a)}
        if rl:
            out["chain"] = torch.stack(chain, dim=1).reshape(*lead, len(chain), n, a)
            out["chain_log_prob"] = torch.stack(log_probs, dim=1).reshape(*lead, len(log_probs), n)
            out["noise"] = chain[0].reshape(*lead, n, a)
        return out

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        *,
        return_chain: bool | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        noise: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Sample a chunk from ``cond [..., q, D]`` (tensor level, no tensordict).

        Returns a dict with ``"chunk" [..., n, A]`` and, with ``return_chain``, ``"chain"``,
        ``"chain_log_prob"`` and ``"noise"`` (shapes in the module docstring). ``seed`` makes a fresh
        CPU generator (results then do not depend on the device's RNG); ``noise`` fixes ``x_K``.

        Example:
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> a = actor.sample(torch.randn(3, 1, 8), seed=1)["chunk"]
            >>> b = actor.sample(torch.randn(3, 1, 8), seed=1)["chunk"]
            >>> a.shape, bool((a == b).all())
            (torch.Size([3, 2, 7]), True)
        """
        rl = self.return_chain if return_chain is None else bool(return_chain)
        explore = not (not rl and self._deterministic())
        return self.denoise(cond, rl=rl, explore=explore, generator=generator, seed=seed, noise=noise)

    @torch.no_grad()
    def denoise(
        self,
        cond: torch.Tensor,
        *,
        rl: bool,
        explore: bool | Callable[[int], bool] = True,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        noise: torch.Tensor | None = None,
        step_actor: Callable[[int], _ChunkActor] | None = None,
        x0_clip: float | None = None,
    ) -> dict[str, torch.Tensor]:
        """The sampling loop behind :meth:`sample`, open to RL samplers such as :class:`ChainActor`.

        Runs ``x_K -> ... -> x_0``: step ``k`` takes its ``(loc, scale)`` from
        ``step_actor(k).transition`` (default: this actor; each actor with its own
        :meth:`sampling_grid`), draws with this actor's noise clamps, and injects noise where
        ``explore`` (a bool or a per-step ``explore(k)``) is true. ``rl`` selects the RL transitions and
        adds the chain entries to the output (as :meth:`sample` with ``return_chain``).

        Example:
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> cond = torch.randn(3, 1, 8)
            >>> out = actor.denoise(cond, rl=True, seed=0)
            >>> ref = actor.sample(cond, return_chain=True, seed=0)
            >>> bool((out["chain"] == ref["chain"]).all()), out["chain_log_prob"].shape
            (True, torch.Size([3, 10, 2]))
        """
        c, lead, dtype = self._flat_cond(cond)
        if seed is not None:
            generator = torch.Generator().manual_seed(int(seed))
        n, a, m, device = self.chunk_len, self.action_dim, c.shape[0], c.device
        if noise is None:
            x = self._randn((m, n, a), generator, device, dtype)
        else:
            noise = check_value(
                noise, self.keys.noise, trailing_shape=(n, a), floating=True, module=self._name
            )
            x = noise.to(device=device, dtype=dtype).expand(*lead, n, a).reshape(m, n, a)
        grids: dict[int, Grid] = {}
        chain, log_probs = [x], []
        for k in range(self.num_inference_steps):
            src = self if step_actor is None else step_actor(k)
            if id(src) not in grids:
                grids[id(src)] = src.sampling_grid(rl, device, dtype)
            kk = torch.full((m,), k, dtype=torch.long, device=device)
            loc, scale = src.transition(x, kk, c, grids[id(src)], x0_clip=x0_clip)
            step_explore = explore(k) if callable(explore) else bool(explore)
            x = self._draw(loc, scale, k, explore=step_explore, generator=generator, dtype=dtype)
            if rl:
                log_probs.append(gaussian_log_prob(x, loc, scale).sum(-1))
            chain.append(x)
        return self._chain_output(chain, log_probs, lead, rl)

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        return_chain: bool | None = None,
    ) -> TensorDictBase:
        """Read the condition, sample, write the chunk (and the chain entries in RL mode)."""
        cond = check_tensor(
            tensordict,
            self.keys.condition,
            trailing_shape=(self.num_cond_tokens, self.cond_dim),
            floating=True,
            module=self._name,
        )
        out = self.sample(cond, return_chain=return_chain, generator=generator, seed=seed)
        tensordict.set(self.keys.chunk, out["chunk"])
        if "chain" in out:
            tensordict.set(self.keys.chain, out["chain"])
            tensordict.set(self.keys.chain_log_prob, out["chain_log_prob"])
            tensordict.set(self.keys.noise, out["noise"])
        return tensordict

    # ------------------------------------------------------------ log-probs
    def _step_indices(self, steps: Steps, device: torch.device) -> torch.Tensor:
        idx = list(range(self.num_inference_steps))
        if steps is None:
            chosen = idx
        elif isinstance(steps, slice):
            chosen = idx[steps]
        else:
            chosen = [idx[int(s)] for s in steps]
        if not chosen:
            raise ValueError(f"{self._name}: steps={steps!r} selects no denoising step")
        return torch.tensor(chosen, dtype=torch.long, device=device)

    def chain_dist(
        self, cond: torch.Tensor, chain: torch.Tensor, *, steps: Steps = None
    ) -> torch.distributions.Normal:
        """Per-step Gaussians of the RL sampler given a stored chain, ``batch_shape [..., K', n, A]``.

        ``steps`` indexes denoising transitions ``k`` (``x_k -> x_{k+1}`` in chain order; ``k=K-1``
        produces the chunk): ``None`` (all), a ``slice`` such as ``slice(-3, None)`` or a list of ints.
        Differentiable in the parameters and ``cond``; the chain itself is treated as data.

        Example:
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1, return_chain=True)
            >>> cond = torch.randn(3, 1, 8)
            >>> chain = actor.sample(cond, seed=0)["chain"]
            >>> d = actor.chain_dist(cond, chain, steps=slice(-2, None))
            >>> d.loc.shape, float(d.scale.min())
            (torch.Size([3, 2, 2, 7]), 0.10000000149011612)
        """
        dist, _ = self.chain_dist_and_target(cond, chain, steps=steps)
        return dist

    def chain_dist_and_target(
        self, cond: torch.Tensor, chain: torch.Tensor, *, steps: Steps = None, x0_clip: float | None = None
    ) -> tuple[torch.distributions.Normal, torch.Tensor]:
        """:meth:`chain_dist` and the stored targets ``x_{k+1}`` (``[..., K', n, A]``); ``x0_clip`` as
        in :meth:`transition` (an RL loss passes its sampler's).

        Example:
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> cond = torch.randn(3, 1, 8)
            >>> chain = actor.sample(cond, return_chain=True, seed=0)["chain"]
            >>> dist, target = actor.chain_dist_and_target(cond, chain, steps=[9], x0_clip=1.0)
            >>> dist.loc.shape, bool((target == chain[:, -1:]).all())
            (torch.Size([3, 1, 2, 7]), True)
        """
        cond = self._check_cond(cond)
        chain = self._check_chain(cond, chain)
        lead = cond.shape[:-2]
        n, a, q, d = self.chunk_len, self.action_dim, self.num_cond_tokens, self.cond_dim
        dtype = chain.dtype if chain.dtype in (torch.float32, torch.float64) else torch.float32
        chain = chain.to(dtype)
        idx = self._step_indices(steps, chain.device)
        kp = idx.numel()
        x_in = chain.index_select(-3, idx)  # [..., K', n, A]
        x_out = chain.index_select(-3, idx + 1)
        c = cond.unsqueeze(-3).expand(*lead, kp, q, d).reshape(-1, q, d)
        kk = idx.expand(*lead, kp).reshape(-1)
        grid = self.sampling_grid(True, chain.device, dtype)
        loc, scale = self.transition(x_in.reshape(-1, n, a), kk, c, grid, x0_clip=x0_clip)
        loc = loc.reshape(*lead, kp, n, a)
        scale = scale.reshape(*lead, kp, n, a)
        return torch.distributions.Normal(loc, scale, validate_args=False), x_out

    def chain_log_prob(self, cond: torch.Tensor, chain: torch.Tensor, *, steps: Steps = None) -> torch.Tensor:
        """Per-step, per-chunk-step log-probs ``[..., K', n]`` of a stored chain (summed over ``A``).

        Equals the ``ACTION_CHAIN_LOG_PROB`` written while sampling (up to float round-off) as long as
        parameters and the RL settings are unchanged, so ``exp(new - old)`` is the PPO ratio.

        Example:
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1, return_chain=True)
            >>> cond = torch.randn(3, 1, 8)
            >>> out = actor.sample(cond, seed=0)
            >>> lp = actor.chain_log_prob(cond, out["chain"])
            >>> lp.shape, bool(torch.allclose(lp, out["chain_log_prob"], atol=1e-4))
            (torch.Size([3, 10, 2]), True)
        """
        dist, x_out = self.chain_dist_and_target(cond, chain, steps=steps)
        return gaussian_log_prob(x_out, dist.loc, dist.scale).sum(-1)

    def log_prob(self, tensordict: TensorDictBase, *, steps: Steps = None) -> torch.Tensor:
        """:meth:`chain_log_prob` reading the condition and chain keys from ``tensordict``.

        Example:
            >>> from tensordict import TensorDict
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1, return_chain=True)
            >>> td = actor(TensorDict({("latent", "action"): torch.randn(4, 1, 8)}, [4]), seed=0)
            >>> actor.log_prob(td, steps=[9]).shape
            torch.Size([4, 1, 2])
        """
        cond = check_tensor(tensordict, self.keys.condition, floating=True, module=self._name)
        chain = check_tensor(tensordict, self.keys.chain, floating=True, module=self._name)
        return self.chain_log_prob(cond, chain, steps=steps)


class DiTActor(_ChunkActor):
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


class FlowMatchingActor(_ChunkActor):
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
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, grid: Grid, *, x0_clip: float | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`_ChunkActor.transition`; with ``x0_clip`` the predicted action ``x_t - t v`` is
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


# --------------------------------------------------------------------------------------------------
# RL sampler: frozen early steps + fine-tuned last steps (DPPO)
# --------------------------------------------------------------------------------------------------
class ChainActor(TensorDictModuleBase):
    """RL sampler over a chunk actor: the first ``K - ft_steps`` denoising steps run a frozen copy.

    Always writes the chain entries (``ACTION_CHAIN``, ``ACTION_CHAIN_LOG_PROB``, ``ACTION_NOISE``) with
    the RL transitions (std floored at the actor's ``min_std``), like ``actor.get_new_version(
    return_chain=True)``; ``deterministic=True`` is the greedy policy, the actor's standard inference
    sampler: ``x_K ~ N(0, I)``, then the transition means (DDIM ``eta=0`` for the DiT, the Euler ODE for
    the flow actor); it writes only the chunk. Pass ``seed`` for a reproducible draw of ``x_K``.

    The frozen copy is a ``deepcopy`` taken at construction (``requires_grad=False``); ``actor`` itself
    is shared, not copied, so the optimizer and the policy see the same parameters.

    Args:
        actor: a :class:`DiTActor` or :class:`FlowMatchingActor`.
        ft_steps: fine-tuned (last) denoising steps ``K'``; ``None`` or ``K`` = all (no frozen copy).

    Keyword Args:
        deterministic: default sampling mode (see :meth:`greedy`).
        x0_clip: flow actor only, see :meth:`FlowMatchingActor.transition` (pass the same value to
            the loss).
        explore_frozen: inject the exploration noise in the frozen steps too (DPPO, the default).
            ``False``: the frozen steps follow their transition means (for the flow actor and a DDIM
            ``rl_eta=0`` the greedy sampler's own path) and only the fine-tuned steps explore, so the
            rollouts the loss learns from start where the greedy policy's last steps start. Their
            recorded log-probs are then those of the mean (unused by the loss).

    Example:
        >>> import torch
        >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
        >>> rl = ChainActor(actor, ft_steps=3)
        >>> out = rl.sample(torch.randn(4, 1, 8), seed=0)
        >>> out["chain"].shape, any(p.requires_grad for p in rl.frozen.parameters())
        (torch.Size([4, 11, 2, 7]), False)
    """

    def __init__(
        self,
        actor: _ChunkActor,
        ft_steps: int | None = None,
        *,
        deterministic: bool = False,
        x0_clip: float | None = None,
        explore_frozen: bool = True,
    ) -> None:
        super().__init__()
        self.deterministic = bool(deterministic)
        self.x0_clip = x0_clip
        self.explore_frozen = bool(explore_frozen)
        if not isinstance(actor, _ChunkActor):
            raise TypeError(f"ChainActor needs a DiTActor or FlowMatchingActor, got {type(actor).__name__}")
        total = actor.num_inference_steps
        ft = total if ft_steps is None else int(ft_steps)
        if not 1 <= ft <= total:
            raise ValueError(
                f"ft_steps must be in [1, {total}] (the actor's denoising steps), got {ft_steps}"
            )
        self.actor = actor
        self.ft_steps = ft
        self.frozen: _ChunkActor | None = None
        if ft < total:
            frozen = copy.deepcopy(actor)
            frozen.requires_grad_(False)
            frozen.eval()
            self.frozen = frozen
        k = actor.keys
        self.in_keys = [k.condition]
        self.out_keys = [k.chunk, k.chain, k.chain_log_prob, k.noise]

    def greedy(self) -> ChainActor:
        """A shallow copy (same actor and frozen copy) that samples deterministically by default.

        Example:
            >>> rl = ChainActor(FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1))
            >>> g = rl.greedy()
            >>> g.actor is rl.actor, g.out_keys
            (True, [('vla_action', 'chunk')])
        """
        new = copy.copy(self)
        new._modules = dict(self._modules)
        new.deterministic = True
        new.out_keys = [self.actor.keys.chunk]
        return new

    @property
    def first_ft_step(self) -> int:
        """Index ``k`` of the first fine-tuned transition (``K - K'``)."""
        return self.actor.num_inference_steps - self.ft_steps

    def train(self, mode: bool = True) -> ChainActor:
        super().train(mode)
        if self.frozen is not None:
            self.frozen.eval()
        return self

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        *,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """Tensor-level sampling; returns ``"chunk"`` and (if not deterministic) the chain entries."""
        first = self.first_ft_step

        def step_actor(k: int) -> _ChunkActor:
            return self.frozen if (self.frozen is not None and k < first) else self.actor

        def explore(k: int) -> bool:
            return not (deterministic or (k < first and not self.explore_frozen))

        return self.actor.denoise(
            cond,
            rl=not deterministic,
            explore=explore,
            generator=generator,
            seed=seed,
            step_actor=step_actor,
            x0_clip=self.x0_clip,
        )

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        deterministic: bool | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ) -> TensorDictBase:
        deterministic = self.deterministic if deterministic is None else bool(deterministic)
        k = self.actor.keys
        cond = check_tensor(tensordict, k.condition, floating=True, module=type(self).__name__)
        out = self.sample(cond, deterministic=deterministic, generator=generator, seed=seed)
        tensordict.set(k.chunk, out["chunk"])
        if not deterministic:
            tensordict.set(k.chain, out["chain"])
            tensordict.set(k.chain_log_prob, out["chain_log_prob"])
            tensordict.set(k.noise, out["noise"])
        return tensordict
