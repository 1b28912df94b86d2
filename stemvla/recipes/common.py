"""What every recipe shares: CLI error handling, devices and seeds, run directories, checkpoints,
loggers, plots and distributed set-up.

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
- ``rng_state.pt`` (training runs): every random stream of the loop (:func:`capture_rng`; ``torch.save``,
  read with ``weights_only=True``), so a resumed run continues bitwise where the checkpoint was taken.

Format 1 checkpoints (``config.json`` = ``{"format": 1, "model": ..., "train": ...}``) still load.

A run directory holds ``checkpoints/step_<n>/`` plus two pointer files, ``checkpoints/LATEST`` and
``checkpoints/BEST``, each naming one checkpoint directory.

Example:
    >>> import tempfile
    >>> from stemvla import make_stemvla
    >>> policy = make_stemvla("tiny")
    >>> ckpt = save_checkpoint(tempfile.mkdtemp() + "/step_0", policy, trainer_state={"step": 0})
    >>> type(load_policy(ckpt)).__name__
    'StemVLAPolicy'
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from stemvla._checks import StemVLAInputError
from stemvla._io import atomic_write_text  # noqa: F401  (re-exported for the recipes)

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
ConfigT = TypeVar("ConfigT")


class RecipeError(StemVLAInputError):
    """A user-facing recipe error; the CLI prints its one-line message and exits with status 2."""


# ------------------------------------------------------------------------------------------------ CLI
def run_cli(main: Callable[[list[str]], Any], argv: list[str] | None = None) -> None:
    """Run ``main(argv)``; user errors (bad config, data, checkpoint) end with one ``error:`` line
    and exit status 2; a run stopped by a signal (:class:`StopRequested`) with its resume line and
    ``128 + signal number`` (130 for SIGINT / Ctrl-C, 143 for SIGTERM).

    Example:
        >>> # if __name__ == "__main__": run_cli(main)
    """
    argv = sys.argv[1:] if argv is None else argv
    try:
        code = main(argv)
    except (StemVLAInputError, FileNotFoundError) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"error: {text}", file=sys.stderr)
        raise SystemExit(2) from None
    except StopRequested as exc:
        print(str(exc), file=sys.stderr, flush=True)
        raise SystemExit(exc.exit_code) from None
    except KeyboardInterrupt:
        print("interrupted (the last checkpoint is the one checkpoints/LATEST names)", file=sys.stderr)
        raise SystemExit(130) from None
    raise SystemExit(int(code or 0))


class StopRequested(Exception):
    """A run stopped on SIGINT / SIGTERM at a step boundary, after writing a checkpoint of that step.

    The message is the one line a user needs (where the checkpoint is, how to resume);
    :attr:`exit_code` is ``128 + signal number``, the shell's convention (130 SIGINT, 143 SIGTERM).
    """

    def __init__(self, message: str, signal_name: str) -> None:
        super().__init__(message)
        self.signal_name = signal_name
        self.exit_code = 128 + int(getattr(signal, signal_name, signal.SIGINT))


@contextmanager
def stop_on_signal(recipe: str) -> Iterator[Any]:
    """torchrl's :class:`~torchrl.checkpoint.StopOnSignal` for a recipe's loop: the first SIGINT or
    SIGTERM sets ``.requested``, which the loop reads between two steps (never inside one, so the
    optimizer, the scheduler and the step counter cannot disagree); a second one raises
    ``KeyboardInterrupt`` at once.

    Example:
        >>> with stop_on_signal("demo") as stop:
        ...     stop.requested
        False
    """
    from torchrl.checkpoint import StopOnSignal

    def note(name: str) -> None:  # inside the signal handler: os.write, not print (not reentrant)
        text = f"\n[{recipe}] {name}: stopping after this step (send it again to stop at once)\n"
        try:
            os.write(2, text.encode())
        except OSError:
            pass

    with StopOnSignal(on_request=note) as stop:
        yield stop


def stop_requested_anywhere(stop: Any, info: DistInfo | None = None) -> bool:
    """``stop.requested`` on any rank (an all-reduce under torchrun, so every rank stops at the same
    step: torchrun forwards a signal to each rank, and they need not see it at the same step)."""
    if info is None or not info.distributed:
        return stop.requested
    flag = torch.tensor([float(stop.requested)], device=info.device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())


# ------------------------------------------------------------------------------------------------ device, seeds
def resolve_device(name: str = "auto") -> torch.device:
    """``"auto"`` -> ``cuda:<LOCAL_RANK>`` when a GPU exists, else ``cpu``.

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cpu")
    return torch.device(name)


