"""stemvla.rl.envs: held-out init states, the reward modes, and one step = one chunk decision (toy and
LIBERO)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

from stemvla import keys, make_stemvla
from stemvla import training as common
from stemvla.configs.cli import ConfigError
from stemvla.configs.rl import rl_config
from stemvla.modules.actors import ChainActor
from stemvla.rl.envs import DECISION_COUNT, ENV_STEPS, libero_init_ids, make_env_factory
from stemvla.rl.evaluation import evaluate
from stemvla.rl.policy import build_policy, executed_prefix


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    """A freshly initialised ``tiny`` StemVLA saved as an offline_bc-style checkpoint (seed 0)."""
    torch.manual_seed(0)
    return common.save_checkpoint(tmp_path / "ckpt", make_stemvla("tiny"))


def test_libero_splits_are_disjoint():
    cfg = rl_config("libero")
    ev, tr = set(libero_init_ids(cfg, "eval")), set(libero_init_ids(cfg, "train"))
    assert ev.isdisjoint(tr) and len(ev | tr) == 50 and len(ev) == cfg.env.eval_init_states


def test_reward_is_sparse_success_or_the_envs_own():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = rl_config("quick", **{"env.max_decisions": 2})
        policy = build_policy(cfg, pretrain=False)
    rewards = {}
    for mode in ("success", "env"):
        cfg = rl_config("quick", **{"env.max_decisions": 2, "env.reward": mode})
        torch.manual_seed(0)
        roll = make_env_factory(cfg, batch=16)().rollout(2, policy, break_when_any_done=False)
        rewards[mode] = roll["next", "reward"]
    assert set(rewards["success"].unique().tolist()) <= {0.0, 1.0}
    assert (rewards["env"] < 0).any()  # the toy env's dense reward: minus the tracking error
    with pytest.raises(ConfigError, match="env.reward: expected one of 'success', 'env', got 'dense'"):
        rl_config("quick", **{"env.reward": "dense"})
    bad = rl_config("quick")
    bad.env.reward = "dense"  # set in code, past the typed overrides: the env factory refuses it
    with pytest.raises(common.RunError, match="env.reward"):
        make_env_factory(bad, batch=2)()


def test_a_decision_runs_the_executed_prefix_and_the_limit_counts_decisions():
    cfg = rl_config("quick", **{"algo.num_exec_steps": 2, "env.max_decisions": 3})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = build_policy(cfg, pretrain=False)
    assert policy.config.chunk_size == 4
    actor = executed_prefix(policy.with_actor(ChainActor(policy.actor)), cfg)
    roll = make_env_factory(cfg, batch=6)().rollout(3, actor, break_when_any_done=False)
    assert roll[keys.ACTION_CHUNK].shape[-2] == 2  # what the env executed
    assert roll["vla_action", "chain"].shape[-2] == 4  # the loss still sees the whole chunk
    # toy success needs 2 consecutive steps, so no env finishes inside its first decision
    assert roll["next", ENV_STEPS][:, 0].flatten().tolist() == [2] * 6
    assert roll["next", DECISION_COUNT][:, 0].flatten().tolist() == [1] * 6
    assert bool(roll["next", "done"][:, 2].all())  # the third decision ends every episode


def _libero_sampling_actor(checkpoint, **over):
    """A LIBERO RL config on the tiny checkpoint (2 held-out init states, 2 executed steps per
    decision), its policy and the sampling actor the collector runs."""
    base = {"model.init_from": str(checkpoint), "algo.num_exec_steps": 2, "env.eval_init_states": 2}
    cfg = rl_config("libero", **{**base, **over})
    policy = build_policy(cfg)
    return cfg, policy, executed_prefix(policy.with_actor(ChainActor(policy.actor)), cfg)


@pytest.mark.libero
def test_libero_episode_limit_counts_decisions_not_frames(tiny_checkpoint, tmp_path):
    """LIBERO's frame history keeps its own per-step ``step_count``: the decision limit must not
    read it (it did, and ``max_decisions=35`` ended episodes after 35 simulator steps)."""
    cfg, policy, actor = _libero_sampling_actor(
        tiny_checkpoint,
        **{"env.max_decisions": 3, "env.max_env_steps": 40, "eval.episodes": 1, "eval.num_envs": 1},
    )
    env = make_env_factory(cfg, split="train")()
    try:
        roll = env.rollout(5, actor, break_when_any_done=True)
    finally:
        env.close()
    assert roll.shape == (3,)
    assert roll["next", ENV_STEPS].flatten().tolist() == [2, 4, 6]
    assert roll["next", keys.STEP_COUNT].flatten().tolist() == [2, 4, 6]  # the history's counter
    assert roll["next", "done"].flatten().tolist() == [False, False, True]
    greedy = policy.with_actor(ChainActor(policy.actor).greedy())
    result = evaluate(cfg, greedy)  # offline evaluation's protocol on held-out state 0
    filmed = rl_config(cfg, **{"eval.num_videos": 1})
    assert result["n"] == 1 and result == evaluate(filmed, greedy, video_dir=tmp_path / "videos")
    assert len(list((tmp_path / "videos").glob("*.mp4"))) == 1  # filming leaves the episode as it was


@pytest.mark.libero
def test_libero_grpo_groups_replay_one_training_init_state(tiny_checkpoint):
    """``algo.advantage=grpo``: the training env replays each drawn init state ``grpo_size`` times
    under one ``group_id`` (worker 1 numbers from 10**6); the held-out env has no groups."""
    cfg, _, actor = _libero_sampling_actor(
        tiny_checkpoint, **{"algo.advantage": "grpo", "algo.grpo_size": 2, "env.max_decisions": 1}
    )
    env = make_env_factory(cfg, split="train", worker=1)()
    try:
        groups, states, start_state = [], [], []
        for _ in range(4):  # 4 one-decision episodes = 2 groups
            roll = env.rollout(1, actor, break_when_any_done=True)
            groups.append(int(roll["next", "group_id"].item()))
            states.append(env.base_env._current_init_state_index)
            start_state.append(roll["observation", "state"][0].clone())
        eval_env = make_env_factory(cfg, split="eval")()
        try:
            assert "group_id" not in eval_env.reset().keys()
        finally:
            eval_env.close()
    finally:
        env.close()
    assert groups == [10**6, 10**6, 10**6 + 1, 10**6 + 1]
    assert states[0] == states[1] and states[2] == states[3]
    assert torch.allclose(start_state[0], start_state[1]) and torch.allclose(start_state[2], start_state[3])
