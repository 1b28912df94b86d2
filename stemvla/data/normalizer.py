"""Moved to :mod:`stemvla.normalize` (below both the policy and the data layer); re-exported here."""

from stemvla.normalize import Mode, Normalizer

__all__ = ["Mode", "Normalizer"]
