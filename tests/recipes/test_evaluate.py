"""Evaluation recipe: Wilson intervals, summaries and tables, CLI errors, and a real LIBERO smoke run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stemvla.configs.train import ConfigError, EvalConfig
from stemvla.recipes import evaluate
from stemvla.recipes.common import run_cli


def test_wilson_interval() -> None:
    lo, hi = evaluate.wilson_interval(40, 50)
    assert lo == pytest.approx(0.6696, abs=1e-4) and hi == pytest.approx(0.8875, abs=1e-4)
    assert evaluate.wilson_interval(0, 50)[0] == 0.0 and evaluate.wilson_interval(50, 50)[1] == 1.0
    assert evaluate.wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = evaluate.wilson_interval(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2
    lo, hi = evaluate.wilson_interval(25, 50)
    assert lo + hi == pytest.approx(1.0)


def test_summary_and_markdown_report_the_protocol() -> None:
    cfg = EvalConfig(tasks=(0, 1), num_episodes=2, replan_every=3)
    results = [
        evaluate.EpisodeResult("libero_object", t, i, ok, 100, 1.0)
        for t, i, ok in [(0, 0, True), (0, 1, True), (1, 0, False), (1, 1, True)]
    ]
    summary = evaluate.summarize(results, cfg)
    assert summary["success_rate"] == 0.75 and summary["tasks"]["0"]["success_rate"] == 1.0
    assert summary["protocol"]["replan_every"] == 3 and summary["protocol"]["max_steps"] == 280
    table = evaluate.markdown_table(summary)
    assert "Replan every 3 steps" in table and "| libero_object | 1 |  | 50.0% |" in table


def test_still_history_hides_the_past_frames_from_the_policy_and_is_reported() -> None:
    import torch

    from stemvla import keys, make_stemvla
    from stemvla.synthetic import synthetic_batch
    from tests._actors import condition_sensitive

    policy = condition_sensitive(make_stemvla("tiny", actor="flow"))
    batch = synthetic_batch(policy.config, 2)
    moved = batch.clone()
    moved[keys.HISTORY_IMAGE][:, :-1] = torch.randint(
        0, 256, moved[keys.HISTORY_IMAGE][:, :-1].shape, dtype=torch.uint8
    )

    def chunk(module, td):
        torch.manual_seed(1)  # the same initial noise
        return module(td.clone())[keys.ACTION_CHUNK]

    plain = evaluate.InferencePolicy(policy, amp=False)
    still = evaluate.InferencePolicy(policy, amp=False, still_history=True)
    assert not torch.equal(chunk(plain, batch), chunk(plain, moved))  # the past frames matter ...
    assert torch.equal(chunk(still, batch), chunk(still, moved))  # ... and are not seen
    assert torch.equal(chunk(still, batch), chunk(plain, evaluate.still_history(batch)))
    before = moved[keys.HISTORY_IMAGE].clone()
    evaluate.still_history(moved)
    assert torch.equal(moved[keys.HISTORY_IMAGE], before)  # the caller's entries are left as they were
    cfg = EvalConfig(num_episodes=1, still_history=True)
    summary = evaluate.summarize([evaluate.EpisodeResult("libero_object", 0, 0, True, 10, 1.0)], cfg)
    assert summary["protocol"]["still_history"] is True
    assert "Still history" in evaluate.markdown_table(summary)
    assert "still_history" not in evaluate.summarize([], EvalConfig())["protocol"]


def test_eval_config_and_cli_errors(tmp_path: Path, capsys) -> None:
    cfg = evaluate.eval_config_from({"suite": "libero_goal", "tasks": [1, 2]}, {"num_episodes": "5"})
    assert (cfg.suite, cfg.tasks, cfg.num_episodes, evaluate.max_steps_for(cfg)) == (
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


def test_actor_settings_are_changed_validated_and_reported() -> None:
    from stemvla import make_stemvla

    policy = make_stemvla("tiny", actor="flow")
    fewer = evaluate.with_actor_settings(policy, {"num_inference_steps": "3"})
    assert fewer.actor.num_inference_steps == 3 and policy.actor.num_inference_steps == 10  # a copy
    assert evaluate.actor_settings(fewer) == {
        "class": "FlowMatchingActor",
        "num_inference_steps": 3,
        "clip_sample": 1.5,
    }
    with pytest.raises(ConfigError, match=r"unknown settings \['steps'\]"):
        evaluate.with_actor_settings(policy, {"steps": "3"})
    summary = evaluate.summarize([], EvalConfig(), actor=evaluate.actor_settings(fewer))
    assert "Actor: FlowMatchingActor (num_inference_steps=3, clip_sample=1.5)." in evaluate.markdown_table(
        summary
    )


@pytest.mark.libero
def test_evaluate_in_libero_is_reproducible(tmp_path: Path, tiny_checkpoint: Path) -> None:
    ckpt = tiny_checkpoint
    args = ["max_steps=6", "replan_every=2", "num_videos=1", "amp=false", "seed=3"]
    assert evaluate.main([str(ckpt), "num_episodes=2", *args, f"out_dir={tmp_path / 'a'}"]) == 0
    first = json.loads((tmp_path / "a" / "results.json").read_text())
    assert first["episodes"] == 2 and first["protocol"]["replan_every"] == 2
    assert [e["init_state_id"] for e in first["episodes_detail"]] == [0, 1]
    assert all(e["steps"] == 6 for e in first["episodes_detail"])
    assert len(list((tmp_path / "a" / "videos").glob("*.mp4"))) == 1
    assert (tmp_path / "a" / "results.md").read_text().startswith("Replan every 2 steps")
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


def test_instruction_modes_and_perturbations_are_checked_in_one_line() -> None:
    with pytest.raises(
        ConfigError, match=r"instruction='swap'.*expected one of \('own', 'swapped', 'blank'\)"
    ):
        evaluate.check_protocol(EvalConfig(instruction="swap"))
    with pytest.raises(ConfigError, match=r"perturbation='position'.*'swap', 'lan', 'object', 'task'"):
        evaluate.check_protocol(EvalConfig(perturbation="position"))
    with pytest.raises(ConfigError, match=r"swapped needs at least two tasks.*tasks=\(0,\)"):
        evaluate.check_protocol(EvalConfig(tasks=(0,), instruction="swapped"))
    evaluate.check_protocol(EvalConfig(tasks=(0, 3), instruction="blank", perturbation="lan"))


def test_summary_and_table_name_each_task_instruction_and_scene() -> None:
    cfg = EvalConfig(suite="libero_goal", tasks=(1, 7), instruction="swapped")
    protocols = {
        1: evaluate.TaskProtocol("libero_goal", 1, "put the bowl on the stove", 7),
        7: evaluate.TaskProtocol("libero_goal", 7, "turn on the stove", 1),
    }
    results = [evaluate.EpisodeResult("libero_goal", t, 0, t == 7, 50, 1.0) for t in (1, 7)]
    summary = evaluate.summarize(results, cfg, protocols)
    assert summary["protocol"]["instruction"] == "swapped" and summary["protocol"]["perturbation"] == ""
    assert summary["tasks"]["7"]["instruction"] == "turn on the stove"
    assert summary["tasks"]["7"]["init_states_task"] == 1
    table = evaluate.markdown_table(summary)
    assert "Swapped instructions" in table
    assert '| libero_goal | 7 | "turn on the stove" (init states of task 1) | 100.0% |' in table


@pytest.mark.libero
def test_task_protocol_swaps_cyclically_blanks_and_reads_libero_pro_instructions() -> None:
    swapped = EvalConfig(suite="libero_goal", tasks=(1, 7, 8), instruction="swapped")
    got = [evaluate.task_protocol(swapped, t) for t in (1, 7, 8)]
    assert [p.init_states_task for p in got] == [7, 8, 1]
    assert [p.instruction for p in got] == [
        "put the bowl on the stove",
        "turn on the stove",
        "put the bowl on the plate",
    ]
    blank = evaluate.task_protocol(EvalConfig(suite="libero_goal", instruction="blank"), 1)
    assert blank.instruction == "" and blank.init_states_task == 1
    # LIBERO-PRO keeps a changed task's instruction in its BDDL only (the registry's is the old one)
    changed = evaluate.task_protocol(EvalConfig(suite="libero_goal", perturbation="task"), 1)
    assert changed.env_suite == "libero_goal_task" and changed.instruction == "put the plate on the stove"
    moved = evaluate.task_protocol(EvalConfig(suite="libero_goal", perturbation="swap"), 1)
    assert moved.env_suite == "libero_goal_swap" and moved.instruction == "put the bowl on the stove"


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
