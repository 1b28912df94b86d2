"""Offline BC recipe: config CLI, checkpoint format and round trip, end-to-end training, resume, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import stemvla
from stemvla import make_stemvla
from stemvla.configs.train import ConfigError, parse_overrides, train_config
from stemvla.data.stats import DatasetStats, FieldStats
from stemvla.recipes import offline_bc
from stemvla.training import (
    MODEL_FILE,
    RNG_FILE,
    TRAIN_WEIGHTS_FILE,
    TRAINER_FILE,
    run_cli,
    save_checkpoint,
    set_pointer,
)

FAST = ["final_eval=false", "model.camera_size=32", "log.progress=false", "data.cache_features=false"]


def write_demo_file(path: Path, lengths=(14, 12, 13, 12), size: int = 32) -> Path:
    """A small LIBERO-schema HDF5 file (released-dataset layout, OpenGL image convention)."""
    rng = np.random.default_rng(0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": "pick up the bowl"})
        data.attrs["macros_image_convention"] = "opengl"
        for i, n in enumerate(lengths):
            demo = data.create_group(f"demo_{i}")
            actions = rng.uniform(-1, 1, (n, 7))
            actions[:, 6] = np.where(np.arange(n) < n // 2, -1.0, 1.0)
            demo.create_dataset("actions", data=actions)
            obs = demo.create_group("obs")
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                obs.create_dataset(cam, data=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8))
            obs.create_dataset("ee_states", data=rng.normal(size=(n, 6)))
            obs.create_dataset("gripper_states", data=rng.normal(size=(n, 2)))
            obs.create_dataset("joint_states", data=np.zeros((n, 7)))
    return path


@pytest.fixture
def demo_dir(tmp_path: Path) -> Path:
    write_demo_file(tmp_path / "data" / "pick_up_the_bowl_demo.hdf5")
    return tmp_path / "data"


def _stats() -> DatasetStats:
    x = torch.linspace(-1, 1, 20)[:, None]
    action = FieldStats.compute(torch.cat([x.repeat(1, 6) * 0.5, x.sign()], dim=1))
    state = FieldStats.compute(torch.randn(20, 8, generator=torch.Generator().manual_seed(0)))
    return DatasetStats(action=action, state=state, num_frames=20, data_fingerprint="test")


def _cli_error(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        run_cli(main, argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


# ------------------------------------------------------------------------------------------------ config
def test_config_presets_and_overrides() -> None:
    cfg = train_config("quick", **parse_overrides(["optim.lr=1e-3", "data.tasks=[0,2]", "resume=true"]))
    assert (cfg.optim.lr, cfg.data.tasks, cfg.resume) == (1e-3, (0, 2), True)
    paper = train_config("paper")
    assert (paper.optim.batch_size, paper.optim.epochs, paper.optim.lr, paper.optim.head_lr) == (
        20,
        40,
        6e-4,
        1.5e-4,
    )
    assert (paper.optim.weight_decay, paper.optim.warmup_fraction) == (1e-4, 0.05)
    default = train_config("default")  # trained and evaluated on frames rendered the same way
    assert default.data.render_mode == default.eval.render_mode == "lowpoly"
    cfg = offline_bc.parse_cli(["quick", "model.backbone.num_layers=3"])
    assert cfg.model_overrides["backbone.num_layers"] == 3
    assert type(cfg).from_dict(cfg.to_dict()) == cfg


def test_unknown_key_and_bad_value_are_one_line(capsys) -> None:
    with pytest.raises(ConfigError, match="'optim.lrr'; the closest valid key is 'optim.lr'"):
        train_config("quick", **{"optim.lrr": "1"})
    with pytest.raises(ConfigError, match="seed: expected an int, got 'abc'"):
        train_config("quick", seed="abc")
    err = _cli_error(offline_bc.main, ["quick", "optimm.lr=1"], capsys)
    assert "unknown config key 'optimm.lr'" in err and "optim.lr" in err
    err = _cli_error(
        offline_bc.main, ["quick", "model.backbone.nope=1", *FAST, "data.source=synthetic"], capsys
    )
    assert "nope" in err


# ------------------------------------------------------------------------------------------------ end to end
def test_end_to_end_writes_run_dir_then_resumes(demo_dir: Path, tmp_path: Path, capsys) -> None:
    runs = tmp_path / "runs"
    base = [
        "quick",
        f"data.source={demo_dir}",
        f"out_dir={runs}",
        "run_name=r",
        *FAST,
        "data.val_fraction=0.25",
        "data.image_shift=4",
    ]
    assert offline_bc.main([*base, "optim.max_steps=4", "checkpoint_every=2", "val_every=2"]) == 0
    run = runs / "r"
    best = json.loads((run / "checkpoints" / "BEST").read_text())["checkpoint"]
    latest = json.loads((run / "checkpoints" / "LATEST").read_text())["checkpoint"]
    assert latest == "step_0000004" and (run / "checkpoints" / best / MODEL_FILE).is_file()
    assert (run / "logs" / "scalars" / "train_loss.csv").is_file()
    assert (run / "logs" / "scalars" / "val_loss.csv").is_file()
    assert (run / "loss.png").stat().st_size > 1000
    state = json.loads((run / "checkpoints" / latest / TRAINER_FILE).read_text())
    assert state["step"] == 4
    rng = torch.load(run / "checkpoints" / latest / RNG_FILE, weights_only=True)
    assert {"python", "numpy", "torch_cpu"} <= set(rng["global"]) and {"sampler", "augment"} <= set(
        rng["streams"]
    )
    summary = json.loads((run / "summary.json").read_text())  # provenance: which data, which code
    assert len(summary["data"]["fingerprint"]) >= 16 and summary["data"]["train_frames"] > 0
    assert summary["data"]["train_episodes"] < summary["data"]["episodes"]  # val_fraction=0.25
    assert summary["code"]["version"] == stemvla.__version__
    # the phases are timed apart: data preparation, then the training loop, inside the whole run
    assert summary["prepare_time_s"] >= 0 and summary["train_time_s"] > 0
    assert summary["prepare_time_s"] + summary["train_time_s"] <= summary["wall_time_s"] + 0.2
    config = json.loads((run / "config.json").read_text())["train"]
    assert config["optim"]["geometry_coeff"] == 0.1  # the DiT's weight, recorded as a number
    # resume continues from the saved step, with the saved optimizer, schedule and config: only the
    # run and the new step count are on the command line
    capsys.readouterr()
    assert offline_bc.main([f"out_dir={runs}", "run_name=r", "resume=true", "optim.max_steps=6"]) == 0
    out = capsys.readouterr().out
    assert "resumed from" in out and "(saved vs now): optim.max_steps: 4 vs 6" in out
    state = json.loads((run / "checkpoints" / "step_0000006" / TRAINER_FILE).read_text())
    assert state["step"] == 6
    resumed = json.loads((run / "config.json").read_text())["train"]
    assert (resumed["preset"], resumed["data"]["image_shift"], resumed["checkpoint_every"]) == ("quick", 4, 2)
    steps = [int(line.split(",")[0]) for line in (run / "logs/scalars/train_loss.csv").read_text().split()]
    assert max(steps) == 6 and steps.count(6) == 1
    # fine-tuning from that checkpoint; a mismatched architecture is refused in one line
    out = offline_bc.main([*base[:3], "run_name=ft", *FAST, "optim.max_steps=1", f"init_from={run}"])
    assert out == 0
    err = _cli_error(
        offline_bc.main, [*base[:3], "run_name=x", *FAST, f"init_from={run}", "model.hidden_size=48"], capsys
    )
    assert "hidden_size: 32 vs 48" in err


def test_resume_takes_the_runs_saved_config(tmp_path: Path, capsys) -> None:
    """A flow run saved at FSGWP weight 0.3 resumes at 0.3, though the flow default is now 0.1."""
    runs = tmp_path / "runs"
    saved = train_config("quick", actor="flow", **{"optim.geometry_coeff": "0.3", "seed": "5"})
    run = runs / "old"
    ckpt = save_checkpoint(
        run / "checkpoints" / "step_0000002", make_stemvla("tiny", actor="flow"), train_config=saved
    )
    set_pointer(run, "LATEST", ckpt)
    cfg = offline_bc.parse_cli([f"out_dir={runs}", "resume=true", "optim.max_steps=9"])  # newest run
    assert (cfg.run_name, cfg.resume, cfg.actor, cfg.seed) == ("old", True, "flow", 5)
    assert (cfg.optim.geometry_coeff, cfg.optim.max_steps, cfg.out_dir) == (0.3, 9, str(runs))
    err = _cli_error(offline_bc.main, ["default", f"out_dir={runs}", "run_name=old", "resume=true"], capsys)
    assert "preset 'quick', not 'default'" in err


def test_ema_run_saves_averaged_weights_and_resumes_from_raw_ones(
    demo_dir: Path, tmp_path: Path, capsys
) -> None:
    from safetensors.torch import load_file

    runs = tmp_path / "runs"
    base = ["quick", f"data.source={demo_dir}", f"out_dir={runs}", "run_name=e", *FAST, "optim.lr=1e-2"]
    assert offline_bc.main([*base, "optim.max_steps=4", "checkpoint_every=2", "optim.ema_decay=0.5"]) == 0
    ckpt = runs / "e" / "checkpoints" / "step_0000004"
    averaged, raw = load_file(str(ckpt / MODEL_FILE)), load_file(str(ckpt / TRAIN_WEIGHTS_FILE))
    assert raw and set(raw) <= set(averaged)
    assert any(not torch.equal(averaged[k], raw[k]) for k in raw)  # the EMA lags the trained weights
    assert json.loads((ckpt / TRAINER_FILE).read_text())["ema_updates"] == 4
    # resume continues the optimizer from the raw weights and the EMA from its own
    assert offline_bc.main([*base, "optim.max_steps=6", "optim.ema_decay=0.5", "resume=true"]) == 0
    assert "resumed from" in capsys.readouterr().out
    state = json.loads((runs / "e" / "checkpoints" / "step_0000006" / TRAINER_FILE).read_text())
    assert state["ema_updates"] == 6
    # a run saved without EMA cannot resume with it: one line
    assert offline_bc.main([*base[:2], f"out_dir={runs}", "run_name=n", *FAST, "optim.max_steps=2"]) == 0
    err = _cli_error(
        offline_bc.main,
        [
            *base[:2],
            f"out_dir={runs}",
            "run_name=n",
            *FAST,
            "optim.max_steps=3",
            "optim.ema_decay=0.5",
            "resume=true",
        ],
        capsys,
    )
    assert TRAIN_WEIGHTS_FILE in err and "ema_decay=0" in err


def test_bad_data_sources_are_one_line(tmp_path: Path, capsys) -> None:
    common = ["quick", f"out_dir={tmp_path / 'runs'}", *FAST]
    err = _cli_error(offline_bc.main, [*common, f"data.source={tmp_path / 'missing'}"], capsys)
    assert "does not exist" in err
    (tmp_path / "empty").mkdir()
    err = _cli_error(offline_bc.main, [*common, f"data.source={tmp_path / 'empty'}"], capsys)
    assert "empty dataset" in err
    bad = tmp_path / "bad" / "x_demo.hdf5"
    bad.parent.mkdir()
    bad.write_bytes(b"not an hdf5 file")
    err = _cli_error(offline_bc.main, [*common, f"data.source={bad.parent}"], capsys)
    assert "cannot open the HDF5 file" in err
    err = _cli_error(offline_bc.main, [*common, "resume=true", "run_name=nothing"], capsys)
    assert "has no checkpoint" in err


def test_suite_presets_train_one_policy_on_every_task_of_a_suite() -> None:
    for name, suite in {
        "spatial": "libero_spatial",
        "object": "libero_object",
        "goal": "libero_goal",
    }.items():
        cfg = train_config(f"{name}-suite")
        assert (cfg.data.suite, cfg.eval.suite) == (suite, suite)
        assert cfg.data.tasks == cfg.eval.tasks == tuple(range(10))
        assert cfg.eval.num_episodes == 50 and cfg.model == "small" and cfg.preset == f"{name}-suite"
    long = train_config("long-suite")
    assert (
        long.data.suite == "libero_10" and long.optim.max_steps > train_config("goal-suite").optim.max_steps
    )


@pytest.mark.libero
def test_suite_quick_trains_on_two_tasks_with_their_instructions_and_reports_each(tmp_path: Path) -> None:
    from stemvla.data.libero_hdf5 import LiberoHDF5Dataset

    runs = tmp_path / "runs"
    argv = [
        "suite-quick",
        f"data.cache_dir={tmp_path / 'cache'}",
        f"out_dir={runs}",
        "run_name=s",
        "data.num_demos=1",
        "optim.max_steps=2",
        "eval.max_steps=4",
        "eval.num_videos=0",
        "log.progress=false",
    ]
    assert offline_bc.main(argv) == 0
    files = sorted((tmp_path / "cache" / "demos").rglob("*_demo.hdf5"))
    assert [f.name for f in files] == ["put_the_bowl_on_the_stove_demo.hdf5", "turn_on_the_stove_demo.hdf5"]
    assert sorted(LiberoHDF5Dataset(files).instructions) == ["put the bowl on the stove", "turn on the stove"]
    summary = json.loads((runs / "s" / "eval" / "results.json").read_text())
    assert summary["suite"] == "libero_goal" and summary["episodes"] == 2
    assert {k: t["instruction"] for k, t in summary["tasks"].items()} == {
        "1": "put the bowl on the stove",
        "7": "turn on the stove",
    }
    assert '| libero_goal | 7 | "turn on the stove" |' in (runs / "s" / "eval" / "results.md").read_text()
