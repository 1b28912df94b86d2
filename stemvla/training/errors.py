"""The one error type of a run's set-up and files: the recipes' CLI prints its message in one line.

Example:
    >>> from stemvla.training import RunError
    >>> issubclass(RunError, ValueError)
    True
"""

from __future__ import annotations

from stemvla._checks import StemVLAInputError


class RunError(StemVLAInputError):
    """A bad run set-up, run directory, checkpoint or data file; a recipe CLI prints it in one line (exit 2)."""
