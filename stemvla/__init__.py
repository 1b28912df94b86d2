"""StemVLA: a torchrl-style library of vision-language-action blocks for LIBERO manipulation.

Importing the package is cheap: the policy API below loads on first use (PEP 562), and nothing here
touches the data layer (h5py) or the simulator (MuJoCo, robosuite, LIBERO, ``MUJOCO_GL``).

Example:
    >>> from stemvla import make_stemvla
    >>> policy = make_stemvla("tiny")
    >>> type(policy).__name__
    'StemVLAPolicy'
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_LAZY = {
    "StemVLAConfig": "stemvla.policy",
    "StemVLAPolicy": "stemvla.policy",
    "make_stemvla": "stemvla.policy",
    "model_config": "stemvla.policy",
    "keys": "stemvla.keys",
}

__all__ = ["StemVLAConfig", "StemVLAPolicy", "keys", "make_stemvla", "model_config", "__version__"]

if TYPE_CHECKING:
    from stemvla import keys
    from stemvla.policy import StemVLAConfig, StemVLAPolicy, make_stemvla, model_config


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'stemvla' has no attribute {name!r}")
    module = importlib.import_module(_LAZY[name])
    value = module if name == "keys" else getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
