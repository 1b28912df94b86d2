"""Configs and values as JSON: what checkpoints, pointers and logged hyperparameters are written with.

Example:
    >>> import json
    >>> from pathlib import Path
    >>> json.dumps({"out": Path("runs"), "lr": torch.tensor(0.5)}, default=json_default)
    '{"out": "runs", "lr": 0.5}'
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch


def config_as_dict(cfg: Any) -> Any:
    if cfg is None:
        return None
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return cfg


def json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")
