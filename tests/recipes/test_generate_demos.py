"""generate_demos + the LIBERO HDF5 writer: atomic writes, resume, schema, and the replay acceptance test.

The real-simulator tests (``-m libero``) share one generation run: 2 demos of LIBERO-Object task 0,
2 spawned workers, 64x64 cameras.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from stemvla.data.errors import StemVLADataError
from stemvla.data.hdf5_writer import (
    DemoData,
    FileAttrs,
    count_demos,
    iter_hdf5_demos,
    load_demo_record,
    save_demo_record,
    write_libero_hdf5,
)
from stemvla.data.hdf5_writer import (
    tmp_path as writer_tmp_path,
)

# ------------------------------------------------------------------------------------------------------
# Writer (no simulator)
# ------------------------------------------------------------------------------------------------------


def test_writer_is_atomic_and_keeps_an_existing_file(tmp_path):
    path = tmp_path / "t_demo.hdf5"
    write_libero_hdf5(path, [DemoData.dummy(3)], FileAttrs.dummy())
    before = path.read_bytes()

    def interrupted():
        yield DemoData.dummy(4)
        raise KeyboardInterrupt  # e.g. Ctrl-C while the second demo is written

    with pytest.raises(KeyboardInterrupt):
        write_libero_hdf5(path, interrupted(), FileAttrs.dummy())
    assert path.read_bytes() == before
    assert not writer_tmp_path(path).exists()
    assert count_demos(path) == 1


def test_writer_rejects_bad_demos_naming_file_and_key(tmp_path):
    path = tmp_path / "bad_demo.hdf5"
    demo = DemoData.dummy(3, image_size=8)
    demo.obs["eye_in_hand_rgb"] = np.zeros((3, 8, 9, 3), np.uint8)
    with pytest.raises(
        StemVLADataError, match=r"bad_demo\.hdf5:data/demo_0: obs/eye_in_hand_rgb: expected shape"
    ):
        write_libero_hdf5(path, [demo], FileAttrs.dummy())
    assert not path.exists() and not writer_tmp_path(path).exists()
    del demo.obs["ee_states"]
    with pytest.raises(StemVLADataError, match="obs/ee_states: missing"):
        demo.validate(path)


def test_record_roundtrip_and_hdf5_roundtrip(tmp_path):
    demo = DemoData.dummy(4)
    demo.actions[:] = np.arange(28).reshape(4, 7)
    demo.extra_attrs = {"slot": 7}
    back = load_demo_record(save_demo_record(tmp_path / "slot_00007.npz", demo))
    assert back.extra_attrs == {"slot": 7} and np.array_equal(back.actions, demo.actions)
    path = write_libero_hdf5(tmp_path / "r_demo.hdf5", [back, back], FileAttrs.dummy())
    demos = list(iter_hdf5_demos(path))
    assert len(demos) == 2 and np.array_equal(demos[1].actions, demo.actions)
    assert int(demos[0].extra_attrs["slot"]) == 7
    with h5py.File(path) as f:
        assert f["data"].attrs["total"] == 8
        assert f["data/demo_1/rewards"][()].tolist() == [0, 0, 0, 1]


def test_corrupt_record_is_reported(tmp_path):
    bad = tmp_path / "slot_00000.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(StemVLADataError, match="slot_00000.npz"):
        load_demo_record(bad)


# ------------------------------------------------------------------------------------------------------
# Resume logic (LIBERO task metadata only; episodes are faked in-process)
# ------------------------------------------------------------------------------------------------------


@pytest.mark.libero
def test_resume_keeps_finished_slots_and_skips_finished_files(tmp_path, monkeypatch):
    from stemvla.recipes import generate_demos as gd

    calls: list[int] = []

    def fake_collect(job):
        calls.append(job.slot)
        if job.slot == 1:  # the expert fails this one
            gd._record_path(job.record_dir, job.slot, False).write_text("{}")
            return gd.SlotOutcome(job.task_id, job.slot, False, 5)
        if job.slot == 3 and interrupt[0]:
            raise KeyboardInterrupt
        demo = DemoData.dummy(3 + job.slot)
        demo.extra_attrs = {"slot": job.slot}
        path = gd.save_demo_record(gd._record_path(job.record_dir, job.slot, True), demo)
        return gd.SlotOutcome(job.task_id, job.slot, True, demo.num_samples, str(path))

    monkeypatch.setattr(gd, "collect_slot", fake_collect)
    cfg = gd.GenerateConfig(suite="libero_object", tasks=[0], num_demos=3, out=str(tmp_path), workers=1)
    interrupt = [True]
    with pytest.raises(KeyboardInterrupt):
        gd.generate(cfg)
    assert calls == [0, 1, 2, 3]
    assert not list(tmp_path.glob("*.hdf5"))  # nothing final yet, but slots 0 and 2 are kept as records

    interrupt[0] = False
    calls.clear()
    final = gd.generate(cfg)[0]
    assert calls == [3]  # 0 and 2 were done, 1 failed before: only slot 3 runs
    assert final.name == "pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5"
    with h5py.File(final) as f:
        assert [int(f[f"data/demo_{i}"].attrs["slot"]) for i in range(3)] == [0, 2, 3]
        assert json.loads(f["data"].attrs["stemvla_failed_slots"]) == [1]
    assert not (tmp_path / gd.PARTIAL_DIR).exists()

    calls.clear()
    gd.generate(cfg)
    assert calls == []  # complete file: skipped

    cfg.num_demos = 4  # asking for more extends the file, keeping its demos
    gd.generate(cfg)
    assert calls == [4]
    with h5py.File(final) as f:
        assert [int(f[f"data/demo_{i}"].attrs["slot"]) for i in range(4)] == [0, 2, 3, 4]
        assert f["data/demo_0/actions"].shape == (3, 7)


# ------------------------------------------------------------------------------------------------------
# Real generation run (2 workers, 64x64)
# ------------------------------------------------------------------------------------------------------

IMAGE = 64


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    from stemvla.recipes.generate_demos import main

    out = tmp_path_factory.mktemp("demos")
    main(["--suite", "libero_object", "--tasks", "0", "--num-demos", "2", "--workers", "2",
          "--image-size", str(IMAGE), "--out", str(out), "--no-progress"])  # fmt: skip
    files = list(out.glob("*_demo.hdf5"))
    assert len(files) == 1, files
    return files[0]


@pytest.mark.libero
def test_generated_file_matches_released_layout(generated):
    with h5py.File(generated) as f:
        data = f["data"]
        for key in ("env_name", "problem_info", "macros_image_convention", "bddl_file_name",
                    "bddl_file_content", "env_args", "num_demos", "total"):  # fmt: skip
            assert key in data.attrs, key
        assert data.attrs["num_demos"] == 2 and data.attrs["macros_image_convention"] == "opengl"
        assert data.attrs["env_name"] == "Libero_Floor_Manipulation"
        info = json.loads(data.attrs["problem_info"])
        assert info["language_instruction"] == "pick the alphabet soup and place it in the basket"
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_kwargs"]["camera_heights"] == IMAGE
        total = 0
        for i in range(2):
            g = data[f"demo_{i}"]
            t = int(g.attrs["num_samples"])
            total += t
            assert g.attrs["model_file"].startswith("<mujoco")
            assert g.attrs["init_state"].shape == g["states"].shape[1:]
            np.testing.assert_array_equal(g.attrs["init_state"], g["states"][0])
            expect = {
                "actions": ((t, 7), np.float64),
                "robot_states": ((t, 9), np.float64),
                "rewards": ((t,), np.uint8),
                "dones": ((t,), np.uint8),
                "obs/agentview_rgb": ((t, IMAGE, IMAGE, 3), np.uint8),
                "obs/eye_in_hand_rgb": ((t, IMAGE, IMAGE, 3), np.uint8),
                "obs/ee_states": ((t, 6), np.float64),
                "obs/ee_pos": ((t, 3), np.float64),
                "obs/ee_ori": ((t, 3), np.float64),
                "obs/gripper_states": ((t, 2), np.float64),
                "obs/joint_states": ((t, 7), np.float64),
            }
            for key, (shape, dtype) in expect.items():
                assert g[key].shape == shape and g[key].dtype == dtype, (key, g[key].shape, g[key].dtype)
            assert g["states"].dtype == np.float64 and g["states"].shape[0] == t
            assert g["rewards"][-1] == 1 and g["rewards"][:-1].sum() == 0 and g["dones"][-1] == 1
            ee = g["obs/ee_states"][()]
            np.testing.assert_array_equal(ee[:, :3], g["obs/ee_pos"][()])
            np.testing.assert_array_equal(ee[:, 3:], g["obs/ee_ori"][()])
            np.testing.assert_allclose(g["robot_states"][:, 2:5], ee[:, :3])
            assert np.abs(g["actions"][()]).max() <= 1.0
        assert data.attrs["total"] == total


@pytest.mark.libero
def test_generated_file_reads_with_the_dataset_loader(generated):
    from stemvla.data.libero_hdf5 import read_libero_hdf5

    episodes = read_libero_hdf5(generated)
    assert len(episodes) == 2
    assert episodes[0].frames["observation", "image"].shape[1:] == (3, IMAGE, IMAGE)


@pytest.fixture(scope="module")
def camera_env():
    """One 64x64 camera env of LIBERO-Object task 0, shared by the replay tests (a build takes ~10 s)."""
    from stemvla.envs.expert import make_expert_env

    env = make_expert_env("libero_object", 0, camera_size=IMAGE)
    yield env
    env.close()


@pytest.mark.libero
def test_acceptance_replay_from_init_state_reproduces_success_and_images(generated, camera_env):
    """ACCEPTANCE: set_init_state(init_state) + the stored actions succeed; stored images re-render."""
    from stemvla.envs.expert import restore_fixtures
    from stemvla.recipes.generate_demos import set_cameras

    env = camera_env
    try:
        env.reset()  # a never-reset env renders a few pixels differently (robosuite's reset visuals)
        with h5py.File(generated) as f:
            g = f["data/demo_0"]
            actions, states = g["actions"][()], g["states"][()]
            k = len(states) // 2
            obs = env.regenerate_obs_from_state(states[k])  # rendering a stored state = the stored frame
            np.testing.assert_array_equal(obs["agentview_image"], g["obs/agentview_rgb"][k])
            np.testing.assert_array_equal(obs["robot0_eye_in_hand_image"], g["obs/eye_in_hand_rgb"][k])
            np.testing.assert_allclose(obs["robot0_joint_pos"], g["obs/joint_states"][k])
            init_state = g.attrs["init_state"]
            poses = json.loads(g.attrs["fixture_poses"])
        env.reset()
        restore_fixtures(env, poses)  # reset() re-places fixtures; the flattened state does not hold them
        set_cameras(env, False)
        env.set_init_state(init_state)
        success_at = None
        for t, action in enumerate(actions):
            env.step(action)
            if env.check_success():
                success_at = t
                break
        assert success_at is not None, "replaying the stored actions did not reproduce success"
        assert success_at >= len(actions) - 3
    finally:
        set_cameras(env, True)


def _expert_steps(env, num_steps: int):
    """Settle ``env`` at LIBERO-Object task 0's first init state and run the expert ``num_steps`` steps."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, settle

    settle(env, load_init_states("libero_object", 0)[0])
    expert = ScriptedExpert(env)
    expert.reset()
    for _ in range(num_steps):
        env.step(expert.act())
    return expert


