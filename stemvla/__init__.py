"""StemVLA: a torchrl-style library of vision-language-action blocks for LIBERO manipulation."""

from stemvla import keys

__version__ = "0.1.0"

__all__ = ["keys", "__version__"]
