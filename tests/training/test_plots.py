"""A run's figures: loss curves from its logged scalars, success bars from an evaluation."""

from __future__ import annotations

from pathlib import Path

from stemvla.training.plots import plot_run


def _scalar(run: Path, name: str, rows: list[tuple[int, float]]) -> None:
    path = run / "logs" / "scalars" / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{s},{v}\n" for s, v in rows))


def test_plot_run_draws_losses_and_success(tmp_path: Path) -> None:
    _scalar(tmp_path, "train_loss", [(1, 1.0), (2, 0.5)])
    _scalar(tmp_path, "val_loss", [(2, 0.7)])
    _scalar(tmp_path, "eval_success_rate", [(2, 0.3)])
    plot_run(tmp_path, None)
    assert (tmp_path / "loss.png").stat().st_size > 1000 and (tmp_path / "success.png").is_file()
    summary = {
        "tasks": {"0": {"success_rate": 0.5, "ci95": [0.2, 0.8]}, "1": {"success_rate": 1.0, "ci95": [0.7, 1.0]}},
        "success_rate": 0.75, "ci95": [0.5, 0.9], "suite": "libero_goal", "protocol": {"replan_every": 4},
    }  # fmt: skip
    (tmp_path / "success.png").unlink()
    plot_run(tmp_path, summary)
    assert (tmp_path / "success.png").stat().st_size > 1000
