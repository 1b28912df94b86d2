"""``bench/rl_libero.py``: its profiles are valid recipe configs and its table reports the paired test."""

import pytest

from stemvla.configs.rl import rl_config
from stemvla.rl.evaluation import check_libero_episodes
from tests.bench._load import load_bench


@pytest.mark.parametrize("profile", ["cpu", "cpu-paired", "gpu"])
def test_profiles_are_valid_libero_configs(profile: str) -> None:
    bench = load_bench("rl_libero")
    cfg = rl_config("libero", **bench.PROFILES[profile])
    ids = check_libero_episodes(cfg, "eval", cfg.eval.episodes)  # the held-out split holds them
    assert len(ids) == cfg.env.eval_init_states == 20
    if profile == "cpu-paired":
        assert cfg.eval.episodes * cfg.eval.seeds == 100  # the issue's >= 100 paired episodes


def test_table_reports_both_success_rates_and_the_mcnemar_test() -> None:
    bench = load_bench("rl_libero")
    before = {"success": 0.5, "successes": 2, "n": 4, "ci95": [0.15, 0.85]}
    after = {"success": 1.0, "successes": 4, "n": 4, "ci95": [0.51, 1.0]}
    summary = {
        "before": before,
        "after": after,
        "rollouts": [(1, 2.0, 0.5), (2, 2.0, 1.0)],
        "iterations": 2,
        "wall_s": 60.0,
        "paired": {"before_only": 0, "after_only": 2, "p_value": 0.5},
    }
    row = bench.table(summary).splitlines()[-1]
    assert "0.50 (2/4)" in row and "1.00 (4/4)" in row and "0 / 2, p = 0.5" in row
    assert "| n/a |" in bench.table({**summary, "paired": None}).splitlines()[-1]
