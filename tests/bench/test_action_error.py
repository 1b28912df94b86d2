"""``bench/action_error.py``: held-out chunk error of a trained run against the integration steps."""

import sys
from pathlib import Path

import pytest
import torch

from stemvla import keys
from stemvla.training import RunError
from tests._actors import condition_sensitive
from tests.bench._load import load_bench
from tests.bench._runs import train_flow_run


@pytest.fixture(scope="module")
def flow_run(tmp_path_factory) -> Path:
    return train_flow_run(tmp_path_factory.mktemp("action_error"), "flow")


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


def test_still_history_moves_the_chunks_only_of_a_policy_that_reads_history(
    flow_run: Path, tmp_path: Path
) -> None:
    bench = load_bench("action_error")
    policy, batches, _ = bench.validation_batches(flow_run, num_batches=1, batch_size=4)
    still = bench.still_history(batches[0])
    frames = still[keys.HISTORY_GEOMETRY]
    assert torch.equal(frames, batches[0][keys.HISTORY_GEOMETRY][:, -1:].expand_as(frames))
    assert bool(still[keys.HISTORY_MASK].all())
    intact = bench.history_reliance(condition_sensitive(policy), batches, num_steps=2)
    assert intact["arm"] == bench.chunk_error(policy, batches, num_steps=2)["arm"]
    assert intact["arm_shift"] > 1e-6 and intact["arm_still"] != intact["arm"]
    blind_run = train_flow_run(tmp_path, "no_history", **{"model.use_history": "false"})
    blind, blind_batches, _ = bench.validation_batches(blind_run, num_batches=1, batch_size=4)
    blind_err = bench.history_reliance(condition_sensitive(blind), blind_batches, num_steps=2)
    assert blind_err["arm_shift"] == 0.0 and blind_err["arm_still"] == blind_err["arm"]


def test_main_prints_one_row_per_step_count(flow_run: Path, monkeypatch, capsys) -> None:
    bench = load_bench("action_error")
    argv = ["action_error.py", str(flow_run), "--steps", "1", "4", "--batches", "1", "--batch-size", "4"]
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {flow_run} ")]
    assert [row.split(" | ")[2] for row in rows[-2:]] == ["1", "4"]
    assert all("FlowMatchingActor" in row for row in rows)
    monkeypatch.setattr(
        sys, "argv", [*argv[:2], "--steps", "2", "--batches", "1", "--batch-size", "4", "--still-history"]
    )
    bench.main()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {flow_run} ")]
    assert len(rows[-1].split(" | ")) == 8  # run, actor, steps, two errors, two with a still history, shift


def test_a_directory_without_a_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RunError, match=f"checkpoint not found: {tmp_path}"):
        load_bench("action_error").validation_batches(tmp_path, num_batches=1, batch_size=4)
