"""BC demonstrations: the demo cache's directory names, the sources, the split and the buffers."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stemvla.configs.train import ConfigError, train_config
from stemvla.training import RunError, init_distributed
from stemvla.training.bc_data import (
    check_generated,
    count_steps,
    demo_dir,
    make_bc_buffers,
    prepare_data,
    resolve_source,
    short_demo_files,
    synthetic_source,
)
from stemvla.training.bc_step import build_policy


def test_demo_dir_names_suite_count_size_and_rendering() -> None:
    default = train_config("default")
    assert demo_dir(default, 128).name == "libero_object-n50-128px-lowpoly-noise0.2"
    drop = train_config("default", **{"data.drop_height": "0.02"})
    assert demo_dir(drop, 128).name == "libero_object-n50-128px-lowpoly-noise0.2-drop0.02"
    assert demo_dir(train_config("goal-suite"), 128).name == "libero_goal-n50-128px-lowpoly-noise0.2"


def test_a_demo_file_with_fewer_demos_than_asked_is_short(tmp_path: Path) -> None:
    # a cache directory copied from a smaller count must be extended, not trained on as it is
    from stemvla.data.hdf5_writer import DemoData, FileAttrs, write_libero_hdf5

    two, one = tmp_path / "two_demo.hdf5", tmp_path / "one_demo.hdf5"
    write_libero_hdf5(two, [DemoData.dummy(3), DemoData.dummy(4)], FileAttrs.dummy())
    write_libero_hdf5(one, [DemoData.dummy(3)], FileAttrs.dummy())
    missing = tmp_path / "missing_demo.hdf5"
    assert short_demo_files([two, one, missing], 2) == [one, missing]
    assert short_demo_files([two, one], 1) == []


def test_a_task_the_expert_filled_only_in_part_is_trained_on_and_named(tmp_path: Path, capsys) -> None:
    # the generator ran out of attempts on one task (LIBERO-Goal task 3 under DART noise): the run
    # goes on with what it got; a task with no demo, or a failed generator, stops it
    from stemvla.data.hdf5_writer import DemoData, FileAttrs, write_libero_hdf5

    full, part = tmp_path / "full_demo.hdf5", tmp_path / "part_demo.hdf5"
    write_libero_hdf5(full, [DemoData.dummy(3), DemoData.dummy(4)], FileAttrs.dummy())
    write_libero_hdf5(part, [DemoData.dummy(3)], FileAttrs.dummy())
    assert check_generated([full, part], 2, 0) == [full, part]
    assert "part_demo.hdf5: 1 of 2 demos (the expert's attempts ran out)" in capsys.readouterr().out
    with pytest.raises(RunError, match=r"wrote no demos for \[.*missing_demo.hdf5'\]"):
        check_generated([full, tmp_path / "missing_demo.hdf5"], 2, 0)
    with pytest.raises(RunError, match=r"demo generation failed \(exit 1\)"):
        check_generated([full, part], 2, 1)


def test_synthetic_source_is_seeded() -> None:
    cfg = train_config("quick")
    a, b = (
        synthetic_source(cfg, 8, num_episodes=2, length=3),
        synthetic_source(cfg, 8, num_episodes=2, length=3),
    )
    assert a.num_episodes == 2 and torch.equal(a.frames["action"], b.frames["action"])


def test_a_missing_source_is_one_line(tmp_path: Path) -> None:
    cfg = train_config("quick", **{"data.source": str(tmp_path / "missing")})
    with pytest.raises(RunError, match="does not exist") as exc:
        resolve_source(cfg, None, 32)
    assert "\n" not in str(exc.value)
    cfg = train_config("quick", **{"data.source": f"lerobot:{tmp_path / 'missing'}"})
    with pytest.raises(RunError, match="LeRobot v3 dataset directory"):
        resolve_source(cfg, None, 32)


def test_prepare_data_splits_sets_normalizers_and_builds_seeded_buffers() -> None:
    overrides = {"data.val_fraction": "0.25", "data.image_shift": "2", "data.cache_features": "false"}
    cfg = train_config("quick", **{"model.camera_size": "32", **overrides})
    info = init_distributed("cpu")
    policy = build_policy(cfg)
    identity = policy.action_normalizer.scale.clone()
    data = prepare_data(cfg, policy, synthetic_source(cfg, 32), info)
    assert data.features is None and data.num_train_frames > 0
    assert data.provenance()["train_episodes"] < data.provenance()["episodes"]
    assert not torch.equal(policy.action_normalizer.scale, identity)  # from the training episodes
    first, second = make_bc_buffers(cfg, data, policy, info), make_bc_buffers(cfg, data, policy, info)
    assert set(first.streams) == {"sampler", "augment", "val_sampler"} and first.val is not None
    assert torch.equal(first.train.sample()["action"], second.train.sample()["action"])


def test_count_steps_takes_max_steps_else_epochs() -> None:
    assert count_steps(train_config("quick", **{"optim.max_steps": "7"}), 100, world_size=2)[1] == 7
    epochs = train_config("quick", **{"optim.max_steps": "0", "optim.epochs": "1", "optim.batch_size": "4"})
    assert count_steps(epochs, 10, world_size=2) == (2, 2)
    with pytest.raises(ConfigError, match="nothing to train"):
        count_steps(train_config("quick", **{"optim.max_steps": "0", "optim.epochs": "0"}), 10, 1)
