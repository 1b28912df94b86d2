"""The frozen frame encoder's features of a run's frames, computed once and cached on disk.

Example:
    >>> from stemvla import make_stemvla
    >>> feature_encoder(make_stemvla("tiny")) is not None  # the VGGT geometry encoder
    True
    >>> feature_kwargs(None)
    {}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from stemvla.configs.train import TrainConfig
from stemvla.data.feature_cache import FeatureCache, precompute_frame_features
from stemvla.training.runtime import autocast

FEATURE_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def feature_encoder(policy: nn.Module) -> nn.Module | None:
    """The frozen per-frame geometry encoder (shared by the history encoder and the FSGWP targets)."""
    if policy.geometry_encoder is not None:
        return policy.geometry_encoder
    for block in policy.encoder.module:
        enc = getattr(block, "feature_encoder", None)
        if enc is not None:
            return enc
    return None


class AmpEncoder(nn.Module):
    """Runs a frozen frame encoder under bf16 autocast (its weights are this module's state dict).

    Example:
        >>> enc = AmpEncoder(nn.Linear(2, 3), amp=False)
        >>> enc(torch.zeros(1, 2)).dtype
        torch.float32
    """

    def __init__(self, encoder: nn.Module, amp: bool) -> None:
        super().__init__()
        self.encoder, self.amp = encoder, amp

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        with torch.no_grad(), autocast(frames.device, self.amp):
            return self.encoder(frames).float()


def frame_features(
    cfg: TrainConfig, policy: nn.Module, store: Any, *, progress: bool = False
) -> FeatureCache | None:
    """The frozen encoder's features of every frame of ``store``, cached on disk (``None`` when the
    run does not cache them or the policy has no frozen frame encoder).

    The cache key covers the frames, the encoder's weights and config and ``amp``, so the recipe and
    a later script (``bench/action_error.py``) given the same config share one cache.
    """
    encoder = feature_encoder(policy)
    if not cfg.data.cache_features or encoder is None:
        return None
    cache_root = Path(cfg.data.cache_dir).expanduser() / "features"
    config = {"model": policy.config.to_dict()["geometry"], "amp": cfg.amp}
    return precompute_frame_features(
        store,
        AmpEncoder(encoder, cfg.amp),
        cache_root,
        dtype=FEATURE_DTYPES[cfg.data.feature_dtype],
        config=config,
        batch_size=16,
        progress=progress,
    )


def feature_kwargs(features: FeatureCache | None) -> dict[str, Any]:
    """What ``make_replay_buffer`` takes to read ``features`` instead of encoding frames (none: ``{}``)."""
    return dict(features=features, feature_dtype=torch.float32) if features is not None else {}
