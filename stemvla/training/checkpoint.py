"""Training checkpoints: writing one atomically, finding it from a run directory, its pointers, its
config and the optimizer / trainer state a resumed run reads back.

Checkpoint format 2 (one directory, written atomically: temp directory + ``os.replace``): a
:meth:`~stemvla.policy.StemVLAPolicy.save_pretrained` directory plus the training files, so
``StemVLAPolicy.from_pretrained(checkpoint)`` and ``push_to_hub`` work on it as it is.

- ``config.json``, ``model.safetensors`` (+ ``text_encoder/``, ``image_encoder/`` for pretrained
  parts, ``README.md``): the policy artifact (:mod:`stemvla.policy.pretrained`); the weights
  include the normalizer buffers and, with ``optim.ema_decay > 0``, are the EMA weights, which
  evaluation and ``init_from`` use,
- ``train_config.json``: ``{"format": 2, "train": TrainConfig.to_dict()}``,
- ``train_weights.safetensors`` (EMA runs only): the optimizer's own trainable weights, for ``resume``,
- ``stats.json``: the dataset statistics (:class:`~stemvla.data.stats.DatasetStats`),
- ``optimizer.pt``: optimizer + scheduler state (``torch.save``; read with ``weights_only=True``),
- ``trainer_state.json``: step, epoch, metrics,
- ``rng_state.pt`` (training runs): every random stream of the loop
  (:func:`~stemvla.training.rng.capture_rng`; ``torch.save``, read with ``weights_only=True``), so a
  resumed run continues bitwise where the checkpoint was taken.

Format 1 checkpoints (``config.json`` = ``{"format": 1, "model": ..., "train": ...}``) still load.

A run directory holds ``checkpoints/step_<n>/`` plus two pointer files, ``checkpoints/LATEST`` and
``checkpoints/BEST``, each naming one checkpoint directory.

Example:
    >>> import tempfile
    >>> from stemvla import make_stemvla
    >>> from stemvla.training import load_policy
    >>> policy = make_stemvla("tiny")
    >>> ckpt = save_checkpoint(tempfile.mkdtemp() + "/step_0", policy, trainer_state={"step": 0})
    >>> type(load_policy(ckpt)).__name__
    'StemVLAPolicy'
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stemvla._io import atomic_write_text
from stemvla.training.errors import RunError
from stemvla.training.json_values import config_as_dict, json_default
from stemvla.training.runtime import unwrap

FORMAT_VERSION = 2
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
TRAIN_CONFIG_FILE = "train_config.json"
STATS_FILE = "stats.json"
OPTIMIZER_FILE = "optimizer.pt"
TRAINER_FILE = "trainer_state.json"
TRAIN_WEIGHTS_FILE = "train_weights.safetensors"
RNG_FILE = "rng_state.pt"
LATEST, BEST = "LATEST", "BEST"


def save_checkpoint(
    path: str | Path,
    policy: nn.Module,
    *,
    train_config: Any = None,
    stats: Any = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    trainer_state: dict[str, Any] | None = None,
    extra_tensors: dict[str, dict[str, torch.Tensor]] | None = None,
    extra_files: dict[str, Callable[[Path], None]] | None = None,
) -> Path:
    """Write a checkpoint directory atomically (see the module docstring); returns its path.

    ``extra_tensors`` maps file names to tensors saved next to the model (e.g. the raw training weights
    when ``model.safetensors`` holds their EMA); ``extra_files`` maps file names to writers called with
    the file's path inside the temp directory (so they land with the rest, or not at all).

    A failed write (a full disk: ``OSError``) removes the temp directory and raises a one-line
    :class:`RunError`; ``path`` as it was, and the pointers, are untouched."""
    from safetensors.torch import save_file

    path = Path(path)
    policy = unwrap(policy)
    path.parent.mkdir(parents=True, exist_ok=True)
    tidy_checkpoint_dir(path.parent)
    tmp = path.parent / f".tmp-{path.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        policy.save_pretrained(tmp)
        train = {"format": FORMAT_VERSION, "train": config_as_dict(train_config)}
        (tmp / TRAIN_CONFIG_FILE).write_text(json.dumps(train, indent=1, default=json_default))
        if stats is not None:
            stats.save(tmp / STATS_FILE)
        if optimizer is not None:
            torch.save(
                {
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict() if scheduler is not None else None,
                },
                tmp / OPTIMIZER_FILE,
            )
        (tmp / TRAINER_FILE).write_text(json.dumps(trainer_state or {}, indent=1, default=json_default))
        for name, tensors in (extra_tensors or {}).items():
            save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp / name))
        for name, write in (extra_files or {}).items():
            write(tmp / name)
        for f in tmp.rglob("*"):
            if f.is_file():
                with open(f, "rb") as handle:
                    os.fsync(handle.fileno())
        if path.exists():
            # a directory cannot be renamed over a full one: the old copy steps aside first, and a
            # crash between the two renames is undone by tidy_checkpoint_dir on the next read or write
            old = path.parent / f".old-{path.name}-{os.getpid()}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise RunError(
                f"{path}: checkpoint not written ({exc.strerror or exc}); the previous checkpoints "
                f"and the {LATEST}/{BEST} pointers are unchanged"
            ) from exc
        raise
    return path


def tidy_checkpoint_dir(parent: Path) -> None:
    """Undo what a killed :func:`save_checkpoint` left in ``parent``: a checkpoint that had stepped
    aside (``.old-<name>-<pid>``) without its replacement goes back, and temp directories of
    processes that no longer run are removed.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); (d / ".tmp-step_1-999999999").mkdir()
        >>> tidy_checkpoint_dir(d); list(d.iterdir())
        []
    """
    for entry in Path(parent).glob(".*-*-*"):
        kind, _, rest = entry.name[1:].partition("-")
        name, _, pid = rest.rpartition("-")
        if kind not in ("tmp", "old") or not pid.isdigit() or _alive(int(pid)):
            continue
        try:
            if kind == "old" and not (entry.parent / name).exists():
                os.replace(entry, entry.parent / name)
            else:
                shutil.rmtree(entry, ignore_errors=True)
        except OSError:  # a read-only run directory: leave it, the pointers do not name these
            pass


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # this process is not writing while it tidies
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def set_pointer(run_dir: Path, which: str, checkpoint: Path, **info: Any) -> None:
    """Point ``checkpoints/LATEST`` or ``checkpoints/BEST`` at ``checkpoint`` (atomic)."""
    payload = {"checkpoint": checkpoint.name, **info}
    atomic_write_text(run_dir / "checkpoints" / which, json.dumps(payload, default=json_default))


def read_pointer(run_dir: Path, which: str) -> dict[str, Any] | None:
    path = Path(run_dir) / "checkpoints" / which
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def resolve_checkpoint(path: str | Path, *, prefer: str = BEST) -> Path:
    """A checkpoint directory from a checkpoint path or a run directory (``BEST``, then ``LATEST``).

    Example:
        >>> resolve_checkpoint("/nonexistent")
        Traceback (most recent call last):
        ...
        stemvla.training.errors.RunError: checkpoint not found: /nonexistent (give a run directory or a checkpoint directory with model.safetensors)
    """
    p = Path(path).expanduser()
    if (p / MODEL_FILE).is_file():
        return p
    if (p / "checkpoints").is_dir():
        tidy_checkpoint_dir(p / "checkpoints")
    for which in (prefer, LATEST) if prefer != LATEST else (LATEST,):
        pointer = read_pointer(p, which)
        if pointer is not None and (p / "checkpoints" / pointer["checkpoint"] / MODEL_FILE).is_file():
            return p / "checkpoints" / pointer["checkpoint"]
    raise RunError(
        f"checkpoint not found: {p} (give a run directory or a checkpoint directory with {MODEL_FILE})"
    )


def read_checkpoint_config(path: str | Path) -> dict[str, Any]:
    """``{"format", "model", "train"}`` of a checkpoint of either format (``train`` is ``None`` for a
    bare :meth:`~stemvla.policy.StemVLAPolicy.save_pretrained` directory)."""
    path = resolve_checkpoint(path)
    try:
        config = json.loads((path / CONFIG_FILE).read_text())
        if "format" in config and "model" in config:  # format 1: model and train config in one file
            return config
        train_file = path / TRAIN_CONFIG_FILE
        train = json.loads(train_file.read_text()) if train_file.is_file() else {}
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"{path}: cannot read the checkpoint config: {exc}") from exc
    return {"format": train.get("format", FORMAT_VERSION), "model": config, "train": train.get("train")}


def trained_device(checkpoint: str | Path) -> str | None:
    """The device a checkpoint was trained on: ``trainer_state.json``'s ``device`` (written by
    offline_bc), else its train config's ``device`` setting, else ``None``."""
    ckpt = resolve_checkpoint(checkpoint)
    try:
        recorded = json.loads((ckpt / TRAINER_FILE).read_text()).get("device")
    except (OSError, ValueError, AttributeError):
        recorded = None
    if recorded:
        return str(recorded)
    train = read_checkpoint_config(ckpt).get("train") or {}
    return str(train["device"]) if train.get("device") else None


