"""Moved to :mod:`stemvla.policy.config` (the policy's config lives with the policy); re-exported here."""

from stemvla.policy.config import (
    PRESETS,
    ActorConfig,
    GeometryConfig,
    PixelHeadConfig,
    StemVLAConfig,
    apply_override,
    model_config,
    resolve_config,
)

__all__ = [
    "PRESETS",
    "ActorConfig",
    "GeometryConfig",
    "PixelHeadConfig",
    "StemVLAConfig",
    "apply_override",
    "model_config",
    "resolve_config",
]
