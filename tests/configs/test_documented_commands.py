"""Every documented command line parses to the config it parsed to before the recipes shared one
parser: ``documented_commands.json`` holds ``[argv, config]`` pairs written by the per-recipe parsers
of commit de1b016 (offline_bc.parse_cli, online_finetune.parse_args, evaluate.eval_config_from,
generate_demos.parse_args on argparse) for the presets and the commands in README.md and docs/."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from stemvla.recipes import evaluate, generate_demos, offline_bc, online_finetune

BEFORE = json.loads((Path(__file__).parent / "documented_commands.json").read_text())


# fields added after the snapshot, with their defaults: a documented command must give exactly these
ADDED_SINCE = {
    "offline_bc": {("data", "lerobot_key_map"): "", ("eval", "video_size"): 256, ("eval", "device"): "auto"},
    "online_finetune": {
        ("eval", "seeds"): 1,
        ("algo", "kl_coeff"): 0.0,
        ("algo", "grpo_mixed_only"): False,
        ("eval", "num_videos"): 0,
    },
    "evaluate": {("video_size",): 256, ("device",): "auto"},
    "generate_demos": {},
}


def _json(cfg) -> dict:
    return json.loads(json.dumps(cfg, sort_keys=True))


def _without_added(recipe: str, cfg: dict) -> dict:
    for path, default in ADDED_SINCE[recipe].items():
        *parents, name = path
        section = cfg
        for p in parents:
            section = section[p]
        assert section.pop(name) == default, f"{recipe}: {'.'.join(path)} is not its default"
    return cfg


def _after(recipe: str, argv: list[str]) -> dict:
    if recipe == "offline_bc":
        return offline_bc.parse_cli(argv).to_dict()
    if recipe == "online_finetune":
        return online_finetune.parse_args(argv).to_dict()
    if recipe == "evaluate":
        _, overrides = evaluate.parse_cli(["runs/x", *argv])
        return dataclasses.asdict(evaluate.eval_config_from(None, overrides))
    return dataclasses.asdict(generate_demos.parse_args(argv))


CASES = [(recipe, argv, cfg) for recipe, pairs in BEFORE.items() for argv, cfg in pairs]


@pytest.mark.parametrize(
    "recipe, argv, before", CASES, ids=[f"{r}:{' '.join(a) or '<none>'}"[:80] for r, a, _ in CASES]
)
def test_documented_command_parses_as_before(recipe: str, argv: list[str], before: dict) -> None:
    assert _without_added(recipe, _json(_after(recipe, argv))) == before


def test_the_fixture_covers_every_preset_and_recipe() -> None:
    from stemvla.configs.rl import RL_PRESETS
    from stemvla.configs.train import PRESETS

    first = {recipe: {a[0] for a, _ in pairs if a} for recipe, pairs in BEFORE.items()}
    assert set(PRESETS) <= first["offline_bc"] and set(RL_PRESETS) <= first["online_finetune"]
    assert {"evaluate", "generate_demos"} <= set(BEFORE)
