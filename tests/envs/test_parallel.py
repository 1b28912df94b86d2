"""``YieldingParallelEnv``: torchrl's ``ParallelEnv`` results, without the parent's spin-wait."""

from __future__ import annotations

import functools

import torch
from torchrl.envs import ParallelEnv, ToyVLAEnv

from stemvla.envs.parallel import YieldingParallelEnv


def _toy(seed: int) -> ToyVLAEnv:
    return ToyVLAEnv(image_shape=(3, 8, 8), seed=seed)


def _rollout(cls: type[ParallelEnv]) -> tuple[torch.Tensor, int]:
    threads = torch.get_num_threads()
    env = cls(2, [functools.partial(_toy, 0), functools.partial(_toy, 1)])
    try:
        torch.manual_seed(0)
        env.set_seed(0)
        roll = env.rollout(6, break_when_any_done=False)
        kept = torch.get_num_threads()
    finally:
        env.close()
        torch.set_num_threads(threads)
    return roll["next", "observation", "state"], kept


def test_same_rollout_as_torchrl_and_parent_keeps_its_threads():
    torch.set_num_threads(2)
    ours, ours_threads = _rollout(YieldingParallelEnv)
    theirs, theirs_threads = _rollout(ParallelEnv)
    assert ours.shape[:2] == (2, 6)
    assert torch.equal(ours, theirs)
    assert ours_threads == 2 and theirs_threads == 1  # torchrl: cores - workers for the parent
