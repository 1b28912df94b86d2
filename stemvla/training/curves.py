"""Training curves: the scalars a run logged (CSV logger, ``metrics.jsonl``) read back, and drawn as PNGs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def read_scalars(run_dir: Path, exp_name: str = "logs") -> dict[str, list[tuple[int, float]]]:
    """Scalars written by the CSV logger: ``{name: [(step, value), ...]}`` (last value per step)."""
    out: dict[str, list[tuple[int, float]]] = {}
    root = Path(run_dir) / exp_name / "scalars"
    for csv in sorted(root.glob("*.csv")) if root.is_dir() else []:
        rows: dict[int, float] = {}
        for line in csv.read_text().splitlines():
            parts = line.split(",")
            if len(parts) >= 2:
                try:
                    rows[int(float(parts[0]))] = float(parts[1])
                except ValueError:
                    continue
        out[csv.stem] = sorted(rows.items())
    return out


def read_jsonl_scalars(path: Path) -> dict[str, list[tuple[int, float]]]:
    r"""Finite numbers of a ``metrics.jsonl`` (one ``{"step": n, name: value, ...}`` per line) as
    ``{name: [(step, value), ...]}``, the last value per step (a resumed run logs some steps again).

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "m.jsonl"
        >>> _ = p.write_text('{"step": 1, "a": 0.5}\n{"step": 1, "a": 0.7}\n{"step": 2, "a": NaN}\n')
        >>> read_jsonl_scalars(p)
        {'a': [(1, 0.7)]}
    """
    rows: dict[str, dict[int, float]] = {}
    lines = Path(path).read_text().splitlines() if Path(path).is_file() else []
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a kill -9
            continue
        step = row.pop("step", None)
        for name, value in row.items():
            if isinstance(step, int) and isinstance(value, int | float) and np.isfinite(value):
                rows.setdefault(name, {})[step] = float(value)
    return {name: sorted(values.items()) for name, values in rows.items()}


def plot_curves(
    series: dict[str, list[tuple[int, float]]], path: Path, *, title: str, ylabel: str, logy: bool = False
) -> Path | None:
    """One PNG with a line per series (skipped when there is nothing to plot)."""
    series = {k: v for k, v in series.items() if v}
    if not series:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, values in series.items():
        steps, ys = zip(*values)
        ax.plot(steps, ys, label=name, marker="o" if len(values) < 12 else None)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logy and all(y > 0 for v in series.values() for _, y in v):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