def resolve_eval_device(name: str, trained_on: str | None = None) -> torch.device:
    """The evaluation device: ``"auto"`` -> ``trained_on`` (the device the policy was trained on) when
    this machine has it, else the CPU; an explicit ``cpu`` / ``cuda`` / ``cuda:1`` as given.

    A ``cuda:k`` this machine lacks (a run trained on another GPU) falls back to ``cuda:0``; a
    ``trained_on`` of ``"auto"`` (a checkpoint that recorded only the setting) resolves as training
    would here.

    Example:
        >>> resolve_eval_device("cpu", "cuda:0"), resolve_eval_device("auto", None)
        (device(type='cpu'), device(type='cpu'))
    """
    try:
        if name != "auto":
            return torch.device(name)
        if trained_on is None:
            return torch.device("cpu")
        if trained_on == "auto":
            return resolve_device("auto")
        dev = torch.device(trained_on)
    except RuntimeError as exc:  # torch.device's own message is several lines long
        bad = trained_on if name == "auto" else name
        raise RecipeError(
            f"eval.device={name!r}: expected 'auto', 'cpu', 'cuda' or 'cuda:<index>', cannot read {bad!r}"
        ) from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        index = dev.index if dev.index is not None else 0
        return torch.device("cuda", index if index < torch.cuda.device_count() else 0)
    return dev if dev.type == "cpu" else torch.device("cpu")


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


