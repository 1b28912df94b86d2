"""Statistics saved with the data, episode split, normalizer round trips."""

from __future__ import annotations

import json

import pytest
import torch

from stemvla import keys
from stemvla.data.split import split_episodes
from stemvla.data.stats import DatasetStats, FieldStats, compute_stats, load_or_compute_stats
from stemvla.data.store import build_frame_store
from stemvla.normalize import Normalizer


@pytest.fixture
def store(libero_file, tmp_path):
    return build_frame_store(libero_file, tmp_path / "store")


def test_stats_values_and_binary_gripper(store):
    stats = compute_stats(store)
    actions = store.column(keys.ACTION)
    assert torch.allclose(stats.action.mean, actions.mean(0))
    assert torch.allclose(stats.action.std, actions.std(0, unbiased=False))
    assert stats.action.min[0] == 0.0 and stats.action.max[0] == 13.0
    assert stats.action.binary.tolist() == [False] * 6 + [True]
    assert not stats.state.binary.any()
    assert torch.allclose(stats.state.q01, torch.quantile(store.column(keys.STATE), 0.01, dim=0))
    assert torch.allclose(stats.action.q99, torch.quantile(actions, 0.99, dim=0))


def test_stats_saved_with_the_data_and_reused(store):
    stats = load_or_compute_stats(store)
    path = store.root / "stats.json"
    payload = json.loads(path.read_text())
    assert payload["data_fingerprint"] == store.fingerprint
    assert set(payload["action"]) == {"mean", "std", "min", "max", "q01", "q99", "binary"}
    mtime = path.stat().st_mtime_ns
    again = load_or_compute_stats(store)
    assert path.stat().st_mtime_ns == mtime  # loaded, not recomputed
    assert torch.equal(again.action.mean, stats.action.mean) and torch.equal(
        again.state.binary, stats.state.binary
    )
    train_only = load_or_compute_stats(store, episodes=torch.tensor([0, 2]))
    assert train_only.num_frames == 11 and train_only.subset != "all"


def test_stats_load_round_trip_and_metadata(store, tmp_path):
    stats = compute_stats(store)
    loaded = DatasetStats.load(stats.save(tmp_path / "s.json"))
    for name in ("mean", "std", "min", "max", "q01", "q99", "binary"):
        assert torch.equal(getattr(loaded.action, name), getattr(stats.action, name))
    meta = loaded.to_metadata("synthetic")
    assert meta.gripper_mode == "binary" and meta.action_dim == 7
    assert torch.equal(meta.action_mean, stats.action.mean)


def test_stats_load_error_names_file(tmp_path):
    bad = tmp_path / "stats.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=str(bad)):
        DatasetStats.load(bad)


@pytest.mark.parametrize("mode", ["mean_std", "min_max", "quantile"])
def test_normalizer_round_trip(mode):
    torch.manual_seed(0)
    x = torch.randn(200, 7) * torch.arange(1, 8) + 3
    x[:, 6] = torch.where(torch.rand(200) > 0.5, 1.0, -1.0)
    norm = Normalizer(FieldStats.compute(x), mode=mode)
    y = norm(x)
    assert torch.allclose(norm.unnormalize(y), x, atol=1e-5)
    assert torch.equal(y[:, 6], x[:, 6])  # binary gripper left as is
    if mode == "mean_std":
        assert torch.allclose(y[:, :6].mean(0), torch.zeros(6), atol=1e-5)
        assert torch.allclose(y[:, :6].std(0, unbiased=False), torch.ones(6), atol=1e-4)
    if mode == "min_max":
        assert torch.allclose(y[:, :6].min(0).values, -torch.ones(6)) and torch.allclose(
            y[:, :6].max(0).values, torch.ones(6)
        )
    assert set(dict(norm.named_buffers())) == {"loc", "scale"}


def test_normalizer_constant_dim_and_state_dict():
    x = torch.tensor([[1.0, 5.0], [3.0, 5.0]])
    norm = Normalizer(FieldStats.compute(x), mode="min_max", skip_binary=False)
    assert torch.isfinite(norm(x)).all() and torch.allclose(norm.unnormalize(norm(x)), x)
    other = Normalizer(FieldStats.compute(torch.zeros(2, 2) + 9), mode="min_max")
    other.load_state_dict(norm.state_dict())
    assert torch.equal(other(x), norm(x))


def test_split_stratified_and_seeded():
    tasks = torch.tensor([0] * 10 + [1] * 4 + [2] * 1)
    split = split_episodes(15, val_fraction=0.2, seed=0, tasks=tasks)
    assert set(split.train.tolist()).isdisjoint(split.val.tolist())
    assert sorted(split.train.tolist() + split.val.tolist()) == list(range(15))
    assert set(tasks[split.val].tolist()) == {0, 1}  # task 2 has a single episode: kept for training
    assert torch.equal(split.val, split_episodes(15, val_fraction=0.2, seed=0, tasks=tasks).val)
    assert len(split_episodes(15, val_fraction=0.0).val) == 0
