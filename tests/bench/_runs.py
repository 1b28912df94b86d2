"""Small trained runs for the bench tests (3 steps of ``quick`` on a written demo file).

Example:
    >>> callable(train_flow_run)
    True
"""

from pathlib import Path

from stemvla.configs.train import train_config
from stemvla.recipes.offline_bc import train
from stemvla.training import init_distributed
from tests.recipes.test_offline_bc import FAST, write_demo_file


def train_flow_run(root: Path, name: str, **extra: str) -> Path:
    """Train a 3-step flow-actor run under ``root/runs/name`` (features cached under ``root/cache``)."""
    demos = write_demo_file(root / "data" / "pick_up_the_bowl_demo.hdf5", lengths=(14, 12, 13, 12, 15)).parent
    over = dict(item.split("=", 1) for item in FAST)
    over |= {"data.source": str(demos), "data.val_fraction": "0.4", "optim.max_steps": "3"}
    # the frozen encoder's features cached, as in the default run: the bench must find the same cache
    over |= {"data.cache_features": "true", "data.cache_dir": str(root / "cache")}
    cfg = train_config("quick", actor="flow", out_dir=str(root / "runs"), run_name=name, **over, **extra)
    return Path(train(cfg, init_distributed("cpu"))["run_dir"])
