"""The assembled StemVLA policy above the blocks: its config and presets, the model, the factory.

- :mod:`stemvla.policy.config`: :class:`StemVLAConfig`, the ``tiny``/``small``/``paper`` presets,
  :func:`model_config` (no modeling code);
- :mod:`stemvla.policy.modeling`: :class:`StemVLAPolicy` (inference and training paths) and
  :func:`build_stemvla`;
- :mod:`stemvla.policy.factory`: :func:`make_stemvla` (preset + overrides + actor).

Example:
    >>> from stemvla.policy import make_stemvla
    >>> make_stemvla("tiny").config.preset
    'tiny'
"""

from stemvla.policy.config import StemVLAConfig, apply_override, model_config, resolve_config
from stemvla.policy.factory import make_stemvla
from stemvla.policy.modeling import StemVLAPolicy, build_geometry_encoder, build_stemvla

__all__ = [
    "StemVLAConfig",
    "StemVLAPolicy",
    "apply_override",
    "build_geometry_encoder",
    "build_stemvla",
    "make_stemvla",
    "model_config",
    "resolve_config",
]
