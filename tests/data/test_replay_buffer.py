"""Replay-buffer samples: exact history / chunk / future indices at episode starts and ends."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from stemvla import keys
from stemvla.data.replay_buffer import make_replay_buffer, make_train_val_buffers
from stemvla.data.store import build_frame_store
from stemvla.data.windows import window_indices

LENGTHS = [5, 3, 6]  # the libero_file fixture: frame value == global index 0..13
BOUNDS = [(0, 4), (5, 7), (8, 13)]
T, N = 3, 4


def _episode_of(g):
    return next((s, e) for s, e in BOUNDS if s <= g <= e)


def _expected(g, history=T, chunk=N, future=N):
    s, e = _episode_of(g)
    hist = [max(g - k, s) for k in range(history - 1, -1, -1)]
    mask = [g - k >= s for k in range(history - 1, -1, -1)]
    chunk_idx = [min(g + k, e) for k in range(chunk)]
    pad = [g + k > e for k in range(chunk)]
    return hist, mask, chunk_idx, pad, min(g + future, e)


@pytest.fixture
def store(libero_file, tmp_path):
    return build_frame_store(libero_file, tmp_path / "store")


def _all_frames(store, **kwargs):
    rb = make_replay_buffer(store, batch_size=store.num_frames, replacement=False, seed=0, **kwargs)
    sample = rb.sample()
    order = torch.argsort(sample["index"])
    return sample[order]


def test_store_is_a_lazy_memmap_storage_under_scratch_dir(store, tmp_path):
    assert isinstance(store.storage, LazyMemmapStorage)
    assert store.num_frames == 14 and store.episode_offsets.tolist() == [0, 5, 8]
    assert (tmp_path / "store" / "frames").is_dir() and (tmp_path / "store" / "store.json").is_file()
    assert store.column(keys.IMAGE).filename.startswith(str(tmp_path / "store" / "frames"))


def test_windows_exact_at_starts_and_ends(store):
    s = _all_frames(store, history=T, chunk=N)
    assert s.batch_size == (14,)
    for g in range(14):
        hist, mask, chunk_idx, pad, fut = _expected(g)
        assert s["index"][g] == g
        assert s[keys.IMAGE][g, 0, 0, 0] == g  # current observation
        assert s[keys.HISTORY_IMAGE][g, :, 0, 0, 0].tolist() == hist, g
        assert s[keys.HISTORY_MASK][g].tolist() == mask, g
        assert s[keys.ACTION_CHUNK][g, :, 0].tolist() == [float(i) for i in chunk_idx], g
        assert s[keys.ACTION_IS_PAD][g].tolist() == pad, g
        assert s[keys.TARGET_FUTURE_IMAGE][g, 0, 0, 0] == fut, g


def test_sample_keys_shapes_dtypes(store):
    s = make_replay_buffer(store, batch_size=5, history=T, chunk=N, seed=1).sample()
    assert s.batch_size == (5,)
    assert s[keys.IMAGE].shape == (5, 3, 8, 8) and s[keys.IMAGE].dtype == torch.uint8
    assert s[keys.WRIST_IMAGE].shape == (5, 3, 8, 8)
    assert s[keys.STATE].shape == (5, 8)
    assert s[keys.HISTORY_IMAGE].shape == (5, T, 3, 8, 8) and s[keys.HISTORY_IMAGE].dtype == torch.uint8
    assert s[keys.HISTORY_MASK].shape == (5, T) and s[keys.HISTORY_MASK].dtype == torch.bool
    assert s[keys.ACTION_CHUNK].shape == (5, N, 7) and s[keys.ACTION_CHUNK].dtype == torch.float32
    assert s[keys.ACTION_IS_PAD].shape == (5, N) and s[keys.ACTION_IS_PAD].dtype == torch.bool
    assert (
        s[keys.TARGET_FUTURE_IMAGE].shape == (5, 3, 8, 8) and s[keys.TARGET_FUTURE_IMAGE].dtype == torch.uint8
    )
    assert s.get(keys.INSTRUCTION).tolist() == ["pick up the black bowl"] * 5


def test_chunk_padding_last_or_zero(store):
    last = _all_frames(store, history=1, chunk=N, pad_action="last")
    zero = _all_frames(store, history=1, chunk=N, pad_action="zero")
    g = 12  # episode 2 ends at 13: chunk 12, 13, pad, pad
    assert last[keys.ACTION_CHUNK][g, :, 0].tolist() == [12.0, 13.0, 13.0, 13.0]
    assert zero[keys.ACTION_CHUNK][g, :, 0].tolist() == [12.0, 13.0, 0.0, 0.0]
    assert zero[keys.ACTION_CHUNK][g, 2:].abs().sum() == 0
    assert last[keys.ACTION_IS_PAD][g].tolist() == [False, False, True, True]


def test_future_offset_configurable_and_clamped(store):
    s = _all_frames(store, history=1, chunk=2, future=3)
    assert s[keys.TARGET_FUTURE_IMAGE][:, 0, 0, 0].tolist() == [_expected(g, 1, 2, 3)[4] for g in range(14)]
    assert s[keys.TARGET_FUTURE_IMAGE][3, 0, 0, 0] == 4  # clamped at the end of episode 0
    assert s[keys.TARGET_FUTURE_IMAGE][5, 0, 0, 0] == 7  # clamped at the end of episode 1


def test_window_indices_longer_than_episode():
    w = window_indices(torch.tensor([5]), torch.tensor([5]), torch.tensor([7]), history=5, chunk=6, future=9)
    assert w.history.tolist() == [[5] * 5] and w.history_mask.tolist() == [[False] * 4 + [True]]
    assert w.chunk.tolist() == [[5, 6, 7, 7, 7, 7]] and w.chunk_pad.tolist() == [[False] * 3 + [True] * 3]
    assert w.future.tolist() == [7]


def test_episode_subset_and_seeded_sampling(store):
    rb = make_replay_buffer(store, batch_size=64, episodes=torch.tensor([1]), seed=3)
    assert isinstance(rb, TensorDictReplayBuffer)
    s = rb.sample()
    assert set(s[keys.EPISODE].tolist()) == {1}
    again = make_replay_buffer(store, batch_size=64, episodes=torch.tensor([1]), seed=3).sample()
    assert torch.equal(s["index"], again["index"])


def test_train_val_split_has_no_overlap(make_libero_file, tmp_path):
    path = make_libero_file("many_demo.hdf5", [3] * 20)
    bufs = make_train_val_buffers(path, scratch_dir=tmp_path / "s", val_fraction=0.25, seed=0, batch_size=8)
    train, val = set(bufs.split.train.tolist()), set(bufs.split.val.tolist())
    assert not train & val and train | val == set(range(20)) and len(val) == 5
    seen_val = set()
    for _ in range(2):  # one pass without replacement = 15 frames, batch 8 -> 1 full batch per epoch
        seen_val |= set(bufs.val.sample()[keys.EPISODE].tolist())
    assert seen_val <= val
    for _ in range(20):
        assert set(bufs.train.sample()[keys.EPISODE].tolist()) <= train
    other = make_train_val_buffers(bufs.store, val_fraction=0.25, seed=0, batch_size=8)
    assert torch.equal(other.split.val, bufs.split.val)
    assert not torch.equal(
        make_train_val_buffers(bufs.store, val_fraction=0.25, seed=1).split.val, bufs.split.val
    )


def test_multi_file_store_instructions(libero_dir, tmp_path):
    rb = make_replay_buffer(libero_dir, scratch_dir=tmp_path / "s", batch_size=9, replacement=False, seed=0)
    s = rb.sample()
    by_task = dict(zip(s[keys.TASK_ID].tolist(), s.get(keys.INSTRUCTION).tolist()))
    assert by_task == {0: "turn on the stove", 1: "pick up the bowl"}
    assert rb.frame_store.instructions == ["turn on the stove", "pick up the bowl"]
