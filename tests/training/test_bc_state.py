"""BC run state: checkpoints and their resume, init_from, and the BEST pointer."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from stemvla import make_stemvla
from stemvla.configs.train import train_config
from stemvla.data.stats import DatasetStats, FieldStats
from stemvla.training import TRAIN_WEIGHTS_FILE, TRAINER_FILE, RunError, save_checkpoint
from stemvla.training.bc_state import BCCheckpointer, init_weights_from, restore_training, update_best
from stemvla.training.ema import WeightEMA
from stemvla.training.optim import make_optimizer, make_scheduler


def _stats() -> DatasetStats:
    g = torch.Generator().manual_seed(0)
    return DatasetStats(
        FieldStats.compute(torch.randn(20, 7, generator=g)), FieldStats.compute(torch.randn(20, 8, generator=g)),
        20, "test",
    )  # fmt: skip


def _parts(cfg, ema_decay: float = 0.0):
    torch.manual_seed(0)
    policy = make_stemvla("tiny")
    optimizer = make_optimizer(policy, cfg)
    scheduler = make_scheduler(optimizer, 10, cfg)
    streams = {"sampler": torch.Generator().manual_seed(3)}
    ema = WeightEMA(policy, ema_decay) if ema_decay else None
    return policy, optimizer, scheduler, streams, ema


def test_a_checkpoint_resumes_weights_schedule_streams_and_ema(tmp_path: Path) -> None:
    cfg = train_config("quick")
    policy, optimizer, scheduler, streams, ema = _parts(cfg, ema_decay=0.5)
    with torch.no_grad():
        next(iter(policy.actor.parameters())).add_(1.0)
    ema.update(policy)
    optimizer.step()
    scheduler.step()
    saver = BCCheckpointer(
        tmp_path, cfg, policy, optimizer, scheduler, _stats(), streams, ema,
        steps_per_epoch=2, total_steps=10, world_size=1, device=torch.device("cpu"),
    )  # fmt: skip
    path = saver.save(1, {"loss": 0.5}, best=None)
    assert (path / TRAIN_WEIGHTS_FILE).is_file()
    assert json.loads((path / TRAINER_FILE).read_text())["epoch"] == 0.5
    drawn = torch.rand(2, generator=streams["sampler"])
    policy2, optimizer2, scheduler2, streams2, ema2 = _parts(cfg, ema_decay=0.5)
    step, best = restore_training(tmp_path, cfg, policy2, optimizer2, scheduler2, streams2, ema2)
    assert (step, best) == (1, None) and ema2.num_updates == 1
    assert scheduler2.get_last_lr() == scheduler.get_last_lr()
    assert torch.equal(torch.rand(2, generator=streams2["sampler"]), drawn)
    for (name, a), b in zip(policy.named_parameters(), policy2.parameters()):
        assert torch.equal(a, b), name  # the raw weights, not the EMA
    # a stop right after that step finds its checkpoint instead of writing another
    from stemvla.training import init_distributed

    assert saver.save_on_stop(1, None, None, init_distributed("cpu")) == path


def test_resuming_with_ema_from_a_checkpoint_without_it_is_one_line(tmp_path: Path) -> None:
    cfg = train_config("quick")
    policy, optimizer, scheduler, streams, _ = _parts(cfg)
    saver = BCCheckpointer(
        tmp_path, cfg, policy, optimizer, scheduler, _stats(), streams, None, 1, 10, 1, torch.device("cpu")
    )
    saver.save(2, None, None)
    policy, optimizer, scheduler, streams, ema = _parts(cfg, ema_decay=0.5)
    with pytest.raises(RunError, match="optim.ema_decay=0"):
        restore_training(tmp_path, cfg, policy, optimizer, scheduler, streams, ema)


def test_init_from_loads_weights_but_keeps_this_runs_normalizers(tmp_path: Path) -> None:
    torch.manual_seed(1)
    source = make_stemvla("tiny")
    ckpt = save_checkpoint(tmp_path / "src", source)
    torch.manual_seed(2)
    policy = make_stemvla("tiny")
    scale = policy.action_normalizer.scale.clone()
    init_weights_from(policy, str(ckpt))
    assert all(torch.equal(a, b) for a, b in zip(source.parameters(), policy.parameters()))
    assert torch.equal(policy.action_normalizer.scale, scale)
    with pytest.raises(RunError, match="hidden_size"):
        init_weights_from(make_stemvla("tiny", hidden_size=48), str(ckpt))


def test_best_follows_select_by(tmp_path: Path) -> None:
    for name in ("step_1", "step_2"):
        (tmp_path / "checkpoints" / name).mkdir(parents=True)
    ckpt = tmp_path / "checkpoints"
    by_loss = train_config("quick", select_by="val_loss")
    best = update_best(tmp_path, ckpt / "step_1", 1, None, by_loss, {"loss": 0.5}, None)
    best = update_best(tmp_path, ckpt / "step_2", 2, best, by_loss, {"loss": 0.7}, None)
    assert best["checkpoint"] == "step_1"
    pointer = json.loads((ckpt / "BEST").read_text())
    assert (pointer["checkpoint"], pointer["select_by"]) == ("step_1", "val_loss")
    by_success = train_config("quick", select_by="success")
    best = update_best(tmp_path, ckpt / "step_1", 1, None, by_success, {"loss": 0.1}, {"success_rate": 0.2})
    best = update_best(tmp_path, ckpt / "step_2", 2, best, by_success, {"loss": 0.9}, {"success_rate": 0.4})
    assert best["checkpoint"] == "step_2"
    last = train_config("quick", select_by="last")
    best = update_best(tmp_path, ckpt / "step_2", 2, None, last, {"loss": 0.1}, None)
    assert (
        update_best(tmp_path, ckpt / "step_1", 1, best, last, {"loss": 0.0}, None)["checkpoint"] == "step_2"
    )