def autocast(device: torch.device, enabled: bool) -> Any:
    """bf16 autocast on CPU (AMX) or GPU when ``enabled``, else a no-op context."""
    if not enabled:
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def configure_threads(threads: int = 0, *, world_size: int = 1) -> int:
    """Set torch's intra-op threads; ``0`` = auto: the cores free right now, shared by the processes.

    OpenMP threads spin-wait for each other, so on shared cores one thread per process trains several
    times faster than two (measured here: 2.6 vs 0.3 samples/s), while on an idle machine two threads
    train 1.4x faster than one. "Free" is measured over a short window (:func:`busy_cores`), not the
    1-minute load average, which still counts the demo generation that just finished.

    Example:
        >>> configure_threads(1)
        1
    """
    if threads <= 0:
        cores = os.cpu_count() or 1
        free = max(1.0, cores - busy_cores())
        threads = max(1, int(free + 0.5) // max(world_size, 1))
    torch.set_num_threads(threads)
    return threads


def busy_cores(window_s: float = 0.5) -> float:
    """Cores busy with other work, from two ``/proc/stat`` reads ``window_s`` apart (load average
    where ``/proc/stat`` is missing).

    Example:
        >>> 0.0 <= busy_cores(0.05) <= (os.cpu_count() or 1)
        True
    """

    def read() -> tuple[int, int] | None:
        try:
            with open("/proc/stat") as f:
                fields = [int(x) for x in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
        return sum(fields), idle

    cores = os.cpu_count() or 1
    first = read()
    if first is None:
        return min(float(cores), os.getloadavg()[0])
    time.sleep(window_s)
    second = read()
    total, idle = second[0] - first[0], second[1] - first[1]
    if total <= 0:
        return 0.0
    return cores * (total - idle) / total


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """JSON-serialisable Python / NumPy / torch RNG states (see :func:`set_rng_state`)."""
    np_state = np.random.get_state()
    return {
        "python": base64.b64encode(json.dumps(random.getstate()).encode()).decode(),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "torch": _b64(torch.get_rng_state()),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    py = json.loads(base64.b64decode(state["python"]))
    random.setstate((py[0], tuple(py[1]), py[2]))
    np_state = state["numpy"]
    np.random.set_state((np_state[0], np.asarray(np_state[1], dtype=np.uint32), *np_state[2:]))
    torch.set_rng_state(_unb64(state["torch"]))


def _b64(t: torch.Tensor) -> str:
    return base64.b64encode(t.numpy().tobytes()).decode()


def _unb64(text: str) -> torch.Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(text)), dtype=torch.uint8).clone()


def capture_rng(streams: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every random stream a training loop draws from, for ``RNG_FILE`` (``torch.save``, read back
    weights-only): torchrl's :class:`~torchrl.checkpoint.GlobalRNGState` (Python, NumPy, torch CPU
    and each initialised CUDA/XPU/MPS generator) plus ``streams``, named private generators
    (``torch.Generator``) or objects with ``state_dict()`` (a sampler's order within its epoch).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> state = capture_rng({"sampler": g}); a = torch.rand(2, generator=g)
        >>> _ = restore_rng(state, {"sampler": g}); torch.equal(a, torch.rand(2, generator=g))
        True
    """
    from torchrl.checkpoint import GlobalRNGState

    out = {}
    for name, stream in (streams or {}).items():
        out[name] = stream.get_state() if isinstance(stream, torch.Generator) else stream.state_dict()
    return {"global": GlobalRNGState().state_dict(), "streams": out}


def restore_rng(state: dict[str, Any], streams: dict[str, Any] | None = None) -> list[str]:
    """Put back what :func:`capture_rng` saved; returns the names in ``streams`` the state lacks (a
    checkpoint written before they were saved: those streams start from their seeds)."""
    from torchrl.checkpoint import GlobalRNGState

    saved = dict(state["global"])
    for key in ("torch_cuda", "torch_xpu", "torch_mps"):
        device = key.removeprefix("torch_")
        backend = getattr(torch, device, None)
        if key in saved and not (backend is not None and backend.is_available()):
            print(
                f"resume: the checkpoint has {device} RNG states but this machine has no {device}; not restored"
            )
            saved.pop(key)
    GlobalRNGState().load_state_dict(saved)
    missing = []
    for name, stream in (streams or {}).items():
        if name not in state["streams"]:
            missing.append(name)
        elif isinstance(stream, torch.Generator):
            stream.set_state(state["streams"][name])
        else:
            stream.load_state_dict(state["streams"][name])
    return missing


def generator_state(gen: torch.Generator) -> str:
    return _b64(gen.get_state())


def set_generator_state(gen: torch.Generator, text: str) -> None:
    gen.set_state(_unb64(text))


# ------------------------------------------------------------------------------------------------ run dirs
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
    checkpoint; a one-line :class:`RecipeError` (naming ``name_key``) when there is none.

    Example:
        >>> resume_run_name("/nonexistent")
        Traceback (most recent call last):
        ...
        stemvla.recipes.common.RecipeError: resume=true but no run with a checkpoint under /nonexistent; pass run_name=<run>
    """
    name = run_name
    if not name:
        latest = latest_run_dir(out_dir)
        if latest is None:
            raise RecipeError(
                f"resume=true but no run with a checkpoint under {out_dir}; pass {name_key}=<run>"
            )
        name = latest.name
    if read_pointer(Path(out_dir).expanduser() / name, LATEST) is None:
        raise RecipeError(f"resume=true but {Path(out_dir) / name} has no checkpoint (checkpoints/LATEST)")
    return name


# ------------------------------------------------------------------------------------------------ checkpoints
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


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a DDP / compiled wrapper."""
    while (
        hasattr(module, "module") and isinstance(module.module, nn.Module) and not hasattr(module, "config")
    ):
        module = module.module
    return getattr(module, "_orig_mod", module)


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
    :class:`RecipeError`; ``path`` as it was, and the pointers, are untouched."""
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
        train = {"format": FORMAT_VERSION, "train": _to_dict(train_config)}
        (tmp / TRAIN_CONFIG_FILE).write_text(json.dumps(train, indent=1, default=_json_default))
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
        (tmp / TRAINER_FILE).write_text(json.dumps(trainer_state or {}, indent=1, default=_json_default))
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
            raise RecipeError(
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


def _to_dict(cfg: Any) -> Any:
    if cfg is None:
        return None
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return cfg


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def set_pointer(run_dir: Path, which: str, checkpoint: Path, **info: Any) -> None:
    """Point ``checkpoints/LATEST`` or ``checkpoints/BEST`` at ``checkpoint`` (atomic)."""
    payload = {"checkpoint": checkpoint.name, **info}
    atomic_write_text(run_dir / "checkpoints" / which, json.dumps(payload, default=_json_default))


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
        stemvla.recipes.common.RecipeError: checkpoint not found: /nonexistent (give a run directory or a checkpoint directory with model.safetensors)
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
    raise RecipeError(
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
        raise RecipeError(f"{path}: cannot read the checkpoint config: {exc}") from exc
    return {"format": train.get("format", FORMAT_VERSION), "model": config, "train": train.get("train")}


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
    return json.loads(json.dumps(value, default=_json_default))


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
        raise RecipeError(
            f"resume: run {run_dir.name!r} was trained with preset {saved.get('preset')!r}, not {preset!r}; "
            f"drop the preset to continue it, or pass another {run_name_key}=<run> to start a new run"
        )
    try:
        return rebuild(saved)
    except (KeyError, ValueError) as exc:  # ConfigError / RecipeError are ValueErrors
        detail = " ".join(str(exc).strip("'\"").split())
        raise RecipeError(f"resume: {ckpt / CONFIG_FILE}: {detail}") from exc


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


def check_compatible(checkpoint: Path, saved_model: dict[str, Any], current_model: dict[str, Any]) -> None:
    """Raise a one-line :class:`RecipeError` when a checkpoint's architecture differs from this run's."""
    diffs = [d for d in config_differences(saved_model, current_model) if not d.startswith("preset:")]
    if not diffs:
        return
    shown = "; ".join(diffs[:4]) + (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else "")
    raise RecipeError(
        f"checkpoint {checkpoint} was trained with model preset {saved_model.get('preset')!r} but this run "
        f"builds {current_model.get('preset')!r}; they differ in {shown} (checkpoint vs this run); "
        f"set model={saved_model.get('preset')} or use a matching checkpoint"
    )


def load_policy(
    path: str | Path, *, device: torch.device | str = "cpu", expect_model: dict[str, Any] | None = None
) -> nn.Module:
    """Rebuild a :class:`~stemvla.policy.StemVLAPolicy` from ``config.json`` and load it strictly.

    ``path`` is a checkpoint or run directory. With ``expect_model`` (a model config dict), a
    checkpoint of another architecture raises a one-line :class:`RecipeError`. A format-2 checkpoint
    loads through :meth:`~stemvla.policy.StemVLAPolicy.from_pretrained` (no pretrained weights are
    fetched); a format-1 one is built from its config, pretrained parts included, then overwritten.
    """
    from stemvla.policy import StemVLAConfig, StemVLAPolicy, build_stemvla

    ckpt = resolve_checkpoint(path)
    config = read_checkpoint_config(ckpt)
    if expect_model is not None:
        check_compatible(ckpt, config["model"], expect_model)
    try:
        model_cfg = StemVLAConfig.from_dict(config["model"])
    except (KeyError, TypeError) as exc:
        raise RecipeError(f"{ckpt / CONFIG_FILE}: not a StemVLA model config: {exc}") from exc
    if config.get("format", 1) >= 2:
        _checked_stats(ckpt, model_cfg)  # the normalizers load from the weights; the stats must agree
        with weights_file_errors(ckpt / MODEL_FILE):
            return StemVLAPolicy.from_pretrained(ckpt, config=model_cfg, device=device)
    policy = build_stemvla(model_cfg)
    _ensure_normalizers(policy, ckpt)
    load_weights(policy, ckpt / MODEL_FILE)
    return policy.to(device)


def load_weights(module: nn.Module, path: Path, **kwargs: Any) -> None:
    r"""``safetensors.torch.load_model(module, path, strict=True)`` with one-line :class:`RecipeError`\ s
    for a file that is not (a whole) safetensors file or whose tensors do not fit ``module``."""
    from safetensors.torch import load_model

    with weights_file_errors(path):
        load_model(module, str(path), strict=True, **kwargs)


@contextmanager
def weights_file_errors(path: Path) -> Iterator[None]:
    """Turn safetensors' and torch's errors on loading ``path`` into one-line recipe errors."""
    from safetensors import SafetensorError

    try:
        yield
    except SafetensorError as exc:
        raise RecipeError(
            f"{path}: not a complete safetensors file (truncated or another format?): {exc}"
        ) from exc
    except RuntimeError as exc:  # torch: "Error(s) in loading state_dict for X:\n\tsize mismatch for ..."
        lines = [line.strip() for line in str(exc).strip().splitlines()]
        raise RecipeError(f"{path}: does not match its config.json: {' '.join(lines[:2])}") from exc


def load_state_file(path: Path) -> Any:
    """``torch.load(path, weights_only=True)`` of a checkpoint's ``.pt`` file; a truncated or foreign
    file is a one-line :class:`RecipeError` naming it."""
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError ... for a bad file
        detail = " ".join(str(exc).split())[:160]
        raise RecipeError(
            f"{path}: cannot read this checkpoint file (truncated or not ours?): {detail}"
        ) from exc


def _checked_stats(ckpt: Path, config: Any) -> Any:
    """The checkpoint's ``stats.json`` (``None`` when absent), refused in one line when its action or
    state dims are not the model's (statistics of other data)."""
    from stemvla.data.stats import DatasetStats

    if not (ckpt / STATS_FILE).is_file():
        return None
    stats = DatasetStats.load(ckpt / STATS_FILE)
    for name, found, want in (
        ("action", stats.action.mean.numel(), config.action_dim),
        ("state", stats.state.mean.numel(), config.state_dim),
    ):
        if found != want:
            raise RecipeError(
                f"{ckpt / STATS_FILE}: {name} statistics have {found} dims but the model of "
                f"{CONFIG_FILE} has {name}_dim={want} (stats of other data?)"
            )
    return stats


def _ensure_normalizers(policy: nn.Module, ckpt: Path) -> None:
    """Give the policy normalizers of the right modes before the buffers are loaded."""
    stats = _checked_stats(ckpt, policy.config)
    if stats is not None:
        train = read_checkpoint_config(ckpt).get("train") or {}
        mode = (train.get("data") or {}).get("action_norm", "min_max")
        policy.set_normalizers(*make_normalizers(stats, action_mode=mode))


def make_normalizers(stats: Any, *, action_mode: str = "min_max", state_mode: str = "mean_std") -> tuple:
    """Action and state :class:`~stemvla.normalize.Normalizer` from dataset statistics."""
    from stemvla.normalize import Normalizer

    return Normalizer(stats.action, mode=action_mode), Normalizer(stats.state, mode=state_mode)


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
        raise RecipeError(f"{path}: cannot read the trainer state: {exc}") from exc


def prune_checkpoints(run_dir: Path, keep: int = 2) -> None:
    """Delete ``step_*`` checkpoints except the newest ``keep`` and the ones LATEST / BEST name."""
    ckpts = sorted((run_dir / "checkpoints").glob("step_*"))
    protected = {p["checkpoint"] for p in (read_pointer(run_dir, LATEST), read_pointer(run_dir, BEST)) if p}
    for old in ckpts[:-keep] if keep > 0 else ckpts:
        if old.name not in protected:
            shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------------------------------ logging
WANDB_MODES = ("auto", "online", "offline", "disabled")
WANDB_RUN_ID_FILE = "wandb_run_id"  # in the run dir: a resumed run logs to the same W&B run


def make_logger(log_cfg: Any, run_dir: Path, exp_name: str = "logs", *, config: Any = None) -> Any:
    """torchrl ``CSVLogger`` (``<run>/logs/scalars/*.csv``), or that plus torchrl's ``WandbLogger``.

    W&B: ``log_cfg.wandb_mode`` is ``online``, ``offline``, ``disabled`` (the CSV logger only, W&B is
    not imported) or ``auto`` (``$WANDB_MODE`` when set, else online when logged in, else offline).
    The run id is kept in ``<run>/wandb_run_id``, so a resumed run continues the same W&B run
    (``resume="allow"``, torchrl's default); ``config`` (the run's full config) is logged as its
    hyperparameters.

    Example:
        >>> import tempfile
        >>> from stemvla.configs.train import LogConfig
        >>> type(make_logger(LogConfig(), Path(tempfile.mkdtemp()))).__name__
        'CSVLogger'
        >>> type(make_logger(LogConfig(backend="wandb", wandb_mode="disabled"), Path(tempfile.mkdtemp()))).__name__
        'CSVLogger'
    """
    from torchrl.record.loggers import get_logger

    backend = log_cfg.backend
    if backend not in ("csv", "wandb"):
        raise RecipeError(f"log.backend must be 'csv' or 'wandb', got {backend!r}")
    csv = get_logger("csv", logger_name=str(run_dir), experiment_name=exp_name)
    mode = wandb_mode(log_cfg.wandb_mode)
    if backend == "csv" or mode == "disabled":
        return csv
    wandb = get_logger(
        "wandb",
        logger_name=str(run_dir),
        experiment_name=run_dir.name,
        wandb_kwargs={
            "project": log_cfg.wandb_project,
            "offline": mode == "offline",
            "dir": str(run_dir),
            "id": wandb_run_id(run_dir),
        },
    )
    if config is not None:
        wandb.log_hparams(json.loads(json.dumps(_to_dict(config), default=_json_default)))
    return FanoutLogger([csv, wandb])  # the CSV copy feeds the PNG plots


def wandb_mode(mode: str) -> str:
    """``online`` / ``offline`` / ``disabled`` for a configured mode (see :func:`make_logger`).

    Example:
        >>> wandb_mode("disabled"), wandb_mode("offline")
        ('disabled', 'offline')
    """
    if mode not in WANDB_MODES:
        raise RecipeError(f"log.wandb_mode must be one of {', '.join(WANDB_MODES)}, got {mode!r}")
    if mode != "auto":
        return mode
    env = {"dryrun": "offline"}.get(os.environ.get("WANDB_MODE", ""), os.environ.get("WANDB_MODE", ""))
    if env in ("online", "offline", "disabled"):
        return env
    return "online" if _wandb_logged_in() else "offline"


def wandb_run_id(run_dir: Path) -> str:
    """The W&B run id of ``run_dir``: read from ``wandb_run_id``, or made and written there the first time.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); wandb_run_id(d) == wandb_run_id(d)
        True
    """
    path = Path(run_dir) / WANDB_RUN_ID_FILE
    if path.is_file() and path.read_text().strip():
        return path.read_text().strip()
    import secrets

    run_id = secrets.token_hex(4)  # 8 of [0-9a-f], a valid W&B id (wandb's own generator is not public API)
    atomic_write_text(path, run_id + "\n")
    return run_id


def log_evaluation(logger: Any, summary: dict[str, Any], step: int, *, video_dir: Path | None = None) -> None:
    """An evaluation's results to the logger: ``eval_success_rate`` and one scalar per task; on W&B
    also the success table (task, successes, episodes, rate, 95% CI, faults) and the episode videos
    (``video_dir/*.mp4``)."""
    if logger is None:
        return
    logger.log_scalar("eval_success_rate", summary["success_rate"], step=step)
    for task, t in summary["tasks"].items():
        logger.log_scalar(f"eval_success_task{task}", t["success_rate"], step=step)
    runs = [w.experiment for w in getattr(logger, "loggers", [logger]) if type(w).__name__ == "WandbLogger"]
    if not runs:
        return
    import wandb

    columns = ["task", "successes", "episodes", "success_rate", "ci95_low", "ci95_high", "faults"]
    rows = [
        [int(task), t["successes"], t["episodes"], t["success_rate"], *t["ci95"], t.get("faults", 0)]
        for task, t in summary["tasks"].items()
    ]
    payload: dict[str, Any] = {"eval/success_table": wandb.Table(columns=columns, data=rows)}
    for video in sorted(Path(video_dir).glob("*.mp4")) if video_dir is not None else []:
        payload[f"eval/video/{video.stem}"] = wandb.Video(str(video), format="mp4")
    for run in runs:
        run.log(payload)


def close_logger(logger: Any) -> None:
    """Finish the W&B run of a logger (a no-op for CSV), so the next run in this process starts its own."""
    for w in getattr(logger, "loggers", [logger]):
        if type(w).__name__ == "WandbLogger":
            w.experiment.finish()


class FanoutLogger:
    """Sends ``log_scalar`` (and anything else called on it) to several torchrl loggers."""

    def __init__(self, loggers: list[Any]) -> None:
        self.loggers = loggers

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        for logger in self.loggers:
            logger.log_scalar(name, value, step=step)

    def __getattr__(self, name: str) -> Any:
        def call(*args: Any, **kwargs: Any) -> None:
            for logger in self.loggers:
                getattr(logger, name)(*args, **kwargs)

        return call


def _wandb_logged_in() -> bool:
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_MODE") == "online":
        return True
    netrc = Path.home() / ".netrc"
    return netrc.is_file() and "api.wandb.ai" in netrc.read_text(errors="ignore")


def read_scalars(run_dir: Path, exp_name: str = "logs") -> dict[str, list[tuple[int, float]]]:
    """Scalars written by the CSV logger: ``{name: [(step, value), ...]}`` (last value per step)."""
    out: dict[str, list[tuple[int, float]]] = {}
    root = Path(run_dir) / exp_name / "scalars"
    for csv in sorted(root.glob("*.csv")) if root.is_dir() else []:
        rows: dict[int, float] = {}
        for line in csv.read_text().splitlines():
            parts = line.split(",")
            if len(parts) >= 2:
                try:
                    rows[int(float(parts[0]))] = float(parts[1])
                except ValueError:
                    continue
        out[csv.stem] = sorted(rows.items())
    return out


def read_jsonl_scalars(path: Path) -> dict[str, list[tuple[int, float]]]:
    r"""Finite numbers of a ``metrics.jsonl`` (one ``{"step": n, name: value, ...}`` per line) as
    ``{name: [(step, value), ...]}``, the last value per step (a resumed run logs some steps again).

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "m.jsonl"
        >>> _ = p.write_text('{"step": 1, "a": 0.5}\n{"step": 1, "a": 0.7}\n{"step": 2, "a": NaN}\n')
        >>> read_jsonl_scalars(p)
        {'a': [(1, 0.7)]}
    """
    rows: dict[str, dict[int, float]] = {}
    lines = Path(path).read_text().splitlines() if Path(path).is_file() else []
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a kill -9
            continue
        step = row.pop("step", None)
        for name, value in row.items():
            if isinstance(step, int) and isinstance(value, int | float) and np.isfinite(value):
                rows.setdefault(name, {})[step] = float(value)
    return {name: sorted(values.items()) for name, values in rows.items()}


def plot_curves(
    series: dict[str, list[tuple[int, float]]], path: Path, *, title: str, ylabel: str, logy: bool = False
) -> Path | None:
    """One PNG with a line per series (skipped when there is nothing to plot)."""
    series = {k: v for k, v in series.items() if v}
    if not series:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, values in series.items():
        steps, ys = zip(*values)
        ax.plot(steps, ys, label=name, marker="o" if len(values) < 12 else None)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logy and all(y > 0 for v in series.values() for _, y in v):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------------ distributed
@dataclass
class DistInfo:
    """Process-group facts: ``rank``/``world_size`` (1 when not launched by torchrun) and the device."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "auto") -> DistInfo:
    """Join the torchrun process group (gloo on CPU, NCCL on GPU) when ``WORLD_SIZE > 1``.

    Example:
        >>> init_distributed("cpu").world_size  # not under torchrun
        1
    """
    world = int(os.environ.get("WORLD_SIZE", 1))
    rank = int(os.environ.get("RANK", 0))
    local = int(os.environ.get("LOCAL_RANK", 0))
    dev = resolve_device(device)
    if world > 1 and not dist.is_initialized():
        if dev.type == "cuda":
            dev = torch.device("cuda", local)
            torch.cuda.set_device(dev)
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistInfo(rank, world, local, dev)


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def close_distributed(info: DistInfo) -> None:
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()


def fused_adamw_ok(params: list[torch.Tensor]) -> bool:
    """Whether ``AdamW(fused=True)`` applies: every parameter a float tensor on CPU or CUDA.

    The fused kernel updates all parameters in one call instead of ~10 ops per tensor (330 tensors
    in `small`): 3x faster optimizer steps on 2 CPU cores (bench/train_throughput.py).

    Example:
        >>> fused_adamw_ok([torch.zeros(2, requires_grad=True)])
        True
    """
    return bool(params) and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
