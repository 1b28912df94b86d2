"""``bench/action_error.py``: held-out chunk error of a trained run against the integration steps."""

import sys
from pathlib import Path

import pytest
import torch

from stemvla import keys
from stemvla.configs.train import train_config
from stemvla.recipes.common import RecipeError, init_distributed
from stemvla.recipes.offline_bc import train
from tests.bench._load import load_bench
from tests.recipes.test_offline_bc import FAST, write_demo_file


@pytest.fixture(scope="module")
def flow_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("action_error")
    demos = write_demo_file(root / "data" / "pick_up_the_bowl_demo.hdf5", lengths=(14, 12, 13, 12, 15)).parent
    over = dict(item.split("=", 1) for item in FAST)
    over |= {"data.source": str(demos), "data.val_fraction": "0.4", "optim.max_steps": "3"}
    # the frozen encoder's features cached, as in the default run: the bench must find the same cache
    over |= {"data.cache_features": "true", "data.cache_dir": str(root / "cache")}
    cfg = train_config("quick", actor="flow", out_dir=str(root / "runs"), run_name="flow", **over)
    return Path(train(cfg, init_distributed("cpu"))["run_dir"])


def test_error_is_the_masked_mean_of_the_sampled_chunks(flow_run: Path) -> None:
    bench = load_bench("action_error")
    caches = sorted((flow_run.parent.parent / "cache" / "features").iterdir())
    assert len(caches) == 1  # written by the training run
    policy, batches, checkpoint = bench.validation_batches(flow_run, num_batches=2, batch_size=4)
    assert sorted((flow_run.parent.parent / "cache" / "features").iterdir()) == caches  # reused, not rebuilt
    assert Path(checkpoint).parent.parent == flow_run and len(batches) == 2
    assert all(keys.HISTORY_GEOMETRY in batch.keys(True) for batch in batches)  # the cached features
    err = bench.chunk_error(policy, batches, num_steps=3)
    # by hand: the same seeds, the same settings, padded steps left out
    policy.actor.num_inference_steps = 3
    arm, grip, n = 0.0, 0.0, 0.0
    with torch.no_grad():
        for seed, batch in enumerate(batches):
            pred = policy(batch.exclude(keys.ACTION_CHUNK), seed=seed)[keys.ACTION_CHUNK]
            diff = (pred - batch[keys.ACTION_CHUNK]).abs()
            keep = ~batch[keys.ACTION_IS_PAD]
            arm += float(diff[..., :-1][keep].sum())
            grip += float(diff[..., -1][keep].sum())
            n += float(keep.sum())
    assert err["arm"] == pytest.approx(arm / (6 * n), rel=1e-5)
    assert err["gripper"] == pytest.approx(grip / n, rel=1e-5)
    # seeded: the same step count gives the same number, another step count another one
    assert bench.chunk_error(policy, batches, num_steps=3) == err
    assert bench.chunk_error(policy, batches, num_steps=1) != err


def test_main_prints_one_row_per_step_count(flow_run: Path, monkeypatch, capsys) -> None:
    bench = load_bench("action_error")
    argv = ["action_error.py", str(flow_run), "--steps", "1", "4", "--batches", "1", "--batch-size", "4"]
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {flow_run} ")]
    assert [row.split(" | ")[2] for row in rows[-2:]] == ["1", "4"]
    assert all("FlowMatchingActor" in row for row in rows)


def test_a_directory_without_a_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RecipeError, match=f"checkpoint not found: {tmp_path}"):
        load_bench("action_error").validation_batches(tmp_path, num_batches=1, batch_size=4)
