"""An episode must not depend on the one before it in the same LIBERO worker (real simulator, ``-m libero``).

robosuite's soft reset keeps the gripper model, and with it the gripper's command ramp: after an
episode that ends in success (LIBERO declares it while the object is still held) the next one started
with a closing command, fingers 2.8 mm less open, in every render mode that keeps one model
(``fast``/``lowpoly``). ``reset_gripper_commands`` zeroes it at every reset, as a hard reset does.
"""

from __future__ import annotations

import pytest
import torch

from stemvla import keys
from stemvla.envs.expert import SUITE_MAX_STEPS, load_init_states, make_expert_env, run_expert_episode
from stemvla.envs.libero import make_libero_env

SUITE, TASK = "libero_object", 0
WATCH = [keys.IMAGE, keys.WRIST_IMAGE, keys.STATE, keys.HISTORY_IMAGE, keys.HISTORY_MASK]


@pytest.mark.libero
def test_the_episode_after_a_success_starts_like_a_fresh_one():
    torch.set_num_threads(1)
    expert = run_expert_episode(
        make_expert_env(SUITE, TASK), load_init_states(SUITE, TASK)[3], SUITE_MAX_STEPS[SUITE]
    )
    assert expert.success and expert.actions[-1, -1] > 0  # ends holding the object: the case that leaked
    actions = torch.as_tensor(expert.actions, dtype=torch.float32)
    kw = dict(image_size=64, history=2, init_state_mode="cycle", render_mode="fast")

    fresh = make_libero_env(SUITE, TASK, init_state_ids=[0], **kw)
    try:
        first = fresh.reset()
    finally:
        fresh.close()

    env = make_libero_env(SUITE, TASK, init_state_ids=[3, 0], **kw)  # soft resets, one model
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
