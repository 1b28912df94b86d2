"""Executing a policy's action chunk ``("vla_action","chunk")`` ``[n, 7]`` in an env.

Two ways, both torchrl's own machinery with StemVLA's keys and checks:

- :func:`receding_horizon` (evaluation, behaviour cloning rollouts): torchrl's
  ``MultiStepActorWrapper`` caches the chunk and emits one ``"action"`` per env step, re-querying
  the policy every ``replan_interval`` steps and at every episode start (the env needs
  ``InitTracker``; :func:`stemvla.envs.make_libero_env` adds it). The replan interval changes
  success a lot (DESIGN section 6), so it has no default: report it with every result.
- :func:`macro_step` (RL): torchrl's ``MultiAction`` makes one outer env step execute the whole
  chunk, stopping at the first done (LIBERO is done at success); the reward is aggregated over the
  executed steps. The outer action key becomes ``("vla_action","chunk")``.

Gripper convention: LIBERO uses -1 open / +1 close and so do its datasets; the env-side
:class:`stemvla.envs.transforms.GripperAction` snaps the (continuous) gripper value of each
executed action to -1/+1, for both executors, since it sits on the env below them.

Example:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.envs import InitTracker, ToyVLAEnv, TransformedEnv
    >>> env = TransformedEnv(ToyVLAEnv(action_dim=7, state_dim=7), InitTracker())
    >>> chunker = TensorDictModule(lambda s: torch.zeros(*s.shape[:-1], 8, 7),
    ...                            in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")])
    >>> policy = receding_horizon(chunker, replan_interval=4, chunk_size=8)
    >>> env.rollout(6, policy)["action"].shape
    torch.Size([6, 7])
"""

from __future__ import annotations

from typing import Literal

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import MultiAction
from torchrl.modules import MultiStepActorWrapper

from stemvla import keys

__all__ = ["ChunkExecutor", "ChunkPrefix", "macro_step", "receding_horizon"]


class ChunkExecutor(MultiStepActorWrapper):
    """torchrl's ``MultiStepActorWrapper`` that also runs on an unbatched env (one ``LiberoEnv``).

    torchrl 0.15 selects the envs to re-plan with ``tensordict[is_init]``; on an unbatched
    tensordict that is a 0-d boolean index, which tensordict 0.15 mishandles (the entries keep
    their shape under a new batch dim of 1 and the actor's output fails to set). Run those on a
    batch of one instead.

    Example:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> m = TensorDictModule(lambda s: s.new_zeros(*s.shape[:-1], 8, 7), [("observation", "state")],
        ...                      [("vla_action", "chunk")])
        >>> ChunkExecutor(m, replan_interval=2).replan_interval
        2
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            return super().forward(tensordict)
        out = super().forward(tensordict.unsqueeze(0))
        tensordict.update(out.squeeze(0))
        return tensordict


def receding_horizon(
    policy: TensorDictModuleBase,
    *,
    replan_interval: int,
    chunk_size: int | None = None,
    chunk_key: NestedKey = keys.ACTION_CHUNK,
    action_key: NestedKey = keys.ACTION,
    init_key: NestedKey = keys.IS_INIT,
) -> ChunkExecutor:
    """Execute the first ``replan_interval`` actions of each chunk, then re-query ``policy``.

    ``policy`` writes ``chunk_key`` ``[..., n, A]``; the returned module writes ``action_key``
    ``[..., A]`` and keeps the cached chunk and a ``"counter"`` entry in the tensordict between steps.
    ``replan_interval=1`` is closed loop; ``replan_interval=n`` executes whole chunks.
    ``chunk_size`` (n), when given, is checked against the policy's output.

    Example:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> m = TensorDictModule(lambda s: s.new_zeros(*s.shape[:-1], 8, 7), [("observation", "state")],
        ...                      [("vla_action", "chunk")])
        >>> receding_horizon(m, replan_interval=2).replan_interval
        2
    """
    if not isinstance(policy, TensorDictModuleBase):
        raise TypeError(
            f"receding_horizon: policy must be a TensorDictModuleBase writing {chunk_key!r}, got {type(policy).__name__}"
        )
    if chunk_key not in policy.out_keys:
        raise ValueError(
            f"receding_horizon: policy must write {chunk_key!r}; its out_keys are {policy.out_keys}"
        )
    replan_interval = int(replan_interval)
    if replan_interval < 1 or (chunk_size is not None and replan_interval > chunk_size):
        raise ValueError(
            f"receding_horizon: replan_interval must be in [1, chunk_size={chunk_size}], got {replan_interval}"
        )
    return ChunkExecutor(
        policy,
        n_steps=chunk_size,
        action_keys=[action_key],
        chunk_keys=[chunk_key],
        init_key=init_key,
        replan_interval=replan_interval,
    )


class ChunkPrefix(TensorDictModuleBase):
    """Keep the first ``num_steps`` actions of the chunk, so ``MultiAction`` executes only those.

    The macro-step counterpart of a replanning interval: a policy trained and evaluated with
    ``replan_interval=m`` acts the same way in RL when its decisions run ``m`` actions, not the whole
    chunk. Place it after the policy (``TensorDictSequential(policy, ChunkPrefix(m))``); the RL loss
    reads the denoising chain, which keeps the full chunk, and averages over the same prefix.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("vla_action", "chunk"): torch.zeros(3, 8, 7)}, [3])
        >>> ChunkPrefix(2)(td)["vla_action", "chunk"].shape
        torch.Size([3, 2, 7])
    """

    def __init__(self, num_steps: int, *, chunk_key: NestedKey = keys.ACTION_CHUNK) -> None:
        super().__init__()
        if int(num_steps) < 1:
            raise ValueError(f"ChunkPrefix: num_steps must be >= 1, got {num_steps}")
        self.num_steps = int(num_steps)
        self.in_keys = [chunk_key]
        self.out_keys = [chunk_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        chunk = tensordict.get(key, None)
        if chunk is None:
            raise KeyError(f"ChunkPrefix: expected the policy's chunk at {key!r}, the key is missing")
        if chunk.shape[-2] < self.num_steps:
            raise ValueError(
                f"ChunkPrefix: chunk {key!r} has {chunk.shape[-2]} actions, fewer than num_steps={self.num_steps}"
            )
        tensordict.set(key, chunk[..., : self.num_steps, :])
        return tensordict


def macro_step(
    *,
    reward_aggregation: Literal["sum", "mean", "last"] = "sum",
    chunk_key: NestedKey = keys.ACTION_CHUNK,
    action_key: NestedKey = keys.ACTION,
) -> MultiAction:
    """A ``MultiAction`` transform: one outer step executes the chunk at ``chunk_key`` step by step.

    Stops early at the first done (LIBERO: success or time limit) so a chunk never acts past
    success; with LIBERO's reward (1.0 at the success step) ``"sum"`` gives 1.0 for a chunk that
    reaches success. Append it after the per-step transforms (history, feature cache): those still
    run on every inner step, so the history holds every simulator frame, as in the dataset.

    Example:
        >>> macro_step().out_keys_inv
        [('vla_action', 'chunk')]
    """
    if reward_aggregation not in ("sum", "mean", "last"):
        raise ValueError(
            f"macro_step: reward_aggregation must be 'sum', 'mean' or 'last', got {reward_aggregation!r}"
        )
    return MultiAction(
        action_key=action_key, chunk_key=chunk_key, reward_aggregation=reward_aggregation, stack_rewards=False
    )
