"""The report recipe: results files laid out as the paper's suite, ablation, instruction and
robustness tables (no simulator: the results files are written here)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stemvla.configs.cli import ConfigError
from stemvla.configs.train import EvalConfig
from stemvla.evaluation import EpisodeResult, summarize
from stemvla.recipes import report
from stemvla.recipes.common import RunError


def _write(path: Path, suite: str, successes: int, episodes: int, **kw: object) -> Path:
    tasks = kw.pop("task_ids", range(10))
    policy = {
        "actor": kw.pop("actor", "dit"),
        "use_history": kw.pop("use_history", True),
        "use_fsgwp": kw.pop("use_fsgwp", True),
    }
    sampler = kw.pop(
        "sampler", {"class": "DiTActor", "num_inference_steps": 10, "timestep_spacing": "leading"}
    )
    cfg = EvalConfig(suite=suite, num_episodes=episodes, **kw)
    results = [
        EpisodeResult(suite, t, i, i < successes, 10, 0.0)
        for i in range(episodes)
        for t in [tasks[i % len(tasks)]]
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summarize(results, cfg, policy=policy, actor=sampler)))
    return path


def test_tables_pool_seeds_and_keep_protocols_apart(tmp_path: Path) -> None:
    _write(tmp_path / "goal-s0" / "eval" / "results.json", "libero_goal", 40, 50)
    _write(tmp_path / "goal-s1" / "eval" / "results.json", "libero_goal", 45, 50)
    _write(
        tmp_path / "goal-s0" / "eval-swapped" / "results.json",
        "libero_goal",
        30,
        50,
        tasks=(0, 1),
        instruction="swapped",
    )
    _write(tmp_path / "goal-s0" / "eval-blank" / "results.json", "libero_goal", 5, 50, instruction="blank")
    _write(tmp_path / "goal-s0" / "eval-pro" / "results.json", "libero_goal", 1, 50, perturbation="swap")
    _write(tmp_path / "goal-nohist" / "eval" / "results.json", "libero_goal", 35, 50, use_history=False)
    # a periodic evaluation is not a result of the run
    _write(tmp_path / "goal-s0" / "periodic_eval" / "step_1" / "results.json", "libero_goal", 0, 5)
    results = report.find_results([tmp_path])
    assert len(results) == 6
    suites = report.suite_table(results)
    assert "| StemVLA (dit) |  |  | 85.0% [76.7, 90.7] (2 runs) |  |  |" in suites  # no Avg: suites missing
    assert "| paper (GPU, pretrained) | 96.0% | 96.0% | 92.0% | 86.0% | 92.5% |" in suites
    ablation = report.ablation_table(results)
    assert "| intact (dit) |  |  | 85.0% [76.7, 90.7] (2 runs) (paper 92.0) |  |" in ablation
    assert "| no 4D history (dit) |  |  | 70.0% [56.2, 80.9] (paper 90.5) |  |" in ablation
    instruction = report.instruction_table(results)
    assert (
        "| libero_goal | intact (dit) | 85.0% [76.7, 90.7] (2 runs) | 60.0% [46.2, 72.4] | 10.0% [4.3, 21.4] |"
        in instruction
    )
    assert "no 4D history" not in instruction  # measured with its own instruction only
    robustness = report.robustness_table(results)
    assert (
        "| libero_goal | intact (dit) | 85.0% [76.7, 90.7] (2 runs) | 2.0% [0.4, 10.5] |  |  |  |"
        in robustness
    )


def test_average_needs_every_suite(tmp_path: Path) -> None:
    for i, suite in enumerate(report.SUITE_COLUMNS):
        _write(tmp_path / f"r{i}" / "results.json", suite, 40 + i, 50)
    table = report.suite_table(report.find_results([tmp_path]))
    assert (
        "| StemVLA (dit) | 80.0% [67.0, 88.8] | 82.0% [69.2, 90.2] | 84.0% [71.5, 91.7] | 86.0% [73.8, 93.0] | 83.0% |"
        in table
    )


def test_cli_writes_the_tables_and_names_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = _write(tmp_path / "run" / "eval" / "results.json", "libero_object", 48, 50)
    out = tmp_path / "tables.md"
    assert report.main([str(tmp_path / "run"), f"out={out}"]) == 0
    assert "96.0% [86.5, 98.9]" in out.read_text() and str(src) in out.read_text()
    with pytest.raises(RunError, match=r"report: .*nope does not exist"):
        report.main([str(tmp_path / "nope")])
    with pytest.raises(ConfigError, match=r"report: .* 'outt'; the closest valid key is 'out'"):
        report.main([str(tmp_path / "run"), "outt=x"])
    bad = tmp_path / "bad" / "results.json"
    bad.parent.mkdir()
    bad.write_text("{not json")
    with pytest.raises(RunError, match=r"bad/results.json is not an evaluation results file"):
        report.main([str(bad)])


def test_results_without_a_policy_record_take_it_from_the_run_or_stay_unknown(tmp_path: Path) -> None:
    path = _write(tmp_path / "run" / "eval" / "results.json", "libero_object", 45, 50)
    summary = json.loads(path.read_text())
    del summary["policy"]  # as evaluate wrote it before it recorded the variant
    path.write_text(json.dumps(summary))
    assert report.find_results([path])[0].variant == "unknown variant"
    model = {"actor": {"kind": "flow"}, "use_history": False, "use_fsgwp": True}
    (tmp_path / "run" / "config.json").write_text(json.dumps({"model": model}))
    result = report.find_results([path])[0]
    assert (result.variant, result.actor) == ("no 4D history", "flow")


def test_a_suite_cell_over_some_tasks_says_how_many(tmp_path: Path) -> None:
    _write(tmp_path / "r" / "results.json", "libero_goal", 30, 35, task_ids=[1, 2, 4, 6, 7, 8, 9])
    table = report.suite_table(report.find_results([tmp_path]))
    assert "| StemVLA (dit) |  |  | 85.7% [70.6, 93.7] (7 of 10 tasks) |  |  |" in table


def test_one_checkpoint_sampled_two_ways_makes_two_rows(tmp_path: Path) -> None:
    trailing = {"class": "DiTActor", "num_inference_steps": 10, "timestep_spacing": "trailing"}
    # docs/results keeps evaluations split over init states as <run>.eval-<part>.json
    _write(tmp_path / "object-dit.eval-0-4.json", "libero_object", 20, 50)
    _write(tmp_path / "object-dit.eval-5-9.json", "libero_object", 15, 50)
    _write(tmp_path / "object-dit.eval-trailing-0-9.json", "libero_object", 47, 100, sampler=trailing)
    results = report.find_results([tmp_path])
    assert len(results) == 3
    table = report.suite_table(results)
    assert "| StemVLA (dit, timestep_spacing=leading) |  | 35.0% [26.4, 44.7] (2 runs) |" in table
    assert "| StemVLA (dit, timestep_spacing=trailing) |  | 47.0% [37.5, 56.7] |" in table


def test_policies_trained_on_other_budgets_make_rows_of_their_own(tmp_path: Path) -> None:
    def budget(demos: int, steps: int) -> str:
        return json.dumps({"train": {"data": {"num_demos": demos}, "optim": {"max_steps": steps}}})

    # a docs/results copy (<run>.eval-<part>.json beside <run>.config.json) and two run directories
    # with the same budget and other seeds
    _write(tmp_path / "spatial20.eval-0-4.json", "libero_spatial", 20, 50, actor="flow")
    (tmp_path / "spatial20.config.json").write_text(budget(20, 5000))
    for seed, wins in ((0, 29), (1, 31)):
        _write(
            tmp_path / f"spatial50-s{seed}" / "eval" / "results.json",
            "libero_spatial",
            wins,
            50,
            actor="flow",
        )
        (tmp_path / f"spatial50-s{seed}" / "config.json").write_text(budget(50, 5000))
    table = report.suite_table(report.find_results([tmp_path]))
    assert "| StemVLA (flow, 20 demos) | 40.0% [27.6, 53.8] |" in table
    assert "| StemVLA (flow, 50 demos) | 60.0% [50.2, 69.1] (2 runs) |" in table


def test_the_standard_cell_is_also_scored_on_the_init_states_of_the_others(tmp_path: Path) -> None:
    """A blank-instruction or perturbed run on the first 20 init states is read against the standard
    run's score on those 20, not only against its score on all 50 (episode i starts from init state i
    here, successes are the first ones)."""
    _write(tmp_path / "a" / "eval" / "results.json", "libero_object", 30, 50)
    _write(tmp_path / "a" / "eval-blank" / "results.json", "libero_object", 2, 20, instruction="blank")
    _write(tmp_path / "a" / "eval-lan" / "results.json", "libero_object", 5, 20, perturbation="lan")
    _write(tmp_path / "a" / "eval-swap" / "results.json", "libero_object", 0, 50, perturbation="swap")
    results = report.find_results([tmp_path])
    own = "60.0% [46.2, 72.4]; 20/20 on the init states of"
    assert f"| {own} blank |  | 10.0%" in report.instruction_table(results)
    # the swap run used the standard run's own 50 init states: nothing to add for it
    assert f"| {own} lan | 0.0% [0.0, 7.1] | 25.0%" in report.robustness_table(results)
