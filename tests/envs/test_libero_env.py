"""``make_libero_env`` on the real LIBERO simulator (``-m libero``), plus its pure helpers.

The simulator tests build three envs once per module (one plain, one fast-render, one 2-worker
``ParallelEnv``), and a fast / lowpoly pair for the render modes, at 64x64 with one settle step, to stay within a few minutes on 2 CPU cores.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import check_env_specs
from torchrl.envs.utils import step_mdp

from stemvla import keys
from stemvla.envs.chunking import receding_horizon
from stemvla.envs.libero import (
    SUITE_MAX_STEPS,
    _resolve_ids,
    _worker_ids,
    make_libero_env,
    num_tasks,
    task_bddl_instruction,
    task_goal,
    task_init_states,
    task_instruction,
    task_names,
    task_scene,
)
from stemvla.envs.parallel import YieldingParallelEnv
from stemvla.envs.render_gate import RenderGate

SUITE, TASK, SIZE, T = "libero_spatial", 0, 64, 3


class CountingConv(torch.nn.Module):
    """Per-frame encoder uint8 ``[...,3,64,64]`` -> ``[...,16,8]``; counts its calls."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 8, kernel_size=16, stride=16)
        self.calls = 0

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        lead = frames.shape[:-3]
        x = self.conv(frames.reshape(-1, *frames.shape[-3:]).float() / 255.0)
        return x.flatten(-2).transpose(-1, -2).reshape(*lead, 16, 8)


# --- pure helpers (no simulator) ---------------------------------------------------------------


def test_init_state_ids_are_dealt_over_workers():
    parts = _worker_ids(list(range(50)), "cycle", 2)
    assert [p[:3] for p in parts] == [[0, 2, 4], [1, 3, 5]]
    assert sorted(parts[0] + parts[1]) == list(range(50))
    held_out = _worker_ids([40, 41, 42], "random", 2)
    assert held_out == [[40, 41, 42], [40, 41, 42]]
    with pytest.raises(ValueError, match="3 workers"):
        _worker_ids([0, 1], "cycle", 3)


def test_init_state_ids_validation():
    assert _resolve_ids(None, "cycle", 50) == list(range(50))
    assert _resolve_ids(None, "fixed", 50) == [0]
    assert _resolve_ids(range(45, 50), "random", 50) == [45, 46, 47, 48, 49]
    for bad in ([], [1, 1], [50], [-1]):
        with pytest.raises(ValueError, match="init_state_ids"):
            _resolve_ids(bad, "cycle", 50)
    with pytest.raises(ValueError, match="exactly one"):
        _resolve_ids([1, 2], "fixed", 50)


# --- the real simulator --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def encoder() -> CountingConv:
    return CountingConv()


@pytest.fixture(scope="module")
def env(encoder):
    e = make_libero_env(
        SUITE, TASK, image_size=SIZE, history=T, feature_encoder=encoder, settle_steps=1, seed=0
    )
    yield e
    e.close()


@pytest.mark.libero
def test_task_helpers():
    assert num_tasks(SUITE) == 10
    assert len(task_names(SUITE)) == 10
    assert task_instruction(SUITE, TASK).startswith("pick up the black bowl")
    assert task_init_states(SUITE, TASK).shape[0] == 50
    with pytest.raises(ValueError, match="out of range"):
        task_instruction(SUITE, 10)
    with pytest.raises(ValueError, match="unknown LIBERO suite"):
        num_tasks("libero_nope")


@pytest.mark.libero
def test_bddl_instruction_and_scene_helpers():
    # LIBERO's Task.language comes from the file name; LIBERO-PRO's paraphrase lives in the BDDL only
    assert task_instruction("libero_goal_lan", 1) == "put the bowl on the stove"
    assert task_bddl_instruction("libero_goal_lan", 1) == "place the bowl on the stove"
    assert task_scene("libero_goal", 0) == task_scene("libero_goal", 9)  # one scene, ten goals
    assert task_scene("libero_object", 0) != task_scene("libero_object", 1)


