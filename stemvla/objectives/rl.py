"""On-policy RL over the denoising chain: DPPO-style PPO for the DiT and flow actors.

Each chunk decision is the last transition of an inner MDP, the denoising chain ``x_K -> ... -> x_0``
written by the actor in RL mode (``ACTION_CHAIN``, ``ACTION_CHAIN_LOG_PROB``). Following DPPO
(Ren et al., 2024):

- **fine-tuned steps** ``K' = ft_steps``: only the last ``K'`` transitions enter the loss; with
  ``K' < K`` the first ``K - K'`` run a frozen copy of the base actor
  (:class:`~stemvla.modules.actors.ChainActor`);
- per (decision, fine-tuned step) the log-prob is the Gaussian density of the transition **averaged
  over the executed prefix of the chunk** (and over the action dims, ``log_prob_reduction="mean"``);
- every denoising step of a decision shares that decision's advantage (optionally discounted by
  ``gamma_denoising ** (K' - 1 - i)``); the clipped PPO ratio is taken per (decision, step)
  (``ratio_level="step"``, DPPO) or once per decision on the step-mean log-prob
  (``ratio_level="chain"``, ReinFlow's normalized joint log-prob);
- a small clip range (``clip_epsilon=0.01``, optionally interpolated from ``clip_epsilon_base`` at the
  noisiest fine-tuned step, DPPO's exponential schedule); the std floor is the actor's ``min_std``.

The critic (:class:`~stemvla.modules.critic.ValueHead`) reads the **detached** backbone latents;
:func:`add_values` + torchrl's :class:`~torchrl.objectives.value.GAE` give chunk-level advantages,
:func:`group_advantage` the critic-free GRPO ones (torchrl ``MCAdvantage``).

The flow actor uses the same loss: its RL transitions are ReinFlow's fixed-std Euler steps
(``noise_method="fixed"``) or Flow-SDE (``"sde"``); see :class:`~stemvla.modules.actors.FlowMatchingActor`.

Example:
    >>> import torch
    >>> from stemvla import make_stemvla
    >>> from stemvla.modules.critic import ValueHead
    >>> from stemvla.modules.actors import ChainActor
    >>> from stemvla.objectives.rl import DenoisingPPOLoss
    >>> from stemvla.synthetic import synthetic_batch
    >>> policy = make_stemvla("tiny", use_history=False, use_fsgwp=False, use_pixel_head=False)
    >>> rollout = policy.with_actor(ChainActor(policy.actor, ft_steps=5))
    >>> td = rollout(synthetic_batch(policy.config, batch_size=4), seed=0)
    >>> td["advantage"] = torch.randn(4, 1); td["value_target"] = torch.rand(4, 1)
    >>> loss = DenoisingPPOLoss(policy, ValueHead.for_policy(policy), ft_steps=5)
    >>> out = loss(td)
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_critic', 'loss_entropy', 'loss_objective']
    >>> abs(float(out["ratio"]) - 1) < 1e-5
    True
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives.common import LossModule

from stemvla import keys as K
from stemvla._checks import StemVLAInputError, check_tensor
from stemvla.keys import ADVANTAGE, EXEC_MASK, VALUE, VALUE_TARGET
from stemvla.modules.actors import ChainActor, ChunkActor, gaussian_log_prob  # ChainActor: re-exported

__all__ = [
    "ChainActor",
    "DenoisingPPOLoss",
    "EXEC_MASK",
    "add_values",
    "encode_latents",
    "group_advantage",
]


# --------------------------------------------------------------------------------------------------
# Latents and values
# --------------------------------------------------------------------------------------------------
def _flat_chunks(td: TensorDictBase, chunk_size: int) -> Iterator[tuple[int, TensorDictBase]]:
    flat = td.reshape(-1)
    for start in range(0, flat.shape[0], chunk_size):
        yield start, flat[start : start + chunk_size]


@torch.no_grad()
def encode_latents(
    policy: nn.Module, td: TensorDictBase, *, key: NestedKey = K.LATENT_ACTION, chunk_size: int = 512
) -> torch.Tensor:
    """``policy.encode`` over any batch shape, in chunks, without grad; returns ``[*td.batch_size, q, D]``.

    Example:
        >>> from stemvla import make_stemvla
        >>> from stemvla.synthetic import synthetic_batch
        >>> policy = make_stemvla("tiny", use_history=False)
        >>> encode_latents(policy, synthetic_batch(policy.config, 3)).shape
        torch.Size([3, 2, 32])
    """
    parts = [policy.encode(part).get(key) for _, part in _flat_chunks(td, chunk_size)]
    lat = torch.cat(parts, 0)
    return lat.reshape(*td.batch_size, *lat.shape[1:])


@torch.no_grad()
def add_values(
    td: TensorDictBase,
    policy: nn.Module,
    critic: nn.Module | None = None,
    *,
    latent_key: NestedKey = K.LATENT_ACTION,
    value_key: NestedKey = VALUE,
    chunk_size: int = 512,
) -> TensorDictBase:
    """Write the detached latents of ``td`` (for the loss) and, with a critic, ``state_value`` for
    ``td`` and ``td["next"]`` (for torchrl's ``GAE(value_network=None)``). In place; returns ``td``.

    Example:
        >>> import torch
        >>> from stemvla import make_stemvla
        >>> from stemvla.modules.critic import ValueHead
        >>> from stemvla.synthetic import synthetic_batch
        >>> policy = make_stemvla("tiny", use_history=False)
        >>> td = synthetic_batch(policy.config, 3)
        >>> td["next"] = td.select(*[k for k in td.keys() if k != "next"]).clone()
        >>> add_values(td, policy, ValueHead.for_policy(policy))["next", "state_value"].shape
        torch.Size([3, 1])
    """
    lat = encode_latents(policy, td, key=latent_key, chunk_size=chunk_size)
    td.set(latent_key, lat)
    if critic is not None:
        td.set(value_key, critic(td.select(*critic.in_keys)).get(value_key))
        nxt = td.get("next")
        nxt_lat = encode_latents(policy, nxt, key=latent_key, chunk_size=chunk_size)
        probe = nxt.select(*[k for k in critic.in_keys if k != latent_key]).clone(False)
        probe.set(latent_key, nxt_lat)
        td.set(("next", value_key), critic(probe).get(value_key))
    return td


def _continues(tail: TensorDictBase, row: TensorDictBase, step_key: NestedKey) -> bool:
    """Whether ``row`` is the next part of the episode that ``tail`` cut off (by the step counter)."""
    if step_key not in tail.keys(include_nested=True):
        return True
    return int(row.get(step_key)[0].reshape(-1)[0]) == int(tail.get(step_key)[-1].reshape(-1)[0]) + 1


def group_advantage(
    batch: TensorDictBase,
    mc_advantage: nn.Module,
    *,
    done_key: NestedKey = ("next", "done"),
    step_key: NestedKey = "step_count",
    tails: dict[int, TensorDictBase] | None = None,
) -> TensorDictBase | None:
    """Critic-free (GRPO) advantages: feed each **complete** trajectory of a ``[N, T]`` collector batch
    to a torchrl ``MCAdvantage`` (its group queues persist across calls); returns the flat ``[M]``
    tensordict of the groups completed so far (``None`` if none). Without ``tails`` unfinished tails
    are dropped, and so are heads that started in an earlier batch (``step_key`` > 0 at their first
    step, if present). With a ``tails`` dict (kept by the caller between batches) row ``i``'s unfinished
    tail waits in ``tails[i]`` and is joined to the start of row ``i`` of the next batch, so episodes
    longer than a batch are not lost (LIBERO: an episode is about one batch long); a tail whose
    ``step_key`` the next row does not continue (its env was rebuilt or reset) is dropped.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives.llm import MCAdvantage
        >>> done = torch.tensor([[False, True, False, True]]).unsqueeze(-1)
        >>> batch = TensorDict({"group_id": torch.tensor([[[3], [3], [3], [3]]]),
        ...     "next": {"done": done, "reward": torch.tensor([[[0.], [0.], [0.], [1.]]])}}, [1, 4])
        >>> mc = MCAdvantage(grpo_size=2, prompt_key="group_id", trajectory_return="sum")
        >>> group_advantage(batch, mc)["advantage"].squeeze(-1)
        tensor([-0.7071, -0.7071,  0.7071,  0.7071])
    """
    if batch.ndim == 1:
        batch = batch.unsqueeze(0)
    rows = batch.reshape(-1, batch.shape[-1])
    done = rows.get(done_key).reshape(*rows.shape, -1).any(-1)
    out = []
    for i in range(rows.shape[0]):
        row, row_done = rows[i], done[i]
        head = tails.pop(i, None) if tails is not None else None
        if head is not None and _continues(head, row, step_key):
            row = torch.cat([head, row], 0)
            row_done = torch.cat([head.get(done_key).reshape(head.shape[0], -1).any(-1), row_done], 0)
        ends = torch.nonzero(row_done).flatten().tolist()
        start = 0
        for end in ends:
            traj = row[start : end + 1]
            start = end + 1
            if step_key in traj.keys(include_nested=True) and int(traj.get(step_key)[0].reshape(-1)[0]) > 0:
                continue  # the episode began before this batch (and before any kept tail)
            res = mc_advantage.inv(traj)
            if res is not None:
                out.append(res)
        if tails is not None and start < row.shape[0]:
            tails[i] = row[start:]
    if not out:
        return None
    return torch.cat([o.reshape(-1) for o in out], 0)


# --------------------------------------------------------------------------------------------------
# The loss
# --------------------------------------------------------------------------------------------------
class DenoisingPPOLoss(LossModule):
    """DPPO-style clipped PPO over the fine-tuned denoising steps, plus a value loss.

    Args:
        policy: a :class:`~stemvla.policy.StemVLAPolicy`; its ``actor`` is the trained actor
            (the one a :class:`ChainActor` wraps).
        critic: a :class:`~stemvla.modules.critic.ValueHead` or ``None`` (GRPO: no ``loss_critic``).

    Keyword Args:
        ft_steps: fine-tuned last denoising steps ``K'`` (default: all).
        num_exec_steps: executed chunk prefix averaged over (default: the whole chunk); an
            ``EXEC_MASK`` entry, when present, further masks episodes that ended inside the chunk.
        clip_epsilon: PPO clip at the last denoising step (DPPO: 0.01).
        clip_epsilon_base: clip at the noisiest fine-tuned step (DPPO: 0.001), exponential schedule
            with rate ``clip_rate`` in between; ``None`` = ``clip_epsilon`` everywhere.
        ratio_level: ``"step"`` (one ratio per decision and denoising step, DPPO) or ``"chain"``.
        log_prob_reduction: ``"mean"`` over executed steps and action dims (DPPO) or ``"sum"``.
        gamma_denoising: advantage weight ``gamma_denoising ** (K' - 1 - i)`` of fine-tuned step ``i``.
        entropy_coeff: weight of ``loss_entropy = -coeff * entropy`` (the DiT's std is fixed by the
            schedule, so the term carries no gradient there; reported for monitoring).
        critic_coeff: weight of ``loss_critic``. loss_critic_type: ``"l2"`` (``0.5 (V - R)^2``),
            ``"smooth_l1"`` or ``"l1"``. clip_value: optional value-clipping range (needs the stored value).
        normalize_advantage: standardize advantages over the batch (default True).
        train_backbone: if False (default), the condition is the stored/detached latent and only the
            actor (and critic) get gradients; if True, the latent is recomputed with grad.
        x0_clip: flow actor: clamp of the predicted action in each transition (see
            :meth:`~stemvla.modules.actors.FlowMatchingActor.transition`); must equal the :class:`ChainActor`'s.
        kl_coeff: weight of ``loss_kl_ref``, the KL of each fine-tuned transition to the same
            transition of a frozen copy of the actor taken at construction (the policy RL starts
            from), averaged like the log-prob; 0 (default) adds no term.

    Example:
        >>> from stemvla import make_stemvla
        >>> loss = DenoisingPPOLoss(make_stemvla("tiny", use_history=False), ft_steps=4, clip_epsilon_base=0.001)
        >>> loss.fine_tuned_steps, [round(c, 4) for c in loss.clip_coefs.tolist()]
        (slice(6, None, None), [0.001, 0.0018, 0.004, 0.01])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys.

        Attributes:
            condition: action latents ``[..., q, D]`` (written by :func:`add_values`; recomputed with
                ``policy.encode`` if absent or if ``train_backbone``).
            chain: ``ACTION_CHAIN [..., K+1, n, A]``. sample_log_prob: ``ACTION_CHAIN_LOG_PROB [..., K, n]``.
            exec_mask: optional bool ``[..., n]``. advantage, value_target, value: as torchrl's GAE.
        """

        condition: NestedKey = K.LATENT_ACTION
        chain: NestedKey = K.ACTION_CHAIN
        sample_log_prob: NestedKey = K.ACTION_CHAIN_LOG_PROB
        exec_mask: NestedKey = EXEC_MASK
        advantage: NestedKey = ADVANTAGE
        value_target: NestedKey = VALUE_TARGET
        value: NestedKey = VALUE

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        policy: nn.Module,
        critic: nn.Module | None = None,
        *,
        ft_steps: int | None = None,
        num_exec_steps: int | None = None,
        clip_epsilon: float = 0.01,
        clip_epsilon_base: float | None = None,
        clip_rate: float = 3.0,
        ratio_level: str = "step",
        log_prob_reduction: str = "mean",
        gamma_denoising: float = 1.0,
        entropy_coeff: float = 0.0,
        critic_coeff: float = 0.5,
        loss_critic_type: str = "l2",
        clip_value: float | None = None,
        normalize_advantage: bool = True,
        train_backbone: bool = False,
        x0_clip: float | None = None,
        kl_coeff: float = 0.0,
    ) -> None:
        super().__init__()
        self.x0_clip = x0_clip
        actor = policy.actor
        if isinstance(actor, ChainActor):
            actor = actor.actor
        if not isinstance(actor, ChunkActor):
            raise TypeError(f"DenoisingPPOLoss needs a DiT or flow actor, got {type(actor).__name__}")
        total = actor.num_inference_steps
        self.ft_steps = total if ft_steps is None else int(ft_steps)
        if not 1 <= self.ft_steps <= total:
            raise ValueError(f"ft_steps must be in [1, {total}], got {ft_steps}")
        n = actor.chunk_len
        self.num_exec_steps = n if num_exec_steps is None else int(num_exec_steps)
        if not 1 <= self.num_exec_steps <= n:
            raise ValueError(f"num_exec_steps must be in [1, {n}] (the chunk length), got {num_exec_steps}")
        if ratio_level not in ("step", "chain"):
            raise ValueError(f"ratio_level must be 'step' or 'chain', got {ratio_level!r}")
        if log_prob_reduction not in ("mean", "sum"):
            raise ValueError(f"log_prob_reduction must be 'mean' or 'sum', got {log_prob_reduction!r}")
        if loss_critic_type not in ("l2", "smooth_l1", "l1"):
            raise ValueError(f"loss_critic_type must be 'l2', 'smooth_l1' or 'l1', got {loss_critic_type!r}")
        if clip_epsilon <= 0:
            raise ValueError(f"clip_epsilon must be > 0, got {clip_epsilon}")
        if kl_coeff < 0:
            raise ValueError(f"kl_coeff must be >= 0, got {kl_coeff}")
        self.policy = policy
        self.actor = actor
        self.critic = critic
        self.ratio_level = ratio_level
        self.log_prob_reduction = log_prob_reduction
        self.loss_critic_type = loss_critic_type
        self.clip_value = clip_value
        self.normalize_advantage = bool(normalize_advantage)
        self.train_backbone = bool(train_backbone)
        self.register_buffer("clip_coefs", self._clip_schedule(clip_epsilon, clip_epsilon_base, clip_rate))
        kp = self.ft_steps
        weights = torch.tensor([gamma_denoising ** (kp - 1 - i) for i in range(kp)], dtype=torch.float32)
        self.register_buffer("step_weights", weights)
        self.register_coeff_buffer("entropy_coeff", float(entropy_coeff))
        self.register_coeff_buffer("critic_coeff", float(critic_coeff))
        self.register_coeff_buffer("kl_coeff", float(kl_coeff))
        # the anchor is frozen at construction: build the loss before a resume loads the RL weights
        self.reference_actor = copy.deepcopy(actor).requires_grad_(False) if kl_coeff > 0 else None
        self._set_in_keys()

    # ------------------------------------------------------------------ setup
    def register_coeff_buffer(self, name: str, value: float) -> None:
        if hasattr(LossModule, "register_coeff_buffer"):
            return LossModule.register_coeff_buffer(self, name, value)
        self.register_buffer(name, torch.tensor(value))  # pragma: no cover

    def _clip_schedule(self, eps: float, base: float | None, rate: float) -> torch.Tensor:
        kp = self.ft_steps
        if base is None or kp == 1:
            return torch.full((kp,), float(eps))
        t = torch.linspace(0, 1, kp, dtype=torch.float64)
        coefs = base + (eps - base) * (torch.exp(rate * t) - 1) / (math.exp(rate) - 1)
        return coefs.float()

    def _set_in_keys(self) -> None:
        tk = self.tensor_keys
        keys = [tk.chain, tk.sample_log_prob, tk.advantage, tk.condition]
        if self.critic is not None:
            keys.append(tk.value_target)
        self._in_keys = keys
        self.out_keys = (
            ["loss_objective", "loss_entropy"]
            + (["loss_kl_ref"] if self.reference_actor is not None else [])
            + (["loss_critic"] if self.critic else [])
        )

    @property
    def in_keys(self) -> list[NestedKey]:
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value: list[NestedKey]) -> None:
        self._in_keys = list(value)

    def _forward_value_estimator_keys(self, **kwargs: object) -> None:
        self._set_in_keys()

    def actor_parameters(self) -> list[nn.Parameter]:
        """Parameters the objective trains: the actor's (plus the encoders' with ``train_backbone``)."""
        mods = [self.policy] if self.train_backbone else [self.actor]
        seen, out = set(), []
        for mod in mods:
            for p in mod.parameters():
                if p.requires_grad and id(p) not in seen:
                    seen.add(id(p))
                    out.append(p)
        if self.critic is not None:
            critic_ids = {id(p) for p in self.critic.parameters()}
            out = [p for p in out if id(p) not in critic_ids]
        return out

    def critic_parameters(self) -> list[nn.Parameter]:
        return [] if self.critic is None else [p for p in self.critic.parameters() if p.requires_grad]

    # -------------------------------------------------------------- pieces
    @property
    def fine_tuned_steps(self) -> slice:
        """The chain transitions that enter the loss, ``slice(K - K', None)``."""
        return slice(self.actor.num_inference_steps - self.ft_steps, None)

    def _condition(self, td: TensorDictBase) -> torch.Tensor:
        key = self.tensor_keys.condition
        if not self.train_backbone and key in td.keys(include_nested=True):
            return check_tensor(td, key, floating=True, module=type(self).__name__).detach()
        flat = td.reshape(-1)
        if self.train_backbone:
            lat = self.policy.encode(flat).get(K.LATENT_ACTION)
        else:
            with torch.no_grad():
                lat = self.policy.encode(flat).get(K.LATENT_ACTION)
        return lat.reshape(*td.batch_size, *lat.shape[1:])

    def _prefix_mask(self, td: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
        n = like.shape[-1]
        mask = torch.zeros(n, dtype=like.dtype, device=like.device)
        mask[: self.num_exec_steps] = 1
        mask = mask.expand(*like.shape[:-2], n)
        if self.tensor_keys.exec_mask in td.keys(include_nested=True):
            mask = mask * td.get(self.tensor_keys.exec_mask).to(like.dtype)
            first = torch.zeros_like(mask)
            first[..., 0] = 1  # the first action of a decision always runs
            mask = torch.where(mask.sum(-1, keepdim=True) > 0, mask, first)
        return mask.unsqueeze(-2)  # [..., 1, n]

    def reduce_log_prob(self, lp: torch.Tensor, td: TensorDictBase) -> torch.Tensor:
        """``[..., K', n]`` per-chunk-step log-probs -> ``[..., K']`` over the executed prefix."""
        mask = self._prefix_mask(td, lp)
        total = (lp * mask).sum(-1)
        if self.log_prob_reduction == "sum":
            return total
        return total / (mask.sum(-1) * self.actor.action_dim)

    def log_prob(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.distributions.Normal]:
        """Differentiable ``[..., K']`` log-probs of the stored chain under the current actor (and dist)."""
        new_lp, dist, _ = self._log_prob_and_condition(td)
        return new_lp, dist

    def _log_prob_and_condition(
        self, td: TensorDictBase
    ) -> tuple[torch.Tensor, torch.distributions.Normal, torch.Tensor]:
        cond = self._condition(td)
        chain = check_tensor(td, self.tensor_keys.chain, floating=True, module=type(self).__name__)
        dist, x_out = self.actor.chain_dist_and_target(
            cond, chain, steps=self.fine_tuned_steps, x0_clip=self.x0_clip
        )
        lp = gaussian_log_prob(x_out, dist.loc, dist.scale).sum(-1)
        return self.reduce_log_prob(lp, td), dist, cond

    def reference_kl(
        self, td: TensorDictBase, dist: torch.distributions.Normal, cond: torch.Tensor
    ) -> torch.Tensor:
        """``[..., K']`` KL of the current fine-tuned transitions to the frozen reference actor's."""
        chain = td.get(self.tensor_keys.chain)
        with torch.no_grad():
            ref, _ = self.reference_actor.chain_dist_and_target(
                cond.detach(), chain, steps=self.fine_tuned_steps, x0_clip=self.x0_clip
            )
        kl = torch.distributions.kl_divergence(dist, torch.distributions.Normal(ref.loc, ref.scale)).sum(-1)
        return self.reduce_log_prob(kl, td)

    def old_log_prob(self, td: TensorDictBase) -> torch.Tensor:
        """The stored (rollout) log-probs, reduced like :meth:`log_prob`."""
        name = type(self).__name__
        stored = check_tensor(td, self.tensor_keys.sample_log_prob, floating=True, module=name)
        total = self.actor.num_inference_steps
        if stored.shape[-2] != total:
            raise StemVLAInputError(
                f"{name}: input {self.tensor_keys.sample_log_prob!r} has {stored.shape[-2]} denoising steps, "
                f"expected the actor's {total}"
            )
        return self.reduce_log_prob(stored[..., self.fine_tuned_steps, :], td)

    def _advantage(self, td: TensorDictBase) -> torch.Tensor:
        name = type(self).__name__
        adv = check_tensor(td, self.tensor_keys.advantage, floating=True, module=name)
        if adv.shape[-1:] != (1,) or adv.shape[:-1] != td.batch_size:
            adv = adv.reshape(*td.batch_size, 1)
        if self.normalize_advantage and adv.numel() > 1:
            adv = (adv - adv.mean()) / adv.std().clamp_min(1e-6)
        return adv

    # ------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = tensordict
        new_lp, dist, cond = self._log_prob_and_condition(td)
        old_lp = self.old_log_prob(td).detach()
        adv = self._advantage(td)  # [..., 1]
        clip = self.clip_coefs
        weights = self.step_weights
        if self.ratio_level == "chain":
            new_lp = new_lp.mean(-1, keepdim=True)
            old_lp = old_lp.mean(-1, keepdim=True)
            clip = clip[-1:]
            weights = weights[-1:]
        log_ratio = new_lp - old_lp
        ratio = log_ratio.exp()
        a = adv * weights
        surr1 = ratio * a
        surr2 = torch.clamp(ratio, 1 - clip, 1 + clip) * a
        loss_obj = -torch.minimum(surr1, surr2).mean()
        with torch.no_grad():
            clip_frac = ((ratio - 1).abs() > clip).float().mean()
            approx_kl = ((ratio - 1) - log_ratio).mean()
        entropy = dist.entropy().mean()
        out = TensorDict(
            {
                "loss_objective": loss_obj,
                "loss_entropy": -self.entropy_coeff * entropy,
                "entropy": entropy.detach(),
                "ratio": ratio.detach().mean(),
                "ratio_dev": (ratio.detach() - 1).abs().max(),
                "clip_fraction": clip_frac,
                "approx_kl": approx_kl,
                "log_prob": new_lp.detach().mean(),
            },
            [],
        )
        if self.reference_actor is not None:
            kl_ref = self.reference_kl(td, dist, cond).mean()
            out.update({"loss_kl_ref": self.kl_coeff * kl_ref, "kl_ref": kl_ref.detach()})
        if self.critic is not None:
            out.update(self._critic_loss(td))
        return out

    def _critic_loss(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        name = type(self).__name__
        target = check_tensor(td, self.tensor_keys.value_target, floating=True, module=name).detach()
        probe = td.select(*[k for k in self.critic.in_keys if k != self.tensor_keys.condition], strict=False)
        probe = probe.clone(False)
        probe.set(self.tensor_keys.condition, self._condition(td).detach())
        value = self.critic(probe).get(self.critic.out_keys[0])
        target = target.reshape(value.shape)
        err = value - target
        if self.loss_critic_type == "l2":
            loss = 0.5 * err.pow(2)
        elif self.loss_critic_type == "smooth_l1":
            loss = nn.functional.smooth_l1_loss(value, target, reduction="none")
        else:
            loss = err.abs()
        if self.clip_value is not None and self.tensor_keys.value in td.keys(include_nested=True):
            old = td.get(self.tensor_keys.value).detach().reshape(value.shape)
            clipped = old + (value - old).clamp(-self.clip_value, self.clip_value)
            loss = torch.maximum(loss, 0.5 * (clipped - target).pow(2))
        with torch.no_grad():
            var = target.var() if target.numel() > 1 else torch.zeros(())
            ev = 1 - (target - value).var() / var.clamp_min(1e-8) if target.numel() > 1 else torch.zeros(())
        return {
            "loss_critic": self.critic_coeff * loss.mean(),
            "value": value.detach().mean(),
            "explained_variance": ev,
        }
