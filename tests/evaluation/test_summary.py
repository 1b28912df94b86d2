"""results.json and its markdown table (stemvla.evaluation.summary): the protocol, each task's
instruction and scene."""

from __future__ import annotations

from stemvla.configs.train import EvalConfig
from stemvla.evaluation import EpisodeResult, TaskProtocol, markdown_table, summarize


def test_summary_and_markdown_report_the_protocol() -> None:
    cfg = EvalConfig(tasks=(0, 1), num_episodes=2, replan_every=3)
    results = [
        EpisodeResult("libero_object", t, i, ok, 100, 1.0)
        for t, i, ok in [(0, 0, True), (0, 1, True), (1, 0, False), (1, 1, True)]
    ]
    summary = summarize(results, cfg)
    assert summary["success_rate"] == 0.75 and summary["tasks"]["0"]["success_rate"] == 1.0
    assert summary["protocol"]["replan_every"] == 3 and summary["protocol"]["max_steps"] == 280
    table = markdown_table(summary)
    assert "Replan every 3 steps" in table and "| libero_object | 1 |  | 50.0% |" in table


def test_summary_and_table_name_each_task_instruction_and_scene() -> None:
    cfg = EvalConfig(suite="libero_goal", tasks=(1, 7), instruction="swapped")
    protocols = {
        1: TaskProtocol("libero_goal", 1, "put the bowl on the stove", 7),
        7: TaskProtocol("libero_goal", 7, "turn on the stove", 1),
    }
    results = [EpisodeResult("libero_goal", t, 0, t == 7, 50, 1.0) for t in (1, 7)]
    summary = summarize(results, cfg, protocols)
    assert summary["protocol"]["instruction"] == "swapped" and summary["protocol"]["perturbation"] == ""
    assert summary["tasks"]["7"]["instruction"] == "turn on the stove"
    assert summary["tasks"]["7"]["init_states_task"] == 1
    table = markdown_table(summary)
    assert "Swapped instructions" in table
    assert '| libero_goal | 7 | "turn on the stove" (init states of task 1) | 100.0% |' in table


def test_goal_predicates_met_add_up_per_task_and_suite() -> None:
    # a two-stage task: one episode did both stages, one did the first, one nothing
    results = [
        EpisodeResult("libero_10", 0, i, i == 0, 100, 1.0, goals_met=met, num_goals=2)
        for i, met in enumerate((2, 1, 0))
    ]
    summary = summarize(results, EvalConfig(suite="libero_10", tasks=(0,), num_episodes=3))
    assert (summary["tasks"]["0"]["goals_met"], summary["tasks"]["0"]["goals"]) == (3, 6)
    assert (summary["goals_met"], summary["goals"]) == (3, 6)
    table = markdown_table(summary)
    assert "| goals met |" in table and table.splitlines()[-1].endswith("| | 3/6 |")
