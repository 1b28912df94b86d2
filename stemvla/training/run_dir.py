"""Run directories: making one, finding the one to resume, the code it ran, and the config a resumed
run continues with (and what the command line changes in it)."""

from __future__ import annotations

import datetime
import json
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from stemvla.training.checkpoint import (
    CONFIG_FILE,
    LATEST,
    read_checkpoint_config,
    read_pointer,
    resolve_checkpoint,
)
from stemvla.training.errors import RunError
from stemvla.training.json_values import json_default

ConfigT = TypeVar("ConfigT")


def make_run_dir(out_dir: str | Path, run_name: str = "", *, prefix: str = "run") -> Path:
    """``<out_dir>/<run_name>`` (default ``<prefix>-<YYYYmmdd-HHMMSS>``), created with ``checkpoints/``."""
    name = run_name or f"{prefix}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    run = Path(out_dir).expanduser() / name
    (run / "checkpoints").mkdir(parents=True, exist_ok=True)
    return run


def latest_run_dir(out_dir: str | Path) -> Path | None:
    """The most recently modified run directory under ``out_dir`` that has a checkpoint."""
    root = Path(out_dir).expanduser()
    runs = [p for p in root.glob("*") if (p / "checkpoints" / LATEST).is_file()] if root.is_dir() else []
    return max(runs, key=lambda p: (p / "checkpoints" / LATEST).stat().st_mtime) if runs else None


def resume_run_name(out_dir: str | Path, run_name: str = "", *, name_key: str = "run_name") -> str:
    """The run ``resume=true`` continues: ``run_name``, else the newest run under ``out_dir`` with a
    checkpoint; a one-line :class:`RunError` (naming ``name_key``) when there is none.

    Example:
        >>> resume_run_name("/nonexistent")
        Traceback (most recent call last):
        ...
        stemvla.training.errors.RunError: resume=true but no run with a checkpoint under /nonexistent; pass run_name=<run>
    """
    name = run_name
    if not name:
        latest = latest_run_dir(out_dir)
        if latest is None:
            raise RunError(f"resume=true but no run with a checkpoint under {out_dir}; pass {name_key}=<run>")
        name = latest.name
    if read_pointer(Path(out_dir).expanduser() / name, LATEST) is None:
        raise RunError(f"resume=true but {Path(out_dir) / name} has no checkpoint (checkpoints/LATEST)")
    return name


def code_version() -> dict[str, Any]:
    """The StemVLA code a run used: the package version and, from a git checkout, the commit and
    whether the work tree had changes (``None`` outside git). Written to every ``summary.json`` so that
    results from different runs can be told apart.

    Example:
        >>> sorted(code_version())
        ['commit', 'dirty', 'version']
    """
    import stemvla

    root = Path(stemvla.__file__).resolve().parent.parent
    commit = dirty = None
    if not (root / ".git").exists():  # an installed copy, not our checkout: do not ask an enclosing repo
        return {"version": stemvla.__version__, "commit": None, "dirty": None}
    try:
        git = ["git", "-C", str(root)]
        head = subprocess.run(
            [*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        )
        commit = head.stdout.strip()
        status = subprocess.run(
            [*git, "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):  # no git, or not a checkout (an installed wheel)
        commit = None
    return {"version": stemvla.__version__, "commit": commit, "dirty": dirty}


def config_differences(saved: dict[str, Any], current: dict[str, Any], prefix: str = "") -> list[str]:
    """``["hidden_size: 128 vs 32", ...]`` for every leaf that differs between two config dicts.

    Example:
        >>> config_differences({"a": 1, "b": {"c": 2}}, {"a": 1, "b": {"c": 3}})
        ['b.c: 2 vs 3']
    """
    out = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key, "<missing>"), current.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{key}.")
        elif _norm(a) != _norm(b):
            out.append(f"{prefix}{key}: {a!r} vs {b!r}")
    return out


def _norm(value: Any) -> Any:
    return json.loads(json.dumps(value, default=json_default))


def resumed_train_config(
    run_dir: Path,
    rebuild: Callable[[dict[str, Any]], ConfigT],
    *,
    preset: str | None,
    recipe: str,
    run_name_key: str = "run_name",
) -> ConfigT | None:
    """The config a resumed run continues with: ``rebuild(saved)``, where ``saved`` is the ``train``
    section of ``run_dir``'s latest checkpoint and ``rebuild`` puts the command line's keys on top
    (LeRobot's ``--resume``). ``None``, with a note, for a checkpoint saved without one (from user
    code). ``preset``, when the command line names one, must be the run's.

    Example (offline_bc's use; tests/recipes run it on real checkpoints)::

        resumed_train_config(run_dir, lambda saved: apply_overrides(TrainConfig.from_dict(saved), overrides),
                             preset=None, recipe="offline_bc")
    """
    ckpt = resolve_checkpoint(run_dir, prefer=LATEST)
    saved = read_checkpoint_config(ckpt).get("train")
    if not isinstance(saved, dict):
        print(f"[{recipe}] resume: {ckpt / CONFIG_FILE} has no train config; using the command line's")
        return None
    if preset is not None and preset != saved.get("preset"):
        raise RunError(
            f"resume: run {run_dir.name!r} was trained with preset {saved.get('preset')!r}, not {preset!r}; "
            f"drop the preset to continue it, or pass another {run_name_key}=<run> to start a new run"
        )
    try:
        return rebuild(saved)
    except (KeyError, ValueError) as exc:  # ConfigError / RunError are ValueErrors
        detail = " ".join(str(exc).strip("'\"").split())
        raise RunError(f"resume: {ckpt / CONFIG_FILE}: {detail}") from exc


def report_config_changes(
    recipe: str, checkpoint: Path, saved_train: Any, current: dict[str, Any], ignore: tuple[str, ...]
) -> list[str]:
    """Print (and return) the settings a resumed run changes against its checkpoint's ``train``
    config, leaving out the keys in ``ignore`` (where the run lives, threads, device).

    Example:
        >>> report_config_changes("r", Path("step_4"), {"lr": 1, "seed": 0}, {"lr": 2, "seed": 1}, ("seed",))
        [r] resume: changed since step_4 (saved vs now): lr: 1 vs 2
        ['lr: 1 vs 2']
    """
    if not isinstance(saved_train, dict):
        return []
    changed = [d for d in config_differences(saved_train, current) if d.split(":")[0] not in ignore]
    if changed:
        print(f"[{recipe}] resume: changed since {checkpoint.name} (saved vs now): {'; '.join(changed)}")
    return changed