@pytest.mark.libero
def test_instruction_and_init_states_of_another_task():
    goal = make_libero_env(
        "libero_goal", 7, image_size=32, instruction="", init_states_task=1, init_state_ids=[3]
    )
    try:
        td = goal.reset()
        assert td["language_instruction"] == ""
        np.testing.assert_array_equal(goal.base_env.init_states[0], task_init_states("libero_goal", 1)[3])
    finally:
        goal.close()
    with pytest.raises(
        ValueError, match=r"init_states_task=1: libero_object task 1 has another scene than task 0"
    ):
        make_libero_env("libero_object", 0, image_size=32, init_states_task=1)


@pytest.mark.libero
def test_goals_met_counts_the_goal_predicates_that_hold():
    # LIBERO-10 task 0 wants two cans in the basket: with one dropped in, one of two holds (no success)
    assert task_goal("libero_10", 0) == [
        ("in", "alphabet_soup_1", "basket_1_contain_region"),
        ("in", "tomato_sauce_1", "basket_1_contain_region"),
    ]
    env = make_libero_env(
        "libero_10", 0, image_size=32, settle_steps=1, render_mode="lowpoly", init_state_ids=[0]
    )
    try:
        td = env.reset()
        assert td[keys.GOALS_MET].tolist() == [0]
        bddl = env.base_env._env.env
        joint = bddl.objects_dict["alphabet_soup_1"].joints[-1]
        pose = bddl.sim.data.get_joint_qpos(joint).copy()
        pose[:3] = bddl.sim.data.body_xpos[bddl.obj_body_id["basket_1"]] + np.array([0.0, 0.0, 0.08])
        bddl.sim.data.set_joint_qpos(joint, pose)
        bddl.sim.forward()
        for _ in range(10):  # the can falls into the basket
            td = step_mdp(env.step(td.set(keys.ACTION, torch.tensor([0.0] * 6 + [-1.0]))))
        assert td[keys.GOALS_MET].tolist() == [1] and not td[keys.SUCCESS].item()
    finally:
        env.close()


@pytest.mark.libero
def test_build_defaults(env):
    base = env.base_env
    assert base.max_episode_steps == SUITE_MAX_STEPS[SUITE] == 220
    assert base.init_state_mode == "cycle" and len(base.init_states) == 50
    assert base.flip_image and base.wrist_camera == "robot0_eye_in_hand" and base.camera == "agentview"


@pytest.mark.libero
def test_reset_schema_and_history_start(env, encoder):
    td = env.reset()
    assert td[keys.IMAGE].shape == (3, SIZE, SIZE) and td[keys.IMAGE].dtype == torch.uint8
    assert td[keys.WRIST_IMAGE].shape == (3, SIZE, SIZE)
    assert td[keys.STATE].shape == (8,) and td[keys.STATE].dtype == torch.float32
    assert td[keys.INSTRUCTION] == task_instruction(SUITE, TASK)
    assert td[keys.SUCCESS].dtype == torch.bool and td[keys.SUCCESS].shape == (1,)
    assert td[keys.HISTORY_IMAGE].shape == (T, 3, SIZE, SIZE)
    assert td[keys.HISTORY_MASK].tolist() == [False, False, True]
    assert (td[keys.HISTORY_IMAGE] == td[keys.IMAGE]).all()
    assert td[keys.HISTORY_GEOMETRY].shape == (T, 16, 8)
    assert td[keys.IS_INIT].all()
    gripper = td[keys.STATE][6:]
    assert (gripper.abs() < 0.05).all()  # finger qpos, not the quaternion's w


