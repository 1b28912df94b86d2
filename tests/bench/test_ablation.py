"""``bench/ablation.py``: a sweep skips finished variants and continues interrupted ones."""

import json
from pathlib import Path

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
