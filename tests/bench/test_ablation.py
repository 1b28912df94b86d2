"""``bench/ablation.py``: a sweep skips finished variants and continues interrupted ones; the table's
per-seed and pooled rows, steps column and warnings; ``--table-only``, ``--eval-dir`` and flag errors."""

import json
from pathlib import Path

import pytest

from tests.bench._load import load_bench
from tests.recipes.test_offline_bc import FAST, write_demo_file


def test_interrupted_variant_resumes_and_finished_one_is_read(tmp_path: Path, capsys) -> None:
    ablation = load_bench("ablation")
    demos = write_demo_file(tmp_path / "data" / "pick_up_the_bowl_demo.hdf5").parent
    over = dict(item.split("=", 1) for item in FAST)
    over |= {"data.source": str(demos), "checkpoint_every": "2", "val_every": "2", "optim.max_steps": "4"}
    runs = tmp_path / "runs"
    first = ablation.run_variant("quick", "no_fsgwp", "dit", runs, over)
    assert first["step"] == 4
    run = runs / "no_fsgwp-dit"
    # an interrupted run: its checkpoint is there, its summary is not -> it continues from step 4
    (run / "summary.json").unlink()
    resumed = ablation.run_variant("quick", "no_fsgwp", "dit", runs, {**over, "optim.max_steps": "6"})
    assert resumed["step"] == 6 and "resumed from" in capsys.readouterr().out
    steps = [int(line.split(",")[0]) for line in (run / "logs/scalars/train_loss.csv").read_text().split()]
    assert steps == [4, 5, 6]  # quick logs every 5 steps and at the end: one history, no step twice
    # a finished variant is read, not retrained
    again = ablation.run_variant("quick", "no_fsgwp", "dit", runs, {**over, "optim.max_steps": "8"})
    assert again == json.loads((run / "summary.json").read_text()) and again["step"] == 6


def _finished_run(root: Path, name: str, *, seed: int, successes: int, steps: int | None) -> Path:
    """A finished run directory as offline_bc leaves it (the two files the table reads)."""
    run = root / name
    run.mkdir(parents=True)
    ev = {"successes": successes, "episodes": 10, "suite": "libero_object", "tasks": {"0": {}}}
    if steps is not None:
        ev["actor"] = {"class": "FlowMatchingActor", "num_inference_steps": steps}
    (run / "summary.json").write_text(json.dumps({"eval": ev, "val": {"loss": 0.5}}))
    config = {"train": {"seed": seed}, "model": {"actor": {"num_inference_steps": 10}}}
    (run / "config.json").write_text(json.dumps(config))
    return run


def test_table_has_a_row_per_seed_a_pooled_row_and_warns_on_mixed_steps(tmp_path: Path) -> None:
    ablation = load_bench("ablation")
    a = _finished_run(tmp_path, "intact-flow", seed=0, successes=2, steps=2)
    b = _finished_run(tmp_path, "intact-flow-seed1", seed=1, successes=9, steps=None)  # older summary
    rows = [("intact", "flow", run, json.loads((run / "summary.json").read_text())) for run in (a, b)]
    lines = ablation.table(rows).splitlines()
    assert lines[2].startswith("| intact | flow | 0 | 2 | 20.0% |")
    assert lines[3].startswith("| intact | flow | 1 | 10 | 90.0% |")  # steps from the run's config
    pooled = ablation.wilson_interval(11, 20)
    assert lines[4].startswith(f"| intact | flow | pooled (2) | | 55.0% | [{100 * pooled[0]:.1f}, ")
    assert "WARNING: the flow rows were evaluated with different steps (['10', '2'])" in lines[-1]


def test_table_only_reads_finished_runs_and_trains_nothing(tmp_path: Path, monkeypatch, capsys) -> None:
    ablation = load_bench("ablation")
    _finished_run(tmp_path, "no_history-flow-seed3", seed=3, successes=7, steps=2)
    argv = ["ablation.py", "--out-dir", str(tmp_path), "--actors", "flow", "--seeds", "3", "--table-only"]
    monkeypatch.setattr("sys.argv", argv)
    ablation.main()
    out = capsys.readouterr().out
    assert "| no_history | flow | 3 | 2 | 70.0% |" in out
    assert f"{tmp_path / 'intact-flow-seed3'}: no summary.json" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ablation.md", "no_history-flow-seed3"]


def test_seed_override_and_seeds_flag_together_is_an_error(tmp_path: Path, monkeypatch, capsys) -> None:
    ablation = load_bench("ablation")
    monkeypatch.setattr(
        "sys.argv", ["ablation.py", "seed=2", "--out-dir", str(tmp_path), "--seeds", "0", "1"]
    )
    with pytest.raises(SystemExit):
        ablation.main()
    assert "seed=2 and --seeds [0, 1]: give the training seeds once" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_eval_dir_replaces_a_runs_evaluation_where_it_has_one(tmp_path: Path, monkeypatch, capsys) -> None:
    ablation = load_bench("ablation")
    run = _finished_run(tmp_path, "intact-flow", seed=0, successes=3, steps=10)
    _finished_run(tmp_path, "intact-flow-seed1", seed=1, successes=1, steps=2)
    separate = {
        "successes": 8,
        "episodes": 10,
        "suite": "libero_object",
        "tasks": {"0": {}},
        "actor": {"class": "FlowMatchingActor", "num_inference_steps": 2},
        "checkpoint": str(run / "checkpoints" / "step_0003000"),
    }
    (run / "eval-k2").mkdir()
    (run / "eval-k2" / "results.json").write_text(json.dumps(separate))
    flags = "--actors flow --variants intact --seeds 0 1 --table-only --eval-dir eval-k2".split()
    argv = ["ablation.py", "--out-dir", str(tmp_path), *flags]
    monkeypatch.setattr("sys.argv", argv)
    ablation.main()
    out = capsys.readouterr().out
    assert "| intact | flow | 0 | 2 | 80.0% |" in out and "| intact | flow | 1 | 2 | 10.0% |" in out
    assert "| intact | flow | pooled (2) | | 45.0% |" in out and "different steps" not in out
    assert "Rows ['intact-flow']: the separate evaluation in <run>/eval-k2/results.json." in out
    # an evaluation of another run's checkpoint is refused, not tabled under this run's name
    separate["checkpoint"] = str(tmp_path / "no_history-flow" / "checkpoints" / "step_0003000")
    (run / "eval-k2" / "results.json").write_text(json.dumps(separate))
    with pytest.raises(SystemExit):
        ablation.main()
    assert "not one of run intact-flow" in capsys.readouterr().err