@pytest.mark.libero
def test_step_history_features_and_success(env, encoder):
    encoder.calls = 0
    roll = env.rollout(3)
    assert encoder.calls == 1 + 3  # one pass per reset/step on the new frame only
    nxt = roll["next"]
    assert nxt[keys.HISTORY_MASK].tolist() == [[False, True, True], [True, True, True], [True, True, True]]
    assert (nxt[keys.HISTORY_IMAGE][:, -1] == nxt[keys.IMAGE]).all()
    assert (nxt[keys.HISTORY_IMAGE][1:, -2] == nxt[keys.IMAGE][:-1]).all()
    with torch.no_grad():
        torch.testing.assert_close(nxt[keys.HISTORY_GEOMETRY], encoder(nxt[keys.HISTORY_IMAGE]))
    assert nxt[keys.SUCCESS].dtype == torch.bool and not nxt[keys.SUCCESS].any()
    assert not nxt["done"].any()
    sent = env.transform.inv(roll.select("action").clone())["action"]  # what LIBERO receives
    assert (sent[:, -1].abs() == 1).all() and (sent[:, -1] == roll["action"][:, -1].sign()).all()


@pytest.mark.libero
def test_check_env_specs(env):
    check_env_specs(env)


@pytest.mark.libero
def test_receding_horizon_on_libero(env):
    calls = []

    def plan(state: torch.Tensor) -> torch.Tensor:
        calls.append(1)
        chunk = torch.zeros(*state.shape[:-1], 4, 7)
        chunk[..., 2] = 0.5  # move up
        chunk[..., -1] = -1.0
        return chunk

    policy = receding_horizon(
        TensorDictModule(plan, [keys.STATE], [keys.ACTION_CHUNK]), replan_interval=2, chunk_size=4
    )
    roll = env.rollout(4, policy)
    assert len(calls) == 2
    z = torch.cat([roll[keys.STATE][:1, 2], roll["next", keys.STATE][:, 2]])
    assert (z.diff() > 0).all()  # the executed actions moved the end effector up


@pytest.mark.libero
def test_fast_render_mode_and_two_envs_in_one_process(env):
    import mujoco

    before = env.reset()[keys.IMAGE]
    other = make_libero_env(
        "libero_object", 0, image_size=SIZE, wrist_camera=False, settle_steps=1, render_mode="fast"
    )
    try:
        sim = other.base_env._env.env.sim
        assert sim.model._model.vis.quality.offsamples == 0
        assert sim._render_context_offscreen.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
        for _ in range(2):  # settings survive resets (no hard reset in fast mode)
            td = other.reset()
        assert sim is other.base_env._env.env.sim
        assert td[keys.IMAGE].shape == (3, SIZE, SIZE) and td[keys.IMAGE].float().std() > 10
        assert keys.WRIST_IMAGE not in td.keys(True)
        # the first env still renders its own scene (robosuite renders into the current GL context)
        after = env.reset()[keys.IMAGE]
        assert (after.float() - before.float()).abs().mean() < 10
        assert (after.float() - td[keys.IMAGE].float()).abs().mean() > 20
    finally:
        other.close()
    with pytest.raises(ValueError, match="hard_reset"):
        make_libero_env(SUITE, TASK, render_mode="fast", hard_reset=True)


@pytest.mark.libero
def test_lowpoly_render_mode_draws_fewer_triangles_with_the_same_physics():
    kwargs = dict(
        image_size=SIZE, wrist_camera=False, settle_steps=1, init_state_mode="fixed", init_state_ids=[0]
    )
    envs = {
        mode: make_libero_env("libero_object", 0, render_mode=mode, **kwargs) for mode in ("fast", "lowpoly")
    }
    try:
        actions = torch.tensor([0.6, 0.3, -0.5, 0.0, 0.0, 0.2, -1.0])
        seen = {}
        for mode, e in envs.items():
            td = e.reset()
            for _ in range(6):
                td = e.step(td.set("action", actions))["next"]
            sim = e.base_env._env.env.sim
            seen[mode] = (
                td[keys.IMAGE].float(),
                sim.data.qpos.copy(),
                int(sim.model._model.mesh_facenum.sum()),
            )
        (fast_img, fast_qpos, fast_faces), (low_img, low_qpos, low_faces) = seen["fast"], seen["lowpoly"]
        assert low_faces < 0.5 * fast_faces
        np.testing.assert_allclose(
            low_qpos, fast_qpos, atol=1e-9
        )  # physics untouched (builds differ by ~1e-15)
        assert 0.2 < (low_img - fast_img).abs().mean() < 8  # a little different, the same scene
    finally:
        for e in envs.values():
            e.close()
    with pytest.raises(ValueError, match="hard_reset"):
        make_libero_env(SUITE, TASK, render_mode="lowpoly", hard_reset=True)
    with pytest.raises(ValueError, match="render_mode must be one of"):
        make_libero_env(SUITE, TASK, render_mode="wireframe")


