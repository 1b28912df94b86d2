"""bench/paper_train.py: the paper preset's pretrained parts at random init, and a measured run (tiny)."""

from __future__ import annotations

import json
import math

from tests.bench._load import load_bench


def test_random_init_overrides_name_every_pretrained_part_of_the_paper_preset():
    bench = load_bench("paper_train")
    from stemvla.policy.config import model_config

    overrides = bench.random_init_overrides("paper")
    assert overrides == {"geometry.pretrained": None, "image.pretrained": None, "text.pretrained": None}
    cfg = model_config("paper", **overrides)
    assert all(getattr(cfg, part).pretrained is None for part in ("geometry", "image", "text"))
    assert cfg.image.trainable is False and cfg.text.trainable is False  # still frozen, as published
    assert bench.random_init_overrides("tiny") == {}


def test_a_run_reports_time_memory_and_parameters(tmp_path):
    bench = load_bench("paper_train")
    out = tmp_path / "r.json"
    assert (
        bench.main(["--preset", "tiny", "--steps", "2", "--batch", "2", "--threads", "1", "--json", str(out)])
        == 0
    )
    result = json.loads(out.read_text())
    assert result["preset"] == "tiny" and result["steps"] == 2 and len(result["step_s"]) == 2
    assert result["params_total_M"] > 0 and result["peak_rss_GiB"] > 0 and result["s_per_step"] > 0
    assert math.isfinite(result["loss_last"])
