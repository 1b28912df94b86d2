"""Checkpoint writes: a full disk or a crash in the middle of one leaves the previous checkpoint and
the LATEST/BEST pointers valid, and nothing half-written behind."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import pytest
import safetensors.torch
import torch

import stemvla._io
from stemvla import make_stemvla, training
from stemvla.recipes import offline_bc
from stemvla.training import BEST, LATEST, MODEL_FILE, RunError, save_checkpoint, set_pointer

FAST = [
    "quick", "data.source=synthetic", "final_eval=false", "model.camera_size=32", "log.progress=false",
    "data.cache_features=false", "threads=1", "val_every=0",
]  # fmt: skip


def _disk_full_after(nbytes: int):
    """A writer that puts ``nbytes`` of a file on disk, then fails as a full disk does."""

    def write(obj, path, *args, **kwargs):
        Path(path).write_bytes(b"\0" * nbytes)
        raise OSError(errno.ENOSPC, "No space left on device")

    return write


def _run(tmp_path: Path) -> tuple[Path, Path, torch.nn.Module]:
    run = tmp_path / "run"
    torch.manual_seed(0)
    policy = make_stemvla("tiny")
    first = save_checkpoint(run / "checkpoints" / "step_1", policy, trainer_state={"step": 1})
    set_pointer(run, LATEST, first, step=1)
    set_pointer(run, BEST, first, step=1)
    return run, first, policy


def _intact(run: Path, first: Path, policy: torch.nn.Module) -> None:
    assert training.resolve_checkpoint(run, prefer=LATEST) == first
    assert training.resolve_checkpoint(run, prefer=BEST) == first
    loaded = training.load_policy(run)
    for (name, a), b in zip(policy.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    assert not [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("writer", ["save_model", "save_file", "torch.save"])
def test_full_disk_while_writing_a_new_checkpoint_keeps_the_previous_one(tmp_path, monkeypatch, writer):
    run, first, policy = _run(tmp_path)
    if writer == "torch.save":
        monkeypatch.setattr(torch, "save", _disk_full_after(100))
    else:
        monkeypatch.setattr(safetensors.torch, writer, _disk_full_after(100))
    trained = make_stemvla("tiny")
    with pytest.raises(RunError, match="No space left on device.*pointers are unchanged") as exc:
        save_checkpoint(
            run / "checkpoints" / "step_2",
            trained,
            optimizer=torch.optim.AdamW(trained.parameters()),
            extra_tensors={"extra.safetensors": {"w": torch.zeros(2)}},
        )
    assert "\n" not in str(exc.value) and "step_2" in str(exc.value)
    assert not (run / "checkpoints" / "step_2").exists()
    _intact(run, first, policy)


def test_full_disk_while_overwriting_a_checkpoint_keeps_its_old_contents(tmp_path, monkeypatch):
    run, first, policy = _run(tmp_path)
    monkeypatch.setattr(safetensors.torch, "save_model", _disk_full_after(10))
    with pytest.raises(RunError):
        save_checkpoint(first, make_stemvla("tiny"), trainer_state={"step": 1})
    _intact(run, first, policy)


def test_full_disk_while_moving_a_pointer_keeps_the_old_pointer(tmp_path, monkeypatch):
    run, first, policy = _run(tmp_path)
    second = save_checkpoint(run / "checkpoints" / "step_2", make_stemvla("tiny"))

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(stemvla._io.os, "fsync", no_space)
    with pytest.raises(OSError):
        set_pointer(run, LATEST, second)
    monkeypatch.undo()
    assert json.loads((run / "checkpoints" / LATEST).read_text())["checkpoint"] == "step_1"
    assert not list((run / "checkpoints").glob(".LATEST*"))


def test_what_a_killed_writer_left_is_tidied_on_the_next_read(tmp_path):
    """kill -9 inside save_checkpoint: a half-written temp dir, or (overwriting) the old copy moved
    aside before the new one took its name. The next resolve or save puts things right."""
    run, first, policy = _run(tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    ckpts = run / "checkpoints"
    (ckpts / f".tmp-step_2-{dead.pid}").mkdir()
    (ckpts / f".tmp-step_2-{dead.pid}" / MODEL_FILE).write_bytes(b"half")
    first.rename(ckpts / f".old-{first.name}-{dead.pid}")
    _intact(run, first, policy)


def test_a_run_whose_disk_fills_stops_in_one_line_with_its_last_checkpoint_valid(
    tmp_path, monkeypatch, capsys
):
    real, calls = safetensors.torch.save_model, []

    def fills_on_the_second(model, path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 2:
            return _disk_full_after(1000)(model, path)
        return real(model, path, *args, **kwargs)

    monkeypatch.setattr(safetensors.torch, "save_model", fills_on_the_second)
    argv = [*FAST, f"out_dir={tmp_path}", "run_name=r", "optim.max_steps=6", "checkpoint_every=2"]
    with pytest.raises(SystemExit) as exc:
        training.run_cli(offline_bc.main, argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "No space left on device" in err
    run = tmp_path / "r"
    assert [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith("step")] == ["step_0000002"]
    assert json.loads((run / "checkpoints" / LATEST).read_text())["checkpoint"] == "step_0000002"
    training.load_policy(run)
