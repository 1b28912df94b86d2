"""Log-probabilities of stored denoising chains, the RL half of :class:`~.base.ChunkActor`.

PPO-style losses re-evaluate the chain a rollout recorded: :meth:`ChainLogProbs.chain_log_prob`
gives the same numbers as those written while sampling, differentiably in the parameters.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from stemvla._checks import StemVLAInputError, check_tensor, check_value
from stemvla.modules.actors.common import ActorKeys, Steps, gaussian_log_prob


class ChainLogProbs:
    """Chain re-evaluation for :class:`~.base.ChunkActor`, which supplies the attributes below,
    ``_check_cond``, :meth:`~.base.ChunkActor.transition` and :meth:`~.base.ChunkActor.sampling_grid`."""

    keys: ActorKeys
    chunk_len: int
    action_dim: int
    num_cond_tokens: int
    cond_dim: int
    num_inference_steps: int
    _name: str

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
            >>> from stemvla.modules.actors import DiTActor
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
            >>> from stemvla.modules.actors import FlowMatchingActor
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
            >>> from stemvla.modules.actors import FlowMatchingActor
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
            >>> from stemvla.modules.actors import DiTActor
            >>> actor = DiTActor(cond_dim=8, chunk_len=2, hidden_dim=16, depth=1, return_chain=True)
            >>> td = actor(TensorDict({("latent", "action"): torch.randn(4, 1, 8)}, [4]), seed=0)
            >>> actor.log_prob(td, steps=[9]).shape
            torch.Size([4, 1, 2])
        """
        cond = check_tensor(tensordict, self.keys.condition, floating=True, module=self._name)
        chain = check_tensor(tensordict, self.keys.chain, floating=True, module=self._name)
        return self.chain_log_prob(cond, chain, steps=steps)
