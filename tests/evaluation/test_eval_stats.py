"""Wilson score intervals of success rates (stemvla.evaluation.stats)."""

from __future__ import annotations

import pytest

from stemvla.evaluation import wilson_interval


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(40, 50)
    assert lo == pytest.approx(0.6696, abs=1e-4) and hi == pytest.approx(0.8875, abs=1e-4)
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2
    lo, hi = wilson_interval(25, 50)
    assert lo + hi == pytest.approx(1.0)


def test_mcnemar_exact_matches_the_binomial_tail() -> None:
    from stemvla.evaluation import mcnemar_exact

    # 1 of 9 discordant pairs against the change: 2 * (1 + 9) / 2**9
    assert mcnemar_exact(1, 8) == pytest.approx(20 / 512)
    assert mcnemar_exact(8, 1) == mcnemar_exact(1, 8)
    assert mcnemar_exact(5, 5) == 1.0 and mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 5) > 0.05 > mcnemar_exact(0, 6)
    with pytest.raises(ValueError, match="discordant counts must be >= 0"):
        mcnemar_exact(-1, 2)


def test_paired_test_counts_the_four_cells() -> None:
    from stemvla.evaluation import paired_test

    got = paired_test("110010", "011011")
    assert (got["both"], got["before_only"], got["after_only"], got["neither"]) == (2, 1, 2, 1)
    assert got["n"] == 6 and got["before"] == pytest.approx(0.5) and got["after"] == pytest.approx(4 / 6)
    with pytest.raises(ValueError, match="equal-length strings of 0/1, got lengths 2 and 3"):
        paired_test("01", "011")
    with pytest.raises(ValueError, match="equal-length"):
        paired_test("0x", "01")
