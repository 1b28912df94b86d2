"""stemvla.rl.toy: a fresh policy with the toy overrides reads the toy env, and the toy demos match."""

from __future__ import annotations

import warnings

import torch

from stemvla import keys
from stemvla.configs.rl import rl_config
from stemvla.rl.envs import make_env_factory
from stemvla.rl.policy import build_policy
from stemvla.rl.toy import toy_demos


def test_toy_policy_reads_the_toy_env():
    cfg = rl_config("quick")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        policy = build_policy(cfg)
    assert any("init_from is not set" in str(w.message) for w in rec)
    env = make_env_factory(cfg, batch=3)()
    td = policy(env.reset())
    assert td[keys.ACTION_CHUNK].shape == (3, policy.config.chunk_size, cfg.env.toy_action_dim)
    demos = toy_demos(cfg, 4, torch.Generator().manual_seed(0))
    assert demos[keys.STATE].shape == (4, 4)
