"""Frozen frame features: which encoder, when they are cached, and that a second run reuses them."""

from __future__ import annotations

from pathlib import Path

import torch

from stemvla.configs.train import train_config
from stemvla.data.store import build_frame_store
from stemvla.training.bc_data import synthetic_source
from stemvla.training.bc_step import build_policy
from stemvla.training.features import AmpEncoder, feature_encoder, feature_kwargs, frame_features


def test_features_are_cached_once_and_skipped_when_off(tmp_path: Path) -> None:
    cfg = train_config("quick", **{"model.camera_size": "32", "data.cache_dir": str(tmp_path / "cache")})
    policy = build_policy(cfg)
    assert feature_encoder(policy) is not None
    store = build_frame_store(synthetic_source(cfg, 32, num_episodes=1, length=3), tmp_path / "store")
    cache = frame_features(cfg, policy, store)
    assert cache is not None and feature_kwargs(cache) == {"features": cache, "feature_dtype": torch.float32}
    again = frame_features(cfg, policy, store)
    assert again.path == cache.path and torch.equal(again.values, cache.values)
    cfg.data.cache_features = False
    assert frame_features(cfg, policy, store) is None


def test_amp_encoder_runs_without_grad_and_returns_float32() -> None:
    enc = AmpEncoder(torch.nn.Linear(2, 3), amp=True)
    out = enc(torch.ones(4, 2))
    assert out.dtype == torch.float32 and not out.requires_grad
