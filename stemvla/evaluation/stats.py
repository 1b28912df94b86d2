"""Confidence intervals of success rates, as every evaluation table reports them.

Example:
    >>> wilson_interval(40, 50)
    (0.6696..., 0.8875...)
    >>> paired_test("1100110011", "1111111111")["p_value"]
    0.125
"""

from __future__ import annotations

import math

__all__ = ["mcnemar_exact", "paired_test", "wilson_interval"]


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


def mcnemar_exact(before_only: int, after_only: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pairs (a binomial test at 1/2).

    ``before_only``: episodes solved before and not after; ``after_only``: the reverse. Concordant
    pairs carry no information about a change, so they do not enter.

    Example:
        >>> mcnemar_exact(0, 6), mcnemar_exact(3, 3), mcnemar_exact(0, 0)
        (0.03125, 1.0, 1.0)
    """
    if before_only < 0 or after_only < 0:
        raise ValueError(f"discordant counts must be >= 0, got {before_only} and {after_only}")
    n, k = before_only + after_only, min(before_only, after_only)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2.0 * tail)


def paired_test(before: str, after: str) -> dict[str, float | int]:
    """Compare two evaluations of the same episodes, given as ``"0"``/``"1"`` outcome strings.

    Returns the 2x2 counts, both success rates and the exact McNemar p-value.

    Example:
        >>> paired_test("0011", "0111")
        {'n': 4, 'both': 2, 'before_only': 0, 'after_only': 1, 'neither': 1, 'before': 0.5, 'after': 0.75, 'p_value': 1.0}
    """
    if len(before) != len(after) or set(before + after) - {"0", "1"}:
        raise ValueError(
            f"paired outcomes must be equal-length strings of 0/1, got lengths {len(before)} and {len(after)}"
        )
    pairs = list(zip(before, after, strict=True))
    count = {ab: sum(p == ab for p in pairs) for ab in (("1", "1"), ("1", "0"), ("0", "1"), ("0", "0"))}
    n = len(pairs)
    return {
        "n": n,
        "both": count["1", "1"],
        "before_only": count["1", "0"],
        "after_only": count["0", "1"],
        "neither": count["0", "0"],
        "before": before.count("1") / max(n, 1),
        "after": after.count("1") / max(n, 1),
        "p_value": mcnemar_exact(count["1", "0"], count["0", "1"]),
    }
