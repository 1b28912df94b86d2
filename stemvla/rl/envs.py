"""The envs of an RL run, toy or LIBERO, where one outer step is one chunk decision: the decision
transforms (chunk macro-step, sparse success reward, episode limit in decisions), the held-out split
of LIBERO's init states, and a picklable constructor per collector worker.

Example:
    >>> from stemvla.configs.rl import rl_config
    >>> env = make_env_factory(rl_config("quick", **{"env.max_decisions": 2}), batch=2)()
    >>> env.rollout(2, break_when_any_done=False)["next", DECISION_COUNT].squeeze(-1).tolist()
    [[1, 2], [1, 2]]
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from torchrl.envs import Compose, SerialEnv, StepCounter, SuccessReward, ToyVLAEnv, TransformedEnv

from stemvla.configs.rl import RLConfig
from stemvla.keys import DECISION_COUNT, ENV_STEPS
from stemvla.rl.policy import policy_model_config
from stemvla.training import RunError

__all__ = [
    "DECISION_COUNT",
    "ENV_STEPS",
    "REWARDS",
    "decision_transforms",
    "inner_step_counter",
    "libero_init_ids",
    "make_env_factory",
]

REWARDS = ("success", "env")


def inner_step_counter() -> StepCounter:
    """Counts simulator steps inside the chunk macro-step (placed before ``MultiAction``)."""
    return StepCounter(step_count_key=ENV_STEPS, truncated_key="env_steps_truncated", update_done=False)


def decision_transforms(cfg: RLConfig) -> list:
    """Chunk macro-step, sparse success reward (``env.reward="env"``: the env's own), episode limit in
    decisions (after the per-step ones).

    The decision counter has its own key: LIBERO's frame history already keeps a per-step
    ``"step_count"`` below the macro step, and sharing that key made ``max_decisions`` count
    simulator steps (episodes cut at 35 of LIBERO-Object's 280 steps).

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> [type(t).__name__ for t in decision_transforms(rl_config("quick"))]
        ['MultiAction', 'SuccessReward', 'StepCounter']
    """
    from stemvla.envs.chunking import macro_step

    counter = StepCounter(max_steps=cfg.env.max_decisions, step_count_key=DECISION_COUNT)
    if cfg.env.reward not in REWARDS:
        raise RunError(f"env.reward must be one of {REWARDS}, got {cfg.env.reward!r}")
    reward = [SuccessReward()] if cfg.env.reward == "success" else []  # "env": keep the env's reward
    return [macro_step(), *reward, counter]


def libero_init_ids(cfg: RLConfig, split: str) -> list[int]:
    """Held-out init states: ``eval`` = the task's first ``env.eval_init_states`` ids, ``train`` = the rest.

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> libero_init_ids(rl_config("libero"), "eval")
        [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
    """
    k, total = cfg.env.eval_init_states, 50
    if not 0 < k < total:
        raise RunError(f"env.eval_init_states must be in [1, {total - 1}], got {k}")
    return list(range(k)) if split == "eval" else list(range(k, total))


def _toy_env(cfg: RLConfig, *, seed: int, batch: int) -> TransformedEnv:
    e = cfg.env
    kw = dict(
        action_dim=e.toy_action_dim,
        state_dim=2 * e.toy_action_dim,
        success_steps=e.toy_success_steps,
        success_tol=e.toy_success_tol,
    )
    if cfg.algo.advantage == "grpo":  # GRPO groups: each env replays its target grpo_size times
        fns = [
            functools.partial(
                ToyVLAEnv,
                group_repeats=cfg.algo.grpo_size,
                group_id_offset=(seed + i) * 10**6,
                seed=seed + i,
                **kw,
            )
            for i in range(batch)
        ]
        base = SerialEnv(batch, fns)
    else:
        base = ToyVLAEnv(batch_size=[batch], seed=seed, **kw)
    return TransformedEnv(base, Compose(inner_step_counter(), *decision_transforms(cfg)))


def _libero_env(cfg: RLConfig, *, split: str, worker: int) -> TransformedEnv:
    from stemvla.envs.libero import make_libero_env

    e = cfg.env
    mcfg = policy_model_config(cfg)
    grpo = cfg.algo.advantage == "grpo" and split == "train"
    return make_libero_env(
        e.task_suite,
        e.task_id,
        image_size=mcfg.camera_size,
        wrist_camera=mcfg.image.use_wrist,
        history=mcfg.history_len if mcfg.use_history else None,
        init_state_mode="cycle" if split == "eval" else "random",
        init_state_ids=libero_init_ids(cfg, split),
        max_episode_steps=e.max_env_steps,
        settle_steps=e.settle_steps,
        seed=cfg.run.seed * 1000 + worker + (10**6 if split == "eval" else 0),
        render_mode=e.render_mode,
        wrist_every=cfg.algo.num_exec_steps or mcfg.chunk_size,  # the policy sees only decision frames
        # GRPO groups: each drawn training init state is replayed grpo_size times, one group id each
        group_repeats=cfg.algo.grpo_size if grpo else None,
        group_id_offset=worker * 10**6,
        transforms=[inner_step_counter(), *decision_transforms(cfg)],
    )


def make_env_factory(
    cfg: RLConfig, *, split: str = "train", worker: int = 0, batch: int | None = None
) -> Callable:
    """A picklable zero-argument env constructor (for collector workers).

    ``split="train"`` and ``"eval"`` never share init states: LIBERO splits the task's init-state list,
    the toy env uses disjoint seed streams (its targets are continuous draws).

    Example:
        >>> from stemvla.configs.rl import rl_config
        >>> env = make_env_factory(rl_config("quick"), batch=2)()
        >>> env.reset()["observation", "state"].shape
        torch.Size([2, 4])
    """
    if cfg.env.kind == "toy":
        seed = cfg.run.seed * 1000 + worker + (10**6 if split == "eval" else 0)
        n = cfg.env.toy_envs if batch is None else batch
        return functools.partial(_toy_env, cfg, seed=seed, batch=n)
    if cfg.env.kind == "libero":
        return functools.partial(_libero_env, cfg, split=split, worker=worker)
    raise ValueError(f"env.kind must be 'toy' or 'libero', got {cfg.env.kind!r}")
