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
drives an actor through its public sampling API (:meth:`~ChunkActor.denoise`,
:meth:`~ChunkActor.transition`, :meth:`~ChunkActor.sampling_grid`).

Modules: :mod:`.common` (keys, Gaussian log-density), :mod:`.base` (:class:`ChunkActor`, the
sampling loop), :mod:`.log_prob` (chain log-probabilities), :mod:`.diffusion` (:class:`DiTActor`),
:mod:`.flow` (:class:`FlowMatchingActor`), :mod:`.chain` (:class:`ChainActor`).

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

from stemvla.modules.actors.base import ChunkActor
from stemvla.modules.actors.chain import ChainActor
from stemvla.modules.actors.common import ActorKeys, gaussian_log_prob
from stemvla.modules.actors.diffusion import DiTActor
from stemvla.modules.actors.flow import FlowMatchingActor

__all__ = ["ActorKeys", "ChainActor", "ChunkActor", "DiTActor", "FlowMatchingActor", "gaussian_log_prob"]
