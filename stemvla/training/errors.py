"""The one error type of a run's set-up and files: the recipes' CLI prints its message in one line.

Example:
    >>> from stemvla.training import RecipeError
    >>> issubclass(RecipeError, ValueError)
    True
"""

from __future__ import annotations

from stemvla._checks import StemVLAInputError


class RecipeError(StemVLAInputError):
    """A user-facing recipe error; the CLI prints its one-line message and exits with status 2."""
