"""A run's directory: its name, config.json and summary.json."""

from __future__ import annotations

import json
from pathlib import Path

from stemvla import make_stemvla
from stemvla.configs.train import train_config
from stemvla.training import init_distributed
from stemvla.training.bc_run_dir import resolve_run_dir, write_run_config, write_summary


def test_run_dir_is_named_and_records_config_and_summary(tmp_path: Path) -> None:
    info = init_distributed("cpu")
    named = resolve_run_dir(train_config("quick", out_dir=str(tmp_path), run_name="r"), info)
    assert named == tmp_path / "r" and named.is_dir()
    unnamed = resolve_run_dir(train_config("quick", out_dir=str(tmp_path)), info)
    assert unnamed.name.startswith("quick-tiny-")
    cfg = train_config("quick")
    write_run_config(named, cfg, make_stemvla("tiny"))
    saved = json.loads((named / "config.json").read_text())
    assert type(cfg).from_dict(saved["train"]) == cfg and saved["model"]["preset"] == "tiny"
    write_summary(named, {"step": 3, "eval": {"success_rate": 0.5, "episodes_detail": [1, 2]}})
    assert json.loads((named / "summary.json").read_text()) == {"step": 3, "eval": {"success_rate": 0.5}}