def load_state_file(path: Path) -> Any:
    """``torch.load(path, weights_only=True)`` of a checkpoint's ``.pt`` file; a truncated or foreign
    file is a one-line :class:`RunError` naming it."""
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError ... for a bad file
        detail = " ".join(str(exc).split())[:160]
        raise RunError(
            f"{path}: cannot read this checkpoint file (truncated or not ours?): {detail}"
        ) from exc


def load_training_state(
    ckpt: Path, optimizer: torch.optim.Optimizer | None, scheduler: Any = None
) -> dict[str, Any]:
    """Load ``optimizer.pt`` (``weights_only=True``) into ``optimizer``/``scheduler``; return ``trainer_state``."""
    if optimizer is not None and (ckpt / OPTIMIZER_FILE).is_file():
        state = load_state_file(ckpt / OPTIMIZER_FILE)
        optimizer.load_state_dict(state["optimizer"])
        if scheduler is not None and state.get("scheduler") is not None:
            scheduler.load_state_dict(state["scheduler"])
    path = ckpt / TRAINER_FILE
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"{path}: cannot read the trainer state: {exc}") from exc


def prune_checkpoints(run_dir: Path, keep: int = 2) -> None:
    """Delete ``step_*`` checkpoints except the newest ``keep`` and the ones LATEST / BEST name."""
    ckpts = sorted((run_dir / "checkpoints").glob("step_*"))
    protected = {p["checkpoint"] for p in (read_pointer(run_dir, LATEST), read_pointer(run_dir, BEST)) if p}
    for old in ckpts[:-keep] if keep > 0 else ckpts:
        if old.name not in protected:
            shutil.rmtree(old, ignore_errors=True)
