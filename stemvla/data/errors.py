"""The one error type of the data pipeline: it names the file (or dataset) and the key that is wrong.

Example:
    >>> from stemvla.data.errors import data_error
    >>> str(data_error("/d/x.hdf5", "data/demo_3/actions", "missing"))
    '/d/x.hdf5: data/demo_3/actions: missing'
"""

from __future__ import annotations

from os import PathLike

from stemvla._checks import NestedKey, StemVLAInputError


class StemVLADataError(StemVLAInputError):
    """Raised for unreadable, incomplete or mis-shaped data; the message starts with ``<source>: <key>:``."""


def data_error(source: str | PathLike, key: NestedKey, message: str) -> StemVLADataError:
    """Build a :class:`StemVLADataError` whose text reads ``"<source>: <key>: <message>"``."""
    key_text = "/".join(key) if isinstance(key, tuple) else str(key)
    return StemVLADataError(f"{source}: {key_text}: {message}")
