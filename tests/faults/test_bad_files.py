"""Bad files and bad command-line values get one ``error:`` line that names the file or key, what
was expected and what was found, and leave nothing half-done behind. One test per fault; the faults
tested elsewhere are listed in docs/faults.md (truncated / non-HDF5 / mis-shaped LIBERO files in
tests/data/test_errors.py, feature caches in tests/data/test_feature_cache.py, ...)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from stemvla import make_stemvla, training
from stemvla.data.errors import StemVLADataError
from stemvla.data.lerobot import frame_table_from_lerobot
from stemvla.data.stats import DatasetStats, FieldStats
from stemvla.recipes import evaluate, generate_demos, offline_bc, online_finetune
from stemvla.training import MODEL_FILE, OPTIMIZER_FILE, RNG_FILE, STATS_FILE, TRAINER_FILE

FAST = [
    "quick", "data.source=synthetic", "final_eval=false", "model.camera_size=32", "log.progress=false",
    "data.cache_features=false", "threads=1", "val_every=0",
]  # fmt: skip


def _one_line(main, argv, capsys, code: int = 2) -> str:
    with pytest.raises(SystemExit) as exc:
        training.run_cli(main, argv)
    assert exc.value.code == code
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    return training.save_checkpoint(tmp_path / "ckpt", make_stemvla("tiny"))


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    """A finished 2-step offline_bc run (synthetic data), copied by the tests that break it."""
    out = tmp_path_factory.mktemp("runs")
    offline_bc.main([*FAST, f"out_dir={out}", "run_name=r", "optim.max_steps=2", "checkpoint_every=2"])
    return out / "r"


def _copy(run: Path, tmp_path: Path) -> tuple[Path, Path]:
    shutil.copytree(run, tmp_path / "runs" / "r")
    ckpt = training.resolve_checkpoint(tmp_path / "runs" / "r", prefer=training.LATEST)
    return tmp_path / "runs", ckpt


# ------------------------------------------------------------------------------------------------ checkpoints
@pytest.mark.parametrize("damage", ["truncated", "not safetensors"])
def test_a_damaged_model_safetensors_is_one_line(checkpoint, capsys, damage) -> None:
    data = (checkpoint / MODEL_FILE).read_bytes()
    (checkpoint / MODEL_FILE).write_bytes(data[: len(data) // 2] if damage == "truncated" else b"<html>")
    err = _one_line(evaluate.main, [str(checkpoint), "num_episodes=1"], capsys)
    assert f"{checkpoint / MODEL_FILE}: not a complete safetensors file" in err


@pytest.mark.parametrize("name", [MODEL_FILE, OPTIMIZER_FILE, RNG_FILE, TRAINER_FILE])
def test_resuming_from_a_truncated_checkpoint_file_is_one_line(trained_run, tmp_path, capsys, name) -> None:
    runs, ckpt = _copy(trained_run, tmp_path)
    data = (ckpt / name).read_bytes()
    (ckpt / name).write_bytes(data[: len(data) // 3])
    before = sorted(p.name for p in (ckpt.parent).iterdir())
    err = _one_line(
        offline_bc.main, [f"out_dir={runs}", "run_name=r", "resume=true", "optim.max_steps=3"], capsys
    )
    assert str(ckpt / name) in err
    assert sorted(p.name for p in (ckpt.parent).iterdir()) == before  # nothing new written


def test_resuming_with_another_model_config_is_one_line(trained_run, tmp_path, capsys) -> None:
    runs, ckpt = _copy(trained_run, tmp_path)
    argv = [f"out_dir={runs}", "run_name=r", "resume=true", "optim.max_steps=3", "model.hidden_size=48"]
    err = _one_line(offline_bc.main, argv, capsys)
    assert f"checkpoint {ckpt}" in err and "hidden_size: 32 vs 48" in err


def test_checkpoint_stats_of_other_data_are_one_line(checkpoint, capsys) -> None:
    """stats.json from a 5-D action dataset next to a 7-D policy."""
    x = torch.randn(20, 5, generator=torch.Generator().manual_seed(0))
    DatasetStats(FieldStats.compute(x), FieldStats.compute(torch.randn(20, 8)), 20, "other").save(
        checkpoint / STATS_FILE
    )
    err = _one_line(evaluate.main, [str(checkpoint), "num_episodes=1"], capsys)
    assert f"{checkpoint / STATS_FILE}: action statistics have 5 dims" in err and "action_dim=7" in err


# ------------------------------------------------------------------------------------------------ datasets
def test_a_lerobot_dataset_missing_a_column_names_it() -> None:
    frames = TensorDict({"episode": torch.zeros(4, dtype=torch.long), "action": torch.zeros(4, 7)}, [4])
    with pytest.raises(
        StemVLADataError, match=r"observation/image: missing column \(have \['action', 'episode'\]\)"
    ):
        frame_table_from_lerobot(frames)


def test_a_stats_cache_of_other_data_is_recomputed_not_used(tmp_path) -> None:
    """The frame store's stats.json from other data (another fingerprint) is replaced, atomically."""
    from stemvla.configs.train import train_config
    from stemvla.data.stats import load_or_compute_stats
    from stemvla.data.store import build_frame_store
    from stemvla.training.bc_data import synthetic_source

    cfg = train_config("quick")
    store = build_frame_store(synthetic_source(cfg, 16), tmp_path / "store")
    path = tmp_path / "stats.json"
    x = torch.randn(20, 7)
    DatasetStats(FieldStats.compute(x), FieldStats.compute(torch.randn(20, 8)), 20, "someone else's").save(
        path
    )
    stats = load_or_compute_stats(store, path)
    assert (
        stats.data_fingerprint == store.fingerprint and DatasetStats.load(path).num_frames == store.num_frames
    )
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


