"""Frozen-feature precompute: computed once, reused, invalidated, never left half-written."""

from __future__ import annotations

import json

import pytest
import torch

from stemvla import keys
from stemvla.data.errors import StemVLADataError
from stemvla.data.feature_cache import (
    MARKER,
    FeatureCache,
    encoder_fingerprint,
    precompute_frame_features,
    precompute_text_embeddings,
)
from stemvla.data.replay_buffer import make_replay_buffer
from stemvla.data.store import build_frame_store


@pytest.fixture
def store(libero_file, tmp_path):
    return build_frame_store(libero_file, tmp_path / "store")


def _dirs(root):
    return sorted(p.name for p in root.iterdir()) if root.exists() else []


def test_computed_once_in_batches_then_reused(store, tiny_encoder, tmp_path):
    root = tmp_path / "cache"
    cache = precompute_frame_features(store, tiny_encoder, root, batch_size=4, progress=False)
    assert (tiny_encoder.calls, tiny_encoder.frames) == (4, 14)  # ceil(14 / 4) batches, each frame once
    assert cache.values.shape == (14, 4, 4) and cache.values.dtype == torch.float32
    with torch.no_grad():
        expected = tiny_encoder(store.column(keys.IMAGE).as_subclass(torch.Tensor))
    assert torch.allclose(cache.values, expected, atol=1e-6)
    calls = tiny_encoder.calls
    again = precompute_frame_features(store, tiny_encoder, root, batch_size=4, progress=False)
    assert tiny_encoder.calls == calls and again.path == cache.path
    assert (cache.path / MARKER).read_text() == cache.fingerprint
    assert json.loads((cache.path / "meta.json").read_text())["data_fingerprint"] == store.fingerprint


def test_weight_change_invalidates(store, tiny_encoder, tmp_path):
    root = tmp_path / "cache"
    first = precompute_frame_features(store, tiny_encoder, root, progress=False)
    with torch.no_grad():
        tiny_encoder.conv.weight.mul_(2)
    calls = tiny_encoder.calls
    second = precompute_frame_features(store, tiny_encoder, root, progress=False)
    assert tiny_encoder.calls > calls and second.path != first.path
    assert not torch.allclose(second.values, first.values)


def test_setting_outside_state_dict_invalidates(store, tiny_encoder, tmp_path):
    first = precompute_frame_features(store, tiny_encoder, tmp_path / "c", progress=False)
    tiny_encoder.scale = 2.0
    second = precompute_frame_features(store, tiny_encoder, tmp_path / "c", progress=False)
    assert second.path != first.path and torch.allclose(second.values, 2 * first.values)


def test_rebuilt_store_reuses_cache(libero_file, store, tiny_encoder, tmp_path):
    first = precompute_frame_features(store, tiny_encoder, tmp_path / "c", progress=False)
    rebuilt = build_frame_store(libero_file, tmp_path / "store2")
    assert rebuilt.fingerprint == store.fingerprint
    calls = tiny_encoder.calls
    assert precompute_frame_features(rebuilt, tiny_encoder, tmp_path / "c", progress=False).path == first.path
    assert tiny_encoder.calls == calls


def test_fingerprint_covers_config_input_size_and_class(tiny_encoder):
    base = encoder_fingerprint(tiny_encoder, config={"layers": [4, 11]}, input_size=(3, 8, 8))
    assert base == encoder_fingerprint(tiny_encoder, config={"layers": [4, 11]}, input_size=(3, 8, 8))
    assert base != encoder_fingerprint(tiny_encoder, config={"layers": [4, 11, 17]}, input_size=(3, 8, 8))
    assert base != encoder_fingerprint(tiny_encoder, config={"layers": [4, 11]}, input_size=(3, 16, 16))
    assert base != encoder_fingerprint(torch.nn.Identity(), config={"layers": [4, 11]}, input_size=(3, 8, 8))


def test_interrupted_precompute_leaves_no_cache_dir(store, tiny_encoder, tmp_path):
    root = tmp_path / "cache"

    def failing(images):
        failing.calls += 1
        if failing.calls == failing.stop_at:
            raise KeyboardInterrupt("stopped mid-way")
        return tiny_encoder(images)

    failing.calls, failing.stop_at = 0, 3
    with pytest.raises(KeyboardInterrupt):
        precompute_frame_features(store, failing, root, batch_size=4, config={"v": 1}, progress=False)
    assert failing.calls == 3 and _dirs(root) == []
    failing.stop_at = None
    cache = precompute_frame_features(store, failing, root, batch_size=100, config={"v": 1}, progress=False)
    assert _dirs(root) == [cache.path.name]


