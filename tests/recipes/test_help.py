"""``--help`` / ``-h`` of every recipe: exit 0, usage, presets, and every key with type, default and
meaning (in process through each recipe's ``main``; one subprocess run of ``python -m``)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from stemvla.recipes import evaluate, generate_demos, offline_bc, online_finetune, report
from stemvla.recipes.common import run_cli

CASES = {
    "offline_bc": (
        offline_bc.main,
        ["stemvla-train", "goal-suite", "optim.lr: float = 0.0006", "eval.tasks: tuple[int, ...] = (0,)",
         "actor: 'dit' | 'flow' = 'dit'", "model.backbone.num_layers: int = 4", "Learning rate of the action head"],
    ),
    "online_finetune": (
        online_finetune.main,
        ["stemvla-finetune", "libero", "train.iterations: int = 30", "model.init_from: str | None = None",
         "env.backend: 'direct' | 'process' | 'ray' = 'direct'", "model.overrides.camera_size: int"],
    ),
    "evaluate": (
        evaluate.main,
        ["stemvla-eval", "num_episodes: int = 50", "replan_every: int = 4", "actor: dict[str, any] = {}",
         "perturbation: '' | 'swap' | 'lan' | 'object' | 'task' = ''"],
    ),
    "generate_demos": (
        generate_demos.main,
        ["stemvla-demos", "num_demos: int = 50", "tasks: list[int] | None = None",
         "compression: 'gzip' | 'lzf' | None = None", "expert.drop_height: float = 0.0", "--no-progress"],
    ),
    "report": (report.main, ["stemvla-report", "out: str = ''", "Also write the tables"]),
}  # fmt: skip


@pytest.mark.parametrize("recipe", list(CASES))
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_exits_0_and_lists_keys_with_types_and_defaults(recipe: str, flag: str, capsys) -> None:
    main, expected = CASES[recipe]
    with pytest.raises(SystemExit) as exc:
        run_cli(main, [flag])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: python -m stemvla.recipes.{recipe} ")
    missing = [line for line in expected if line not in text]
    assert not missing, missing


def test_help_shows_the_named_presets_defaults(capsys) -> None:
    assert offline_bc.main(["quick", "--help"]) == 0
    text = capsys.readouterr().out
    assert "keys (defaults of preset 'quick'):" in text and "optim.max_steps: int = 30" in text
    assert "model.camera_size: int = 128" in text  # the quick preset's model override
    assert online_finetune.main(["libero", "-h"]) == 0
    assert "env.kind: 'toy' | 'libero' = 'libero'" in capsys.readouterr().out


def test_python_m_help_runs_and_a_bad_value_is_one_line() -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "stemvla.recipes.online_finetune"]
    done = subprocess.run([*cmd, "--help"], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0 and "train.iterations: int = 30" in done.stdout, done.stderr
    bad = subprocess.run(
        [*cmd, "quick", "train.iterations=ten"], capture_output=True, text=True, env=env, timeout=600
    )
    assert bad.returncode == 2
    assert bad.stderr.strip() == "error: online_finetune: train.iterations: expected an int, got 'ten'"
