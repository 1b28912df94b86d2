"""The recipes' command-line glue: a recipe's module ends with ``run_cli(main)``, and a user error
it raises is a :class:`RunError`, printed as one ``error:`` line with exit status 2.

Both live in :mod:`stemvla.training` (whose helpers raise the same error); everything else a recipe
shares (devices, seeds, run directories, checkpoints, loggers, torchrun) is imported from there.

Example:
    >>> from stemvla.recipes.common import RunError, run_cli
    >>> run_cli(lambda argv: 0, [])
    Traceback (most recent call last):
    ...
    SystemExit: 0
"""

from __future__ import annotations

from stemvla.training.cli import run_cli
from stemvla.training.errors import RunError

__all__ = ["RunError", "run_cli"]
