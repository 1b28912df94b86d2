"""A task's evaluation protocol (stemvla.evaluation.protocol): one-line checks, swapped and blank
instructions, LIBERO-PRO suites."""

from __future__ import annotations

import pytest

from stemvla.configs.train import ConfigError, EvalConfig
from stemvla.evaluation import check_protocol, task_protocol


def test_instruction_modes_and_perturbations_are_checked_in_one_line() -> None:
    with pytest.raises(
        ConfigError, match=r"instruction='swap'.*expected one of \('own', 'swapped', 'blank'\)"
    ):
        check_protocol(EvalConfig(instruction="swap"))
    with pytest.raises(ConfigError, match=r"perturbation='position'.*'swap', 'lan', 'object', 'task'"):
        check_protocol(EvalConfig(perturbation="position"))
    with pytest.raises(ConfigError, match=r"swapped needs at least two tasks.*tasks=\(0,\)"):
        check_protocol(EvalConfig(tasks=(0,), instruction="swapped"))
    check_protocol(EvalConfig(tasks=(0, 3), instruction="blank", perturbation="lan"))


@pytest.mark.libero
def test_task_protocol_swaps_cyclically_blanks_and_reads_libero_pro_instructions() -> None:
    swapped = EvalConfig(suite="libero_goal", tasks=(1, 7, 8), instruction="swapped")
    got = [task_protocol(swapped, t) for t in (1, 7, 8)]
    assert [p.init_states_task for p in got] == [7, 8, 1]
    assert [p.instruction for p in got] == [
        "put the bowl on the stove",
        "turn on the stove",
        "put the bowl on the plate",
    ]
    blank = task_protocol(EvalConfig(suite="libero_goal", instruction="blank"), 1)
    assert blank.instruction == "" and blank.init_states_task == 1
    # LIBERO-PRO keeps a changed task's instruction in its BDDL only (the registry's is the old one)
    changed = task_protocol(EvalConfig(suite="libero_goal", perturbation="task"), 1)
    assert changed.env_suite == "libero_goal_task" and changed.instruction == "put the plate on the stove"
    moved = task_protocol(EvalConfig(suite="libero_goal", perturbation="swap"), 1)
    assert moved.env_suite == "libero_goal_swap" and moved.instruction == "put the bowl on the stove"
