"""Shared by the recipe tests: a tiny saved checkpoint."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stemvla import make_stemvla
from stemvla.training import save_checkpoint


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    """A freshly initialised ``tiny`` StemVLA saved as an offline_bc-style checkpoint (seed 0)."""
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "ckpt", make_stemvla("tiny"))
