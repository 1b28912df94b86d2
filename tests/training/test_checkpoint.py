"""Training checkpoints (stemvla.training.checkpoint): a save_pretrained directory plus training files,
written and read back whole; format 1 still loads."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_model

from stemvla import keys, make_stemvla
from stemvla.configs.train import train_config
from stemvla.data.stats import DatasetStats, FieldStats
from stemvla.policy import StemVLAPolicy
from stemvla.synthetic import synthetic_batch
from stemvla.training import (
    CONFIG_FILE,
    MODEL_FILE,
    OPTIMIZER_FILE,
    STATS_FILE,
    TRAINER_FILE,
    load_policy,
    make_normalizers,
    read_checkpoint_config,
    save_checkpoint,
    trained_device,
)


def _stats() -> DatasetStats:
    x = torch.linspace(-1, 1, 20)[:, None]
    action = FieldStats.compute(torch.cat([x.repeat(1, 6) * 0.5, x.sign()], dim=1))
    state = FieldStats.compute(torch.randn(20, 8, generator=torch.Generator().manual_seed(0)))
    return DatasetStats(action=action, state=state, num_frames=20, data_fingerprint="test")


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
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "optimizer.pt",
        "trainer_state.json",
    } <= names
    saved = read_checkpoint_config(ckpt)
    assert saved == {
        "format": 2,
        "model": json.loads(json.dumps(policy.config.to_dict())),
        "train": {"lr": 1e-3},
    }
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


def test_checkpoint_round_trip_same_actions(tmp_path: Path) -> None:
    torch.manual_seed(0)
    policy = make_stemvla("tiny")
    stats = _stats()
    policy.set_normalizers(*make_normalizers(stats))
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    ckpt = save_checkpoint(
        tmp_path / "ckpt", policy, train_config=train_config("quick"), stats=stats, optimizer=opt,
        trainer_state={"step": 3},
    )  # fmt: skip
    for name in (MODEL_FILE, CONFIG_FILE, STATS_FILE, OPTIMIZER_FILE, TRAINER_FILE):
        assert (ckpt / name).is_file(), name
    assert not list(tmp_path.glob(".tmp-*"))
    assert set(torch.load(ckpt / OPTIMIZER_FILE, weights_only=True)) == {"optimizer", "scheduler"}
    loaded = load_policy(ckpt)
    td = synthetic_batch(policy.config, batch_size=2)
    policy.eval()
    a = policy(td.clone(), seed=7)[keys.ACTION_CHUNK]
    b = loaded(td.clone(), seed=7)[keys.ACTION_CHUNK]
    assert torch.equal(a, b)
    assert torch.equal(loaded.action_normalizer.scale, policy.action_normalizer.scale)
    # overwrite in place (atomic replace of an existing checkpoint)
    save_checkpoint(ckpt, policy, trainer_state={"step": 4})
    assert json.loads((ckpt / TRAINER_FILE).read_text())["step"] == 4


def test_trained_device_is_what_the_checkpoint_recorded(tmp_path: Path) -> None:
    # trainer_state.json's device, else the train config's setting
    recorded = save_checkpoint(tmp_path / "a", make_stemvla("tiny"), trainer_state={"device": "cuda:0"})
    assert trained_device(recorded) == "cuda:0"
    setting = save_checkpoint(tmp_path / "b", make_stemvla("tiny"), train_config={"device": "cpu"})
    assert trained_device(setting) == "cpu"
    assert trained_device(save_checkpoint(tmp_path / "c", make_stemvla("tiny"))) is None
