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
