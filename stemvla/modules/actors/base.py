"""The actor base class: keys, runtime settings, input checks and the denoising loop.

:class:`ChunkActor` is what a sampler or a loss may rely on; :class:`DiTActor` and
:class:`FlowMatchingActor` fill in its two subclass hooks.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from stemvla._checks import check_tensor, check_value
from stemvla.modules.actors.common import ActorKeys, Grid, NestedKey, gaussian_log_prob
from stemvla.modules.actors.log_prob import ChainLogProbs
from stemvla.modules.dit import ChunkDiT


class ChunkActor(ChainLogProbs, TensorDictModuleBase):
    """Base of the chunk actors: keys, runtime settings, input checks, the denoising loop and (from
    :class:`~.log_prob.ChainLogProbs`) the log-probabilities of stored chains.

    What samplers and losses use: :meth:`sample`, :meth:`forward`, :meth:`denoise` (the loop, with
    per-step actor and exploration choices, for RL samplers such as :class:`~.chain.ChainActor`),
    :meth:`transition` and :meth:`sampling_grid` (one Gaussian step), :meth:`chain_dist`,
    :meth:`chain_dist_and_target`, :meth:`chain_log_prob`, :meth:`log_prob`, :meth:`get_new_version`
    and :meth:`set_keys`. A subclass provides :meth:`sampling_grid`, the step ``_transition`` and
    ``_deterministic`` (whether plain sampling adds no noise after ``x_K``).
    """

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
            >>> from stemvla.modules.actors import FlowMatchingActor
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

    def get_new_version(self, **kwargs: object) -> ChunkActor:
        """Shallow copy that shares ``net`` (and the schedule) with changed runtime settings.

        Accepted: ``return_chain``, ``num_inference_steps``, ``min_std``, ``noise_clip``,
        ``clip_sample``, ``keys`` and the subclass's sampling options (``eta``/``rl_eta`` for the DiT,
        ``noise_method``/``noise_std``/``noise_level`` for the flow actor).

        Example:
            >>> from stemvla.modules.actors import DiTActor
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> rl = actor.get_new_version(return_chain=True)
            >>> rl.net is actor.net, len(rl.out_keys), len(actor.out_keys)
            (True, 4, 1)
        """
        self._check_runtime_names(kwargs, "get_new_version", allow_keys=True)
        new = copy.copy(self)
        for attr in ("_modules", "_parameters", "_buffers", "_forward_hooks", "_forward_pre_hooks"):
            new.__dict__[attr] = copy.copy(self.__dict__[attr])
        new.keys = dataclasses.replace(self.keys)
        keys = kwargs.pop("keys", None)
        if keys is not None:
            new.keys = ActorKeys(**keys) if isinstance(keys, Mapping) else dataclasses.replace(keys)
        new.set_runtime(**kwargs)
        return new

    def set_runtime(self, **settings: object) -> None:
        """Change runtime settings in place (``min_std``, ``num_inference_steps``, the sampler's noise...).

        All settings are checked together; on a bad value nothing is changed.

        Example:
            >>> from stemvla.modules.actors import FlowMatchingActor
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> actor.set_runtime(min_std=0.05, num_inference_steps=2); actor.num_inference_steps
            2
            >>> actor.set_runtime(min_std=0.0)
            Traceback (most recent call last):
            ...
            ValueError: min_std must be > 0 (the RL std floor), got 0.0
            >>> actor.min_std
            0.05
        """
        self._check_runtime_names(settings, "set_runtime", allow_keys=False)
        before = {name: getattr(self, name) for name in settings}
        for name, value in settings.items():
            setattr(self, name, value)
        try:
            self._validate()
        except ValueError:
            for name, value in before.items():
                setattr(self, name, value)
            raise
        self._update_keys()

    def _check_runtime_names(self, settings: Mapping[str, object], caller: str, *, allow_keys: bool) -> None:
        allowed = set(self._RUNTIME) | set(self._EXTRA_RUNTIME) | ({"keys"} if allow_keys else set())
        bad = set(settings) - allowed
        if bad:
            raise ValueError(f"{caller}: unknown settings {sorted(bad)}; accepted {sorted(allowed)}")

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

    # ------------------------------------------------------ subclass hooks
    def sampling_grid(self, rl: bool, device: torch.device, dtype: torch.dtype) -> Grid:
        """The per-step coefficients :meth:`transition` reads (``rl``: the RL transitions' stds).

        Example:
            >>> from stemvla.modules.actors import FlowMatchingActor
            >>> actor = FlowMatchingActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
            >>> actor.sampling_grid(True, torch.device("cpu"), torch.float32)["t"].shape
            torch.Size([10])
        """
        raise NotImplementedError

    def _transition(
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, grid: Grid
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Subclass hook: ``(loc, scale)`` of one step, as :meth:`transition` without ``x0_clip``."""
        raise NotImplementedError

    def transition(
        self,
        x: torch.Tensor,
        k: torch.Tensor,
        cond: torch.Tensor,
        grid: Grid,
        *,
        x0_clip: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of ``x_{k+1} | x_k``; ``x [M, n, A]``, ``k [M]`` long, ``cond [M, q, D]``,
        ``grid`` from :meth:`sampling_grid`. ``x0_clip`` applies to the flow actor only (see
        :meth:`FlowMatchingActor.transition`); the DiT clamps its ``x0`` estimate with ``clip_sample``.

        Example:
            >>> from stemvla.modules.actors import DiTActor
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
            >>> from stemvla.modules.actors import FlowMatchingActor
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
        step_actor: Callable[[int], ChunkActor] | None = None,
        x0_clip: float | None = None,
    ) -> dict[str, torch.Tensor]:
        """The sampling loop behind :meth:`sample`, open to RL samplers such as :class:`ChainActor`.

        Runs ``x_K -> ... -> x_0``: step ``k`` takes its ``(loc, scale)`` from
        ``step_actor(k).transition`` (default: this actor; each actor with its own
        :meth:`sampling_grid`), draws with this actor's noise clamps, and injects noise where
        ``explore`` (a bool or a per-step ``explore(k)``) is true. ``rl`` selects the RL transitions and
        adds the chain entries to the output (as :meth:`sample` with ``return_chain``).

        Example:
            >>> from stemvla.modules.actors import DiTActor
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
