"""stemvla.rl.evaluation: the first episode's success per env, and paired toy evaluations."""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict

from stemvla.configs.rl import rl_config
from stemvla.modules.actors import ChainActor
from stemvla.rl.evaluation import evaluate, first_episode_success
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
