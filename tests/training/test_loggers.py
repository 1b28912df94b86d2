"""Run loggers (stemvla.training.loggers): W&B modes, the run id kept in the run dir, and an
evaluation's success table and videos sent to W&B (real wandb, offline: nothing leaves the machine)."""

from __future__ import annotations

import json

import imageio.v2 as imageio
import numpy as np
import pytest

from stemvla import training
from stemvla.configs.train import EvalConfig, LogConfig
from stemvla.evaluation import EpisodeResult, summarize


def test_bad_wandb_mode_is_one_line(tmp_path) -> None:
    with pytest.raises(
        training.RunError, match="log.wandb_mode must be one of auto, online, offline, disabled"
    ):
        training.make_logger(LogConfig(backend="wandb", wandb_mode="off"), tmp_path)


def test_wandb_mode_auto_follows_the_environment(monkeypatch) -> None:
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert training.wandb_mode("auto") == "disabled"
    monkeypatch.setenv("WANDB_MODE", "dryrun")
    assert training.wandb_mode("auto") == "offline"


def test_an_evaluation_sends_its_success_table_and_videos_to_wandb(tmp_path, monkeypatch) -> None:
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    cfg = EvalConfig(tasks=(0, 1), num_episodes=2)
    results = [
        EpisodeResult(cfg.suite, task, init, success, 5, 1.0)
        for task, init, success in [(0, 0, True), (0, 1, False), (1, 0, True), (1, 1, True)]
    ]
    summary = summarize(results, cfg)
    videos = tmp_path / "videos"
    videos.mkdir()
    imageio.mimwrite(
        videos / "task0_init0.mp4", list(np.zeros((4, 16, 16, 3), np.uint8)), fps=4, macro_block_size=1
    )
    logger = training.make_logger(
        LogConfig(backend="wandb", wandb_mode="offline"), tmp_path / "run", config=cfg
    )
    training.log_evaluation(logger, summary, 7, video_dir=videos)
    training.close_logger(logger)
    (run,) = (tmp_path / "run" / "wandb").glob("offline-run-*")
    (table,) = run.glob("files/media/table/eval/success_table_*.table.json")
    data = json.loads(table.read_text())
    assert data["columns"][:4] == ["task", "successes", "episodes", "success_rate"]
    assert [row[:4] for row in data["data"]] == [[0, 1, 2, 0.5], [1, 2, 2, 1.0]]
    assert list(run.glob("files/media/videos/eval/video/task0_init0_*.mp4"))
    scalars = training.read_scalars(tmp_path / "run")
    assert scalars["eval_success_task0"] == [(7, 0.5)] and scalars["eval_success_rate"] == [(7, 0.75)]