@pytest.mark.libero
def test_replayed_state_renders_the_online_scene(camera_env):
    """The cheap path's premise: rendering a stored state = rendering the live sim at that state."""
    env = camera_env
    expert = _expert_steps(env, 12)
    state = env.sim.get_state().flatten()
    env.sim.forward()
    env.env._update_observables(force=True)
    live = env.env._get_observations()
    env.step(expert.act())  # move on, then come back through the stored state
    replayed = env.regenerate_obs_from_state(state)
    for key in ("agentview_image", "robot0_eye_in_hand_image"):
        np.testing.assert_array_equal(replayed[key], live[key])


@pytest.mark.libero
def test_second_run_skips_finished_work(generated):
    from stemvla.recipes.generate_demos import main

    before = generated.stat().st_mtime_ns
    main(["--suite", "libero_object", "--tasks", "0", "--num-demos", "2", "--workers", "2",
          "--image-size", str(IMAGE), "--out", str(generated.parent), "--no-progress"])  # fmt: skip
    assert generated.stat().st_mtime_ns == before
    assert count_demos(generated) == 2


@pytest.mark.libero
@pytest.mark.parametrize("mode", ["fast", "lowpoly"])
def test_demo_frames_match_the_eval_env_in_each_render_mode(mode):
    """Train/eval consistency of the cheaper render modes: a demo frame rendered the way collect_slot
    does (apply_render_mode + render_states) equals the frame make_libero_env(render_mode=mode) shows
    at that state."""
    from stemvla.data.libero_hdf5 import _to_chw
    from stemvla.envs.expert import make_expert_env
    from stemvla.envs.libero import apply_render_mode, make_libero_env
    from stemvla.recipes.generate_demos import CAMERAS, render_states

    expert_env = make_expert_env("libero_object", 0, camera_size=IMAGE, camera_names=tuple(CAMERAS))
    eval_env = make_libero_env("libero_object", 0, image_size=IMAGE, render_mode=mode, init_state_ids=[0])
    try:
        _expert_steps(expert_env, 8)
        state = expert_env.sim.get_state().flatten()
        expert_env.sim._render_context_offscreen.gl_ctx.make_current()
        default = render_states(expert_env, state[None])
        apply_render_mode(expert_env.sim, mode)
        cheap = render_states(expert_env, state[None])

        eval_env.reset()
        lib = eval_env.base_env
        lib._make_current()
        shown = lib._read_obs(lib._env.regenerate_obs_from_state(state), success=False)
        for cam, key in (("agentview_rgb", "image"), ("eye_in_hand_rgb", "wrist_image")):
            demo_frame = _to_chw(cheap[cam], flip=True)[0]  # how the HDF5 reader loads it
            assert torch_equal(demo_frame, shown["observation", key]), cam
            assert not np.array_equal(default[cam], cheap[cam])  # the mode really changed the pixels
    finally:
        eval_env.close()
        expert_env.close()


