"""The evaluate recipe end to end: its config and CLI errors, and real LIBERO runs (results, videos,
instruction modes, LIBERO-PRO)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stemvla.configs.train import ConfigError
from stemvla.evaluation import max_steps_for
from stemvla.recipes import evaluate
from stemvla.recipes.common import run_cli


def test_eval_config_and_cli_errors(tmp_path: Path, capsys) -> None:
    cfg = evaluate.eval_config_from({"suite": "libero_goal", "tasks": [1, 2]}, {"num_episodes": "5"})
    assert (cfg.suite, cfg.tasks, cfg.num_episodes, max_steps_for(cfg)) == (
        "libero_goal",
        (1, 2),
        5,
        300,
    )
    with pytest.raises(ConfigError, match="'episodes'; the closest valid key is 'num_episodes'"):
        evaluate.eval_config_from(None, {"episodes": "5"})
    with pytest.raises(SystemExit) as exc:
        run_cli(evaluate.main, [str(tmp_path / "missing")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: checkpoint not found") and "\n" not in err


@pytest.mark.libero
def test_evaluate_in_libero_is_reproducible(tmp_path: Path, tiny_checkpoint: Path) -> None:
    ckpt = tiny_checkpoint
    args = ["max_steps=6", "replan_every=2", "num_videos=1", "amp=false", "seed=3"]
    assert evaluate.main([str(ckpt), "num_episodes=2", *args, f"out_dir={tmp_path / 'a'}"]) == 0
    first = json.loads((tmp_path / "a" / "results.json").read_text())
    assert first["episodes"] == 2 and first["protocol"]["replan_every"] == 2
    assert [e["init_state_id"] for e in first["episodes_detail"]] == [0, 1]
    assert all(e["steps"] == 6 for e in first["episodes_detail"])
    # LIBERO-Object goals are one predicate; six steps of a tiny policy meet none of them
    assert [(e["goals_met"], e["num_goals"]) for e in first["episodes_detail"]] == [(0, 1), (0, 1)]
    assert (first["goals_met"], first["goals"]) == (0, 2)
    assert len(list((tmp_path / "a" / "videos").glob("*.mp4"))) == 1
    assert (tmp_path / "a" / "results.md").read_text().startswith("Replan every 2 steps")
    assert first["env_steps"] == 12 and first["env_steps_per_s"] > 0
    assert "Speed: 12 env steps in" in (tmp_path / "a" / "results.md").read_text()
    assert evaluate.main([str(ckpt), "num_episodes=1", *args, f"out_dir={tmp_path / 'b'}"]) == 0
    again = json.loads((tmp_path / "b" / "results.json").read_text())
    assert again["episodes_detail"][0] == first["episodes_detail"][0]
    # a sampler setting changed for this evaluation only: reported, and the actions change
    assert first["actor"]["num_inference_steps"] != 2
    over = ["actor.num_inference_steps=2", f"out_dir={tmp_path / 'c'}"]
    assert evaluate.main([str(ckpt), "num_episodes=1", *args, *over]) == 0
    fewer = json.loads((tmp_path / "c" / "results.json").read_text())
    assert fewer["actor"]["num_inference_steps"] == 2
    assert fewer["episodes_detail"][0]["action_checksum"] != first["episodes_detail"][0]["action_checksum"]


@pytest.mark.libero
def test_parallel_envs_run_each_worker_through_its_own_init_states(
    tmp_path: Path, tiny_checkpoint: Path
) -> None:
    ckpt = tiny_checkpoint
    # lowpoly, as the default run: each worker decimates its own model
    args = ["max_steps=5", "replan_every=2", "num_videos=3", "amp=false", "render_mode=lowpoly"]
    assert evaluate.main([str(ckpt), "num_episodes=4", "num_envs=2", *args, f"out_dir={tmp_path / 'p'}"]) == 0
    summary = json.loads((tmp_path / "p" / "results.json").read_text())
    detail = summary["episodes_detail"]
    assert [e["init_state_id"] for e in detail] == [0, 1, 2, 3]  # reported in init-state order
    assert all(e["steps"] == 5 and e["action_checksum"] > 0 for e in detail)
    assert len(set(e["action_checksum"] for e in detail)) == 4  # four different episodes
    assert sorted(p.name.split("_init")[1][0] for p in (tmp_path / "p" / "videos").glob("*.mp4")) == [
        "0",
        "1",
        "2",
    ]


@pytest.mark.libero
def test_swapped_instructions_and_a_libero_pro_suite_run_in_libero(
    tmp_path: Path, tiny_checkpoint: Path
) -> None:
    args = [
        "suite=libero_goal",
        "tasks=(1,7)",
        "num_episodes=1",
        "max_steps=3",
        "replan_every=2",
        "num_videos=0",
    ]
    out = tmp_path / "swapped"
    assert evaluate.main([str(tiny_checkpoint), *args, "instruction=swapped", f"out_dir={out}"]) == 0
    summary = json.loads((out / "results.json").read_text())
    assert summary["episodes"] == 2 and summary["protocol"]["instruction"] == "swapped"
    assert summary["tasks"]["1"]["init_states_task"] == 7 and summary["tasks"]["7"]["init_states_task"] == 1
    assert summary["policy"] == {"actor": "dit", "use_history": True, "use_fsgwp": True}
    out = tmp_path / "pro"
    assert evaluate.main([str(tiny_checkpoint), *args, "perturbation=task", f"out_dir={out}"]) == 0
    summary = json.loads((out / "results.json").read_text())
    assert summary["protocol"]["perturbation"] == "task"
    assert summary["tasks"]["1"]["instruction"] == "put the plate on the stove"
    assert "LIBERO-PRO perturbation: task." in (out / "results.md").read_text()


@pytest.mark.libero
def test_videos_show_both_cameras_larger_than_the_policy_sees(tmp_path: Path, tiny_checkpoint: Path) -> None:
    import imageio.v3 as iio

    from stemvla.training import load_policy

    size = load_policy(tiny_checkpoint).config.camera_size
    args = ["num_episodes=2", "max_steps=4", "replan_every=2", "num_videos=1", "video_size=256"]
    args.append("settle_steps=1")
    out = tmp_path / "v"
    assert evaluate.main([str(tiny_checkpoint), *args, "render_mode=lowpoly", f"out_dir={out}"]) == 0
    videos = list((out / "videos").glob("*.mp4"))
    assert [p.name for p in videos] == ["libero_object_task0_init0_fail.mp4"]  # recorded episodes only
    frames = iio.imread(videos[0])
    assert frames.shape[2] >= 512 and frames.shape[1] >= 256  # agentview | wrist, 256 px each
    assert len(frames) == 1 + 4 + 20 - 1  # reset frame + 4 steps, the last held 1 s at 20 fps
    assert size < 256 and load_policy(tiny_checkpoint).config.camera_size == size  # the policy's own size
