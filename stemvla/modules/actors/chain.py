"""The RL rollout sampler of DPPO: frozen early denoising steps, fine-tuned last steps."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from stemvla._checks import check_tensor
from stemvla.modules.actors.base import ChunkActor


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
        >>> from stemvla.modules.actors import DiTActor
        >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1)
        >>> rl = ChainActor(actor, ft_steps=3)
        >>> out = rl.sample(torch.randn(4, 1, 8), seed=0)
        >>> out["chain"].shape, any(p.requires_grad for p in rl.frozen.parameters())
        (torch.Size([4, 11, 2, 7]), False)
    """

    def __init__(
        self,
        actor: ChunkActor,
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
        if not isinstance(actor, ChunkActor):
            raise TypeError(f"ChainActor needs a DiTActor or FlowMatchingActor, got {type(actor).__name__}")
        total = actor.num_inference_steps
        ft = total if ft_steps is None else int(ft_steps)
        if not 1 <= ft <= total:
            raise ValueError(
                f"ft_steps must be in [1, {total}] (the actor's denoising steps), got {ft_steps}"
            )
        self.actor = actor
        self.ft_steps = ft
        self.frozen: ChunkActor | None = None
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
            >>> from stemvla.modules.actors import FlowMatchingActor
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

        def step_actor(k: int) -> ChunkActor:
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
