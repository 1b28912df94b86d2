"""Confidence intervals of success rates, as every evaluation table reports them.

Example:
    >>> wilson_interval(40, 50)
    (0.6696..., 0.8875...)
"""

from __future__ import annotations

import math

__all__ = ["wilson_interval"]


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (``(0, 1)`` when ``n == 0``).

    Example:
        >>> wilson_interval(0, 10)[0], round(wilson_interval(10, 10)[1], 3)
        (0.0, 1.0)
    """
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)
