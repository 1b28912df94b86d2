"""The figures of a training run: loss curves and LIBERO success rates.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> run = Path(tempfile.mkdtemp())
    >>> summary = {"tasks": {"0": {"success_rate": 0.5, "ci95": [0.1, 0.9]}}, "success_rate": 0.5,
    ...            "ci95": [0.1, 0.9], "suite": "libero_object", "protocol": {"replan_every": 4}}
    >>> success_bars(summary, run / "success.png")
    >>> (run / "success.png").stat().st_size > 0
    True
"""

from __future__ import annotations

from pathlib import Path

from stemvla.training.curves import plot_curves, read_scalars


def plot_run(run_dir: Path, summary: dict | None, *, title: str = "StemVLA offline BC") -> None:
    """``loss.png`` from the logged train / val losses; ``success.png`` from the final evaluation's
    ``summary`` (per task, with 95% intervals), else from the periodic evaluations' success rates."""
    scalars = read_scalars(run_dir)
    losses = {k: v for k, v in scalars.items() if k.startswith(("train_loss", "val_loss"))}
    plot_curves(losses, run_dir / "loss.png", title=title, ylabel="loss", logy=True)
    success = {k: v for k, v in scalars.items() if k == "eval_success_rate"}
    if summary is not None:
        success_bars(summary, run_dir / "success.png")
    elif success:
        plot_curves(success, run_dir / "success.png", title="LIBERO success", ylabel="success rate")


def success_bars(summary: dict, path: Path) -> None:
    """A bar per task and one for all tasks: an evaluation summary's success rates and 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"task {t}" for t in summary["tasks"]] + ["all"]
    rates = [t["success_rate"] for t in summary["tasks"].values()] + [summary["success_rate"]]
    cis = [t["ci95"] for t in summary["tasks"].values()] + [summary["ci95"]]
    err = [[r - lo for r, (lo, _) in zip(rates, cis)], [hi - r for r, (_, hi) in zip(rates, cis)]]
    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(names)), 3.5))
    ax.bar(names, rates, yerr=err, capsize=4, color="tab:green")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(f"{summary['suite']}, replan every {summary['protocol']['replan_every']}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