# ------------------------------------------------------------------------------------------------ command lines
@pytest.mark.parametrize(
    "arg, expected",
    [
        ("optim.batch_size=-1", "'optim.batch_size': expected an integer >= 1, got -1"),
        ("optim.batch_size=abc", "offline_bc: optim.batch_size: expected an int, got 'abc'"),
        ("optim.lr=0", "'optim.lr': expected a number in (0, inf], got 0.0"),
        ("data.val_fraction=1.5", "'data.val_fraction': expected a number in [0, 1), got 1.5"),
        ("data.image_shift=-2", "'data.image_shift': expected an integer >= 0, got -2"),
        ("checkpoint_every=-1", "'checkpoint_every': expected an integer >= 0, got -1"),
        ("eval.num_episodes=0", "'eval.num_episodes': expected an integer in [1, 50]"),
        ("eval.tasks=(-1,)", "'eval.tasks': expected task ids >= 0, got (-1,)"),
        ("select_by=best", "select_by: expected one of 'success', 'val_loss', 'last', got 'best'"),
    ],
)
def test_offline_bc_bad_values_are_one_line_and_create_no_run(tmp_path, capsys, arg, expected) -> None:
    err = _one_line(offline_bc.main, [*FAST, f"out_dir={tmp_path / 'runs'}", arg], capsys)
    assert expected in err
    assert not (tmp_path / "runs").exists()


