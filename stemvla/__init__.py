"""StemVLA: a torchrl-style library of vision-language-action blocks for LIBERO manipulation.

Example:
    >>> from stemvla import make_stemvla
    >>> policy = make_stemvla("tiny")
    >>> type(policy).__name__
    'StemVLAPolicy'
"""

from stemvla import keys
from stemvla.policy import StemVLAConfig, StemVLAPolicy, make_stemvla, model_config

__version__ = "0.1.0"

__all__ = ["StemVLAConfig", "StemVLAPolicy", "keys", "make_stemvla", "model_config", "__version__"]