@pytest.mark.libero
def test_parallel_env_two_workers():
    # no hard reset and no wrist camera: this checks the ParallelEnv plumbing, cheaply
    threads = torch.get_num_threads()
    e = make_libero_env(
        SUITE,
        TASK,
        image_size=SIZE,
        history=2,
        settle_steps=1,
        num_workers=2,
        init_state_ids=range(4),
        hard_reset=False,
        wrist_camera=False,
    )
    try:
        assert isinstance(e.base_env, YieldingParallelEnv) and e.batch_size == (2,)
        assert torch.get_num_threads() == threads  # torchrl would drop the parent to cores - workers
        check_env_specs(e)
        roll = e.rollout(2)
        assert roll[keys.HISTORY_IMAGE].shape == (2, 2, 2, 3, SIZE, SIZE)
        assert roll["next", keys.HISTORY_MASK][:, 0].tolist() == [[True, True], [True, True]]
        assert roll["next", keys.SUCCESS].dtype == torch.bool
        assert roll["next", keys.STATE].shape == (2, 2, 8)
        # a partial step (one worker done, as in an evaluation where one episode succeeds early):
        # torchrl steps only the other worker and merges its output into the parent's tensordict
        td = e.reset()
        td.set("_step", torch.tensor([True, False]))
        out = e.step(e.rand_action(td))
        assert out["next", keys.STATE].shape == (2, 8)
        assert torch.equal(out["next", keys.STATE][1], td[keys.STATE][1])  # the idle worker's row kept
    finally:
        e.close()


@pytest.mark.libero
def test_render_gate_renders_every_frame_a_policy_reads():
    """wrist_every=2: agentview renders every step, the wrist camera only for decision steps.

    Counted on the gate rather than compared with another env: two LIBERO envs reset to the same init
    state do not give bit-identical frames (torchrl's own env included), and robosuite samples a
    camera at the first physics substep of a step, so a render after the step is not the reference.
    """
    env = make_libero_env(
        SUITE, TASK, image_size=SIZE, init_state_ids=[3], settle_steps=3, hard_reset=False, wrist_every=2
    )
    try:
        gate = RenderGate.installed_on(env.base_env._env.env.sim)
        agent, wrist = "agentview", "robot0_eye_in_hand"
        g = torch.Generator().manual_seed(0)
        for _ in range(2):
            before = gate.rendered.copy()
            td = env.reset()
            # reset + init state + 3 settle steps: only the last settle step renders
            assert gate.rendered[agent] - before[agent] <= 2 and gate.rendered[wrist] - before[wrist] <= 2
            assert gate.skip == frozenset()
            last_wrist = td[keys.WRIST_IMAGE]
            for t in range(1, 7):
                before = gate.rendered.copy()
                td = env.step(td.set("action", torch.rand(7, generator=g) * 2 - 1))["next"]
                assert gate.rendered[agent] - before[agent] == 1  # every step (history frames)
                if t % 2 == 0:  # the policy re-plans on this observation: a new wrist frame
                    assert gate.rendered[wrist] - before[wrist] == 1
                    assert not torch.equal(td[keys.WRIST_IMAGE], last_wrist)
                    last_wrist = td[keys.WRIST_IMAGE]
                else:  # nobody reads it: the last rendered frame, no render
                    assert gate.rendered[wrist] == before[wrist]
                    assert torch.equal(td[keys.WRIST_IMAGE], last_wrist)
    finally:
        env.close()
    with pytest.raises(ValueError, match="wrist_every"):
        make_libero_env(SUITE, TASK, wrist_every=0, image_size=SIZE)