@pytest.mark.libero
@pytest.mark.parametrize(
    "arg, expected",
    [
        ("eval.suite=libero_nope", "eval.suite='libero_nope': unknown LIBERO suite"),
        (
            "eval.tasks=(0,12)",
            "eval.tasks=(0, 12): task 12 out of range for 'libero_object' (10 tasks: 0..9)",
        ),
    ],
)
def test_offline_bc_unknown_suites_and_tasks_are_one_line(tmp_path, capsys, arg, expected) -> None:
    argv = [*FAST, "final_eval=true", f"out_dir={tmp_path / 'runs'}", arg]
    assert expected in _one_line(offline_bc.main, argv, capsys)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "arg, expected",
    [
        ("num_episodes=-1", "'num_episodes': expected an integer in [1, 50]"),
        ("num_envs=0", "'num_envs': expected an integer >= 1, got 0"),
        ("replan_every=abc", "evaluate: replan_every: expected an int, got 'abc'"),
        ("threads=two", "threads: expected an int, got 'two'"),
        ("episodes=3", "unknown config key 'episodes'; the closest valid key is 'num_episodes'"),
    ],
)
def test_evaluate_bad_values_are_one_line(checkpoint, tmp_path, capsys, arg, expected) -> None:
    err = _one_line(evaluate.main, [str(checkpoint), arg, f"out_dir={tmp_path / 'eval'}"], capsys)
    assert expected in err
    assert not (tmp_path / "eval").exists()


@pytest.mark.libero
@pytest.mark.parametrize(
    "arg, expected",
    [
        ("suite=libero_nope", "eval.suite='libero_nope'"),
        ("tasks=(10,)", "task 10 out of range for 'libero_object'"),
    ],
)
def test_evaluate_unknown_suites_and_tasks_are_one_line(checkpoint, tmp_path, capsys, arg, expected) -> None:
    err = _one_line(evaluate.main, [str(checkpoint), arg, f"out_dir={tmp_path / 'eval'}"], capsys)
    assert expected in err
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize(
    "args, expected",
    [
        (["train.iterations=-1"], "train.iterations >= 0"),
        (["train.minibatch=0"], "train.minibatch must be >= 1, got 0"),
        (["eval.episodes=-2"], "eval.episodes must be >= 1, got -2"),
        (["env.num_workers=0"], "env.num_workers must be >= 1, got 0"),
        (["env.kind=sim"], "env.kind: expected one of 'toy', 'libero', got 'sim'"),
        (["train.iterationz=2"], "iterationz"),
    ],
)
def test_online_finetune_bad_values_are_one_line(tmp_path, capsys, args, expected) -> None:
    err = _one_line(online_finetune.main, ["quick", f"run.out_dir={tmp_path / 'rl'}", *args], capsys)
    assert expected in err
    assert not (tmp_path / "rl").exists()


@pytest.mark.libero
def test_online_finetune_unknown_libero_task_is_one_line(tmp_path, capsys) -> None:
    argv = ["libero", f"run.out_dir={tmp_path / 'rl'}", "env.task_id=12", "model.init_from="]
    err = _one_line(online_finetune.main, argv, capsys)
    assert "env.task_id=(12,): task 12 out of range" in err
    assert not (tmp_path / "rl").exists()


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--num-demos", "-1"], "generate_demos: num_demos: expected an integer >= 1, got -1"),
        (["--num-demos", "ten"], "num_demos: expected an int, got 'ten'"),
        (["--workers", "0"], "workers: expected an integer >= 1, got 0"),
        (["--suite", "libero_nope"], "suite: expected one of libero_10, libero_90"),
        (["--tasks", "-3"], "tasks: expected task ids >= 0, got [-3]"),
        (["--action-noise", "2"], "--action-noise must be in [0, 1]"),
    ],
)
def test_generate_demos_bad_values_are_one_error_line(tmp_path, capsys, args, expected) -> None:
    """One ``error:`` line naming the key; exit status 2."""
    out = tmp_path / "demos"
    with pytest.raises(SystemExit) as exc:
        training.run_cli(generate_demos.main, [*args, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "\n".join(err) and expected in err[-1] and "error:" in err[-1], err
    assert not out.exists()


@pytest.mark.libero
def test_generate_demos_unknown_task_is_one_line(tmp_path, capsys) -> None:
    err = _one_line(generate_demos.main, ["--tasks", "0", "10", "--out", str(tmp_path / "d")], capsys)
    assert "--tasks [0, 10]: libero_object has 10 tasks (0..9)" in err
    assert not (tmp_path / "d").exists()
