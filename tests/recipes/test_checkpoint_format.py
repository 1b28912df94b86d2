"""A recipe checkpoint is a save_pretrained directory plus training files; format 1 still loads."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_model

from stemvla import keys, make_stemvla
from stemvla.policy import StemVLAPolicy
from stemvla.recipes.common import load_policy, read_checkpoint_config, save_checkpoint
from stemvla.synthetic import synthetic_batch


def _actions(policy) -> torch.Tensor:
    with torch.no_grad():
        return policy.eval()(synthetic_batch(policy.config, batch_size=2), seed=0)[keys.ACTION_CHUNK]


def test_checkpoint_is_a_pretrained_dir_plus_training_files(tmp_path: Path) -> None:
    policy = make_stemvla("tiny")
    optimizer = torch.optim.AdamW(policy.parameters())
    ckpt = save_checkpoint(
        tmp_path / "step_1", policy, train_config={"lr": 1e-3}, optimizer=optimizer, trainer_state={"step": 1}
    )
    names = {p.name for p in ckpt.iterdir()}
    assert {"config.json", "model.safetensors", "train_config.json", "optimizer.pt", "trainer_state.json"} <= names
    saved = read_checkpoint_config(ckpt)
    assert saved == {"format": 2, "model": json.loads(json.dumps(policy.config.to_dict())), "train": {"lr": 1e-3}}
    expected = _actions(policy)
    assert torch.equal(_actions(StemVLAPolicy.from_pretrained(ckpt)), expected)
    assert torch.equal(_actions(load_policy(ckpt)), expected)


def test_a_bare_save_pretrained_dir_is_a_checkpoint(tmp_path: Path) -> None:
    policy = make_stemvla("tiny", actor="flow")
    policy.save_pretrained(tmp_path)
    assert read_checkpoint_config(tmp_path)["train"] is None
    assert torch.equal(_actions(load_policy(tmp_path)), _actions(policy))


def test_format_1_checkpoint_still_loads(tmp_path: Path) -> None:
    policy = make_stemvla("tiny", actor="flow")
    save_model(policy, str(tmp_path / "model.safetensors"))
    config = {"format": 1, "model": policy.config.to_dict(), "train": {"lr": 1e-3}}
    (tmp_path / "config.json").write_text(json.dumps(config))
    assert read_checkpoint_config(tmp_path)["train"] == {"lr": 1e-3}
    assert torch.equal(_actions(load_policy(tmp_path)), _actions(policy))
