"""Policy loading (stemvla.training.policy_loading): a checkpoint of another architecture, or none at
all, is a one-line error."""

from __future__ import annotations

from pathlib import Path

import pytest

from stemvla import make_stemvla
from stemvla.training import RunError, load_policy, save_checkpoint


def test_checkpoint_of_another_preset_is_one_line(tmp_path: Path) -> None:
    ckpt = save_checkpoint(tmp_path / "tiny", make_stemvla("tiny"))
    small = make_stemvla("small", device="meta").config.to_dict()
    with pytest.raises(RunError) as exc:
        load_policy(ckpt, expect_model=small)
    text = str(exc.value)
    assert "'tiny'" in text and "'small'" in text and "hidden_size: 32 vs 128" in text and "\n" not in text
    with pytest.raises(RunError, match="checkpoint not found"):
        load_policy(tmp_path / "nothing")
