"""What an RL run logs: the statistics of a collected batch, the scalars (torchrl CSV / W&B logger and
``metrics.jsonl`` in the run dir) and the PNG curves drawn from ``metrics.jsonl``.

Example:
    >>> import tempfile
    >>> from stemvla.configs.rl import rl_config
    >>> run_dir = Path(tempfile.mkdtemp())
    >>> metrics = RunMetrics(run_dir, rl_config("quick", **{"run.log": ""}))
    >>> metrics.log({"rollout/success": 0.5, "note": "not a scalar"}, 1)
    >>> (run_dir / "metrics.jsonl").read_text()
    '{"step": 1, "rollout/success": 0.5}\\n'
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase

from stemvla import keys
from stemvla.configs.rl import RLConfig
from stemvla.training import close_logger, make_logger, plot_curves, read_jsonl_scalars

__all__ = ["CURVES", "RunMetrics", "plot_metrics", "rollout_stats"]

# The PNG curves of a run: file -> (title, y label, the metrics.jsonl keys drawn)
CURVES = {
    "success.png": ("greedy and rollout success", "success rate", ("eval/success", "rollout/success")),
    "return.png": ("return per finished episode", "return", ("rollout/return",)),
    "ratio.png": ("PPO ratio", "ratio", ("train/ratio", "train/clip_fraction")),
    "kl.png": ("approximate KL, and KL to the starting policy", "KL", ("train/approx_kl", "train/kl_ref")),
    "value_loss.png": ("critic", "loss", ("train/loss_critic",)),
}


def rollout_stats(batch: TensorDictBase) -> dict[str, float]:
    """``rollout/*`` scalars of a collected batch: finished episodes, their success rate, the mean
    reward and the reward per finished episode.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False], [True]])
        >>> nxt = {"done": done, "success": done.clone(), "reward": done.float()}
        >>> rollout_stats(TensorDict({"next": nxt}, [2]))["rollout/success"]
        1.0
    """
    done = batch.get(("next", "done")).reshape(-1)
    succ = batch.get(("next", keys.SUCCESS)).reshape(-1) & done
    episodes = int(done.sum())
    reward = batch.get(("next", "reward")).float()
    return {
        "rollout/episodes": float(episodes),
        "rollout/success": float(succ.sum()) / episodes if episodes else float("nan"),
        "rollout/reward": float(reward.mean()),
        # reward per finished episode (sparse success: the success rate; a cut-off episode's part counts)
        "rollout/return": float(reward.sum()) / episodes if episodes else float("nan"),
    }


class RunMetrics:
    """Scalars to the shared recipe logger (torchrl CSV/wandb, :func:`stemvla.training.make_logger`,
    which also logs the full config to W&B; none with ``run.log=""``) plus a ``metrics.jsonl`` copy in
    the run dir. Non-numeric values are left out; non-finite ones reach only ``metrics.jsonl``."""

    def __init__(self, run_dir: Path, cfg: RLConfig) -> None:
        from stemvla.configs.train import LogConfig

        r = cfg.run
        self.path = run_dir / "metrics.jsonl"
        log_cfg = LogConfig(backend=r.log, wandb_project=r.wandb_project, wandb_mode=r.wandb_mode)
        self.logger = make_logger(log_cfg, run_dir, config=cfg) if r.log else None

    def log(self, metrics: dict[str, Any], step: int) -> None:
        row = {k: v for k, v in metrics.items() if isinstance(v, int | float) and not isinstance(v, bool)}
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, **row}) + "\n")
        if self.logger is not None:
            for k, v in row.items():
                if math.isfinite(v):
                    self.logger.log_scalar(k.replace("/", "_"), float(v), step=step)

    def close(self) -> None:
        if self.logger is not None:
            close_logger(self.logger)


def plot_metrics(run_dir: Path) -> list[Path]:
    r"""Write the :data:`CURVES` PNGs from ``metrics.jsonl`` (whatever the logger backend); returns them.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); _ = (d / "metrics.jsonl").write_text('{"step": 1, "train/ratio": 1.0}\n')
        >>> [p.name for p in plot_metrics(d)]
        ['ratio.png']
    """
    series = read_jsonl_scalars(run_dir / "metrics.jsonl")
    written = []
    for name, (title, ylabel, names) in CURVES.items():
        path = plot_curves({k: series.get(k, []) for k in names}, run_dir / name, title=title, ylabel=ylabel)
        written += [path] if path is not None else []
    return written
