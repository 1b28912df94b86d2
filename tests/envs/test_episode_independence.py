"""An episode must not depend on the one before it in the same LIBERO worker (real simulator, ``-m libero``).

robosuite's soft reset keeps the gripper model, and with it the gripper's command ramp: after an
episode that ends in success (LIBERO declares it while the object is still held) the next one started
with a closing command, fingers 2.8 mm less open, in every render mode that keeps one model
(``fast``/``lowpoly``). ``reset_gripper_commands`` zeroes it at every reset, as a hard reset does.
MuJoCo's solver warm start survives ``set_init_state`` too: the same actions from the same init state
drifted apart (last bits first) after different placements at reset; ``clear_solver_warmstart``.
"""

from __future__ import annotations

import pytest
import torch

from stemvla import keys
from stemvla.envs.expert import SUITE_MAX_STEPS, load_init_states, make_expert_env, run_expert_episode
from stemvla.envs.libero import make_libero_env

SUITE, TASK = "libero_object", 0
WATCH = [keys.IMAGE, keys.WRIST_IMAGE, keys.STATE, keys.HISTORY_IMAGE, keys.HISTORY_MASK]


KW = dict(image_size=64, history=2, init_state_mode="cycle", render_mode="fast")


@pytest.mark.libero
def test_the_episode_after_a_success_starts_like_a_fresh_one():
    torch.set_num_threads(1)
    expert = run_expert_episode(
        make_expert_env(SUITE, TASK), load_init_states(SUITE, TASK)[3], SUITE_MAX_STEPS[SUITE]
    )
    assert expert.success and expert.actions[-1, -1] > 0  # ends holding the object: the case that leaked
    actions = torch.as_tensor(expert.actions, dtype=torch.float32)

    fresh = make_libero_env(SUITE, TASK, init_state_ids=[0], **KW)
    try:
        first = fresh.reset()
    finally:
        fresh.close()

    env = make_libero_env(SUITE, TASK, init_state_ids=[3, 0], **KW)  # soft resets, one model
    try:
        td = env.reset()
        for action in actions:  # the expert's successful episode from init state 3, replayed
            td.set(keys.ACTION, action)
            td, td_next = env.step_and_maybe_reset(td)
            if bool(td.get(("next", "done"))):
                break
            td = td_next
        assert bool(td.get(("next", keys.SUCCESS))), "the replayed expert episode did not succeed"
        second = td_next  # init state 0, reset right after the success
    finally:
        env.close()
    for key in WATCH:
        assert torch.equal(second.get(key), first.get(key)), f"{key} differs from a fresh env's first episode"


@pytest.mark.libero
def test_the_same_actions_repeat_bitwise_whatever_placement_the_reset_sampled():
    # random pushes biased downwards reach the table and the objects within ~50 steps; the env seed
    # changes only robosuite's random placement at reset, which the init state then overwrites
    gen = torch.Generator().manual_seed(0)
    actions = (torch.rand(120, 7, generator=gen) * 2 - 1) * 0.6
    actions[:, 2] -= 0.3
    actions[:, 6] = torch.where(torch.arange(120) % 60 < 30, -1.0, 1.0)
    runs = []
    for seed in (0, 1):
        env = make_libero_env(SUITE, TASK, init_state_ids=[0], seed=seed, **KW)
        try:
            td, states = env.reset(), []
            for action in actions:
                td.set(keys.ACTION, action)
                td = env.step(td)["next"]
                states.append(td.get(keys.STATE))
        finally:
            env.close()
        runs.append(torch.stack(states))
    differs = (runs[0] != runs[1]).any(-1).nonzero()
    assert differs.numel() == 0, f"the robot state differs from step {int(differs[0])} of {len(actions)} on"