def test_stale_temp_dir_of_dead_process_is_removed(store, tiny_encoder, tmp_path):
    root = tmp_path / "cache"
    stale = root / ".tmp-frames-abc-999999999-dead"
    stale.mkdir(parents=True)
    (stale / "values.memmap").write_bytes(b"\0" * 10)
    precompute_frame_features(store, tiny_encoder, root, progress=False)
    assert not stale.exists()


def test_incomplete_dir_is_not_loaded(store, tiny_encoder, tmp_path):
    cache = precompute_frame_features(store, tiny_encoder, tmp_path / "c", progress=False)
    (cache.path / MARKER).unlink()
    with pytest.raises(StemVLADataError, match="COMPLETE: missing"):
        FeatureCache.load(cache.path)
    calls = tiny_encoder.calls
    redone = precompute_frame_features(store, tiny_encoder, tmp_path / "c", progress=False)
    assert tiny_encoder.calls > calls and (redone.path / MARKER).is_file()


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_storage(store, tiny_encoder, tmp_path, dtype):
    full = precompute_frame_features(store, tiny_encoder, tmp_path / "c", progress=False)
    half = precompute_frame_features(store, tiny_encoder, tmp_path / "c", dtype=dtype, progress=False)
    assert half.values.dtype == dtype and half.path != full.path
    assert (half.path / "values.memmap").stat().st_size == 14 * 16 * 2
    assert torch.allclose(half.values.float(), full.values, atol=2e-2)


def test_text_embeddings_once_per_task(libero_dir, text_encoder, tmp_path):
    store = build_frame_store(libero_dir, tmp_path / "s")
    cache = precompute_text_embeddings(store, text_encoder, tmp_path / "c", progress=False)
    assert text_encoder.calls == 1 and cache.values.shape == (2, 3)
    precompute_text_embeddings(store, text_encoder, tmp_path / "c", progress=False)
    assert text_encoder.calls == 1


def test_replay_buffer_reads_geometry_and_text_by_index(store, tiny_encoder, text_encoder, tmp_path):
    feats = precompute_frame_features(
        store, tiny_encoder, tmp_path / "c", dtype=torch.float16, progress=False
    )
    text = precompute_text_embeddings(store, text_encoder, tmp_path / "c", progress=False)
    rb = make_replay_buffer(
        store,
        batch_size=14,
        history=3,
        chunk=4,
        replacement=False,
        seed=0,
        features=feats,
        text_embeddings=text,
    )
    s = rb.sample()
    s = s[torch.argsort(s["index"])]
    values = feats.values.as_subclass(torch.Tensor)
    assert s[keys.HISTORY_GEOMETRY].shape == (14, 3, 4, 4) and s[keys.HISTORY_GEOMETRY].dtype == torch.float16
    assert torch.equal(s[keys.HISTORY_GEOMETRY][5], values[torch.tensor([5, 5, 5])])  # start of episode 1
    assert torch.equal(s[keys.HISTORY_GEOMETRY][7], values[torch.tensor([5, 6, 7])])
    assert torch.equal(s[keys.TARGET_FUTURE_GEOMETRY][2], values[4])  # 2 + 4 clamped at 4
    assert torch.equal(s[keys.TARGET_FUTURE_GEOMETRY][8], values[12])
    assert s[keys.TEXT_EMBEDDING].shape == (14, 3)
    cast = make_replay_buffer(store, batch_size=2, features=feats, feature_dtype=torch.float32).sample()
    assert cast[keys.HISTORY_GEOMETRY].dtype == torch.float32


def test_cache_of_other_data_is_rejected(store, libero_dir, tiny_encoder, tmp_path):
    other = build_frame_store(libero_dir, tmp_path / "other")
    feats = precompute_frame_features(other, tiny_encoder, tmp_path / "c", progress=False)
    with pytest.raises(StemVLADataError, match="features"):
        make_replay_buffer(store, features=feats)


def test_encoder_output_rows_checked(store, tmp_path):
    with pytest.raises(StemVLADataError, match=r"encoder must return \[14, \.\.\.\] rows"):
        precompute_frame_features(
            store, lambda x: torch.zeros(1, 2, 2), tmp_path / "c", batch_size=32, progress=False
        )
    assert _dirs(tmp_path / "c") == []
