"""stemvla.rl.evaluation: the first episode's success per env, and paired toy evaluations."""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict

from stemvla.configs.rl import rl_config
from stemvla.modules.actors import ChainActor
from stemvla.rl.evaluation import evaluate, first_episode_success, paired_change
from stemvla.rl.policy import build_policy


def test_first_episode_success_reads_each_envs_first_episode():
    done = torch.tensor([[False, True, False], [False, False, False]]).unsqueeze(-1)
    succ = torch.tensor([[False, True, True], [False, False, True]]).unsqueeze(-1)
    got = first_episode_success(TensorDict({"next": {"done": done, "success": succ}}, [2, 3]))
    assert got.tolist() == [True, True]


def test_eval_is_paired():
    cfg = rl_config("quick", **{"eval.episodes": 16})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = build_policy(cfg)
    greedy = policy.with_actor(ChainActor(policy.actor).greedy())
    assert evaluate(cfg, greedy) == evaluate(cfg, greedy)


def test_eval_seeds_repeat_the_episodes_with_other_noise():
    cfg = rl_config("quick", **{"eval.episodes": 8, "eval.seeds": 3})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = build_policy(cfg)
    greedy = policy.with_actor(ChainActor(policy.actor).greedy())
    got = evaluate(cfg, greedy)
    assert got["n"] == 24 and len(got["outcomes"]) == 24 and got["outcomes"].count("1") == got["successes"]
    one = evaluate(rl_config("quick", **{"eval.episodes": 8}), greedy)
    assert got["outcomes"][:8] == one["outcomes"]  # seed 0 is the single-seed evaluation
    assert paired_change(got, got) == {
        **paired_change(got, got),
        "before_only": 0,
        "after_only": 0,
        "p_value": 1.0,
    }