@pytest.mark.libero
def test_render_mode_at_compile_makes_one_cheap_context_per_hard_reset_with_the_same_frames():
    """The demo workers' hard resets: with render_mode_at_compile the context a reset makes already
    has MSAA off and the decimated meshes (no second context), and the frames equal those of
    applying the mode after the reset (the previous way)."""
    from stemvla.envs.expert import make_expert_env
    from stemvla.envs.libero import apply_render_mode, render_mode_at_compile
    from stemvla.recipes.generate_demos import CAMERAS, render_states

    def hard_reset_env(hooked: bool):
        env = make_expert_env(
            "libero_object", 0, camera_size=IMAGE, camera_names=tuple(CAMERAS), hard_reset=True
        )
        if hooked:
            render_mode_at_compile(env, "lowpoly")
        np.random.seed(3)  # the same object and fixture placements in both envs
        env.reset()
        return env

    hooked, plain = hard_reset_env(True), hard_reset_env(False)
    try:
        context = hooked.sim._render_context_offscreen
        assert context.con.offSamples == 0  # made without MSAA: fast_render keeps it
        faces = int(hooked.sim.model._model.mesh_facenum.sum())
        assert faces < int(plain.sim.model._model.mesh_facenum.sum())  # decimated before the context
        apply_render_mode(hooked.sim, "lowpoly")
        assert hooked.sim._render_context_offscreen.con is context.con  # not rebuilt
        assert int(hooked.sim.model._model.mesh_facenum.sum()) == faces  # not decimated twice
        apply_render_mode(plain.sim, "lowpoly")
        state = hooked.sim.get_state().flatten()
        np.testing.assert_array_equal(state, plain.sim.get_state().flatten())
        hooked.sim._render_context_offscreen.gl_ctx.make_current()  # two GL contexts in one process
        frames_hooked = render_states(hooked, state[None])
        plain.sim._render_context_offscreen.gl_ctx.make_current()
        frames_plain = render_states(plain, state[None])
        for cam in ("agentview_rgb", "eye_in_hand_rgb"):
            np.testing.assert_array_equal(frames_hooked[cam], frames_plain[cam], err_msg=cam)
    finally:
        hooked.close()
        plain.close()


def torch_equal(a, b) -> bool:
    return bool((a == b).all())
