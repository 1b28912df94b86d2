"""Greedy success of an RL run's policy on held-out (or training) episodes, toy or LIBERO.

The LIBERO episodes run offline evaluation's protocol (:mod:`stemvla.evaluation`), so the
numbers compare with ``python -m stemvla.recipes.evaluate`` on the same init states.

Example:
    >>> from stemvla.configs.rl import rl_config
    >>> check_libero_episodes(rl_config("libero"), "eval", 10)[-1]
    9
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn

from stemvla import keys
from stemvla.configs.rl import RLConfig
from stemvla.rl.envs import libero_init_ids, make_env_factory
from stemvla.rl.policy import executed_prefix
from stemvla.training import RunError

__all__ = ["check_libero_episodes", "evaluate", "first_episode_success"]


def first_episode_success(rollout: TensorDictBase) -> torch.Tensor:
    """Per env (``[N, T]`` rollout), whether its first episode ended in success.

    Example:
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, True], [False, False, True]]).unsqueeze(-1)
        >>> succ = torch.tensor([[False, True, False], [False, False, False]]).unsqueeze(-1)
        >>> first_episode_success(TensorDict({"next": {"done": done, "success": succ}}, [2, 3])).tolist()
        [True, False]
    """
    if rollout.ndim == 1:
        rollout = rollout.unsqueeze(0)
    done = rollout.get(("next", "done")).reshape(*rollout.shape[:2], -1).any(-1)
    succ = rollout.get(("next", keys.SUCCESS)).reshape(*rollout.shape[:2], -1).any(-1)
    t = rollout.shape[1]
    first = torch.where(
        done.any(-1), done.float().argmax(-1), torch.full_like(done[:, 0], t - 1, dtype=torch.long)
    )
    return succ.gather(-1, first[:, None]).squeeze(-1)


@torch.no_grad()
def evaluate(
    cfg: RLConfig,
    policy: nn.Module,
    *,
    split: str = "eval",
    episodes: int | None = None,
    video_dir: Path | None = None,
) -> dict:
    """Greedy success on ``split`` (held-out by default): ``{"success", "n", "successes", "ci95", "outcomes"}``.

    ``outcomes`` is one ``"0"``/``"1"`` character per episode in a fixed order (seed-major), so two
    evaluations of the same config pair episode by episode (:func:`stemvla.evaluation.paired_test`).
    Each of the ``eval.seeds`` seeds runs the ``episodes`` again with other policy noise.

    ``policy`` is the greedy :class:`~stemvla.policy.StemVLAPolicy` (it writes whole chunks).
    The toy env runs all episodes as one batch with a fixed seed (the same targets and initial noises
    every call, so before/after numbers are paired). LIBERO runs offline evaluation's protocol
    (:func:`stemvla.evaluation.rollout_task`: ``cycle`` over the split's init states from its
    first, replanning every ``algo.num_exec_steps`` steps, ``eval.num_envs`` parallel envs, seeded by
    ``run.seed``), so the numbers compare with ``python -m stemvla.recipes.evaluate`` on those states;
    with ``video_dir`` the first ``eval.num_videos`` episodes of seed 0 are written there as MP4s.

    Example:
        >>> import warnings
        >>> from stemvla.configs.rl import rl_config
        >>> from stemvla.modules.actors import ChainActor
        >>> from stemvla.rl.policy import build_policy
        >>> cfg = rl_config("quick", **{"eval.episodes": 4})
        >>> with warnings.catch_warnings():  # a fresh policy warns that init_from is not set
        ...     warnings.simplefilter("ignore")
        ...     policy = build_policy(cfg, pretrain=False)
        >>> evaluate(cfg, policy.with_actor(ChainActor(policy.actor).greedy()))["n"]
        4
    """
    # imported here: stemvla.evaluation loads the env layer (which sets MUJOCO_GL), and
    # ``import stemvla.rl`` stays without it
    from stemvla.evaluation import wilson_interval

    per_seed = cfg.eval.episodes if episodes is None else int(episodes)
    seeds = cfg.eval.seeds
    was_training = policy.training
    policy.eval()
    try:
        if cfg.env.kind == "toy":
            from stemvla.evaluation import InferencePolicy

            env = make_env_factory(cfg, split=split, batch=per_seed)()
            # InferencePolicy moves the env's CPU inputs to the policy's device
            actor = InferencePolicy(executed_prefix(policy, cfg), amp=False)
            succ = []
            for s in range(seeds):
                with torch.random.fork_rng():  # the same initial noises x_K at every evaluation
                    torch.manual_seed(cfg.run.seed + 999 + s)
                    roll = env.rollout(cfg.env.max_decisions, actor, break_when_any_done=False)
                succ += first_episode_success(roll).tolist()
        else:
            with torch.random.fork_rng():
                succ = [
                    r.success
                    for s in range(seeds)
                    for r in _libero_episodes(cfg, policy, split, per_seed, s, video_dir if s == 0 else None)
                ]
    finally:
        policy.train(was_training)
    n, k = len(succ), int(sum(bool(x) for x in succ))
    return {
        "success": k / max(n, 1),
        "n": n,
        "successes": k,
        "ci95": list(wilson_interval(k, n)),
        "outcomes": "".join("1" if x else "0" for x in succ),
    }


def paired_change(before: dict, after: dict) -> dict | None:
    """The exact McNemar test of two :func:`evaluate` results on the same episodes (``None`` when one
    has no per-episode outcomes, as results saved before they existed).

    Example:
        >>> paired_change({"outcomes": "0011"}, {"outcomes": "1111"})["p_value"]
        0.5
    """
    if "outcomes" not in before or "outcomes" not in after:
        return None
    from stemvla.evaluation import paired_test

    return paired_test(before["outcomes"], after["outcomes"])


def check_libero_episodes(cfg: RLConfig, split: str, n: int) -> list[int]:
    """The split's init-state ids; a :class:`~stemvla.training.RunError` if ``n`` episodes (one
    per state) do not fit."""
    ids = libero_init_ids(cfg, split)
    if n > len(ids):
        raise RunError(
            f"eval: {n} episodes asked on the {split!r} init states, which are only {len(ids)} "
            f"(ids {ids[0]}..{ids[-1]}, env.eval_init_states={cfg.env.eval_init_states}); "
            "raise or lower env.eval_init_states, or lower the episodes"
        )
    return ids


def _libero_episodes(
    cfg: RLConfig, policy: nn.Module, split: str, n: int, seed_index: int = 0, video_dir: Path | None = None
) -> list:
    from stemvla.configs.train import EvalConfig as Protocol
    from stemvla.evaluation import rollout_task

    e = cfg.env
    ids = check_libero_episodes(cfg, split, n)
    protocol = Protocol(
        suite=e.task_suite,
        tasks=(e.task_id,),
        num_episodes=n,
        init_state_offset=ids[0],
        max_steps=e.max_env_steps or 0,
        settle_steps=e.settle_steps,
        render_mode=e.render_mode,
        replan_every=cfg.algo.num_exec_steps or policy.config.chunk_size,
        num_envs=cfg.eval.num_envs,
        seed=cfg.run.seed + 7919 * seed_index,  # seed 0 is the run's own: earlier numbers stay comparable
        num_videos=cfg.eval.num_videos if video_dir is not None else 0,
    )
    return rollout_task(policy, protocol, e.task_id, video_dir=video_dir, progress=False)
