"""Finding and reading VGGT checkpoints: a file, a directory or a hub id, reduced to the aggregator's
entries and checked against the model's state dict before a strict load.

Example:
    >>> resolve_checkpoint("/nonexistent/model.pt")
    Traceback (most recent call last):
    ...
    stemvla.modules.vggt.checkpoint.VGGTCheckpointError: VGGT checkpoint '/nonexistent/model.pt' does not exist
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import nn

HEAD_PREFIXES = ("camera_head.", "depth_head.", "point_head.", "track_head.")
DEFAULT_HUB_ID = "facebook/VGGT-1B"


class VGGTCheckpointError(RuntimeError):
    """Raised when a checkpoint cannot be found, read, or does not match the aggregator."""


def resolve_checkpoint(path_or_repo_id: str | Path) -> Path:
    """A local checkpoint file for a file path, a directory, or a hub id (downloads ``model.pt``)."""
    path = Path(path_or_repo_id).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        for name in ("model.safetensors", "model.pt"):
            if (path / name).is_file():
                return path / name
        found = sorted(path.glob("*.safetensors")) + sorted(path.glob("*.pt")) + sorted(path.glob("*.pth"))
        if len(found) == 1:
            return found[0]
        raise VGGTCheckpointError(
            f"directory {path} must hold model.safetensors, model.pt or exactly one *.safetensors/*.pt "
            f"file; found {[f.name for f in found]}"
        )
    text = str(path_or_repo_id)
    if _looks_like_path(text):
        raise VGGTCheckpointError(f"VGGT checkpoint {text!r} does not exist")
    return _download_from_hub(text)


def _looks_like_path(text: str) -> bool:
    return (
        text.startswith(("/", ".", "~"))
        or text.endswith((".pt", ".pth", ".safetensors", ".bin"))
        or text.count("/") != 1
    )


def _download_from_hub(repo_id: str) -> Path:
    """``hf_hub_download(repo_id, "model.pt")`` with an error that says what to do offline."""
    try:
        import huggingface_hub

        return Path(huggingface_hub.hf_hub_download(repo_id, "model.pt"))
    except Exception as err:  # offline, gated, missing repo: all end the same way for the caller
        raise VGGTCheckpointError(
            f"could not get model.pt of the Hugging Face hub repo {repo_id!r} "
            f"({type(err).__name__}: {err}). Without network access, download it elsewhere "
            f"(e.g. `huggingface-cli download {repo_id} model.pt`) and pass the local file or "
            f"directory to VGGTAggregator.from_pretrained."
        ) from err


def load_aggregator_state(file: Path, prefix: str | None = None) -> dict[str, torch.Tensor]:
    """The aggregator entries of a checkpoint file, prefix stripped, head keys dropped.

    Safetensors files are read key by key (only the aggregator tensors are loaded); ``torch.save``
    files are loaded weights-only and memory-mapped.
    """
    if file.suffix == ".safetensors":
        from safetensors import safe_open

        try:
            with safe_open(str(file), framework="pt", device="cpu") as f:
                mapping = _aggregator_key_map(list(f.keys()), prefix, file)
                return {new: f.get_tensor(old) for new, old in mapping.items()}
        except VGGTCheckpointError:
            raise
        except Exception as err:
            raise VGGTCheckpointError(f"cannot read VGGT checkpoint {file}: {err}") from err
    state = _read_torch_state_dict(file)
    mapping = _aggregator_key_map(list(state), prefix, file)
    return {new: state[old] for new, old in mapping.items()}


def _read_torch_state_dict(file: Path) -> Mapping[str, torch.Tensor]:
    """A weights-only, memory-mapped ``torch.load``, unwrapping ``{"state_dict": ...}``/``{"model": ...}``."""
    try:
        obj = torch.load(file, weights_only=True, map_location="cpu", mmap=True)
    except Exception as err:
        raise VGGTCheckpointError(f"cannot read VGGT checkpoint {file}: {err}") from err
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, Mapping) and set(obj) == {wrapper} and isinstance(obj[wrapper], Mapping):
            obj = obj[wrapper]
    if not isinstance(obj, Mapping):
        raise VGGTCheckpointError(f"{file} does not hold a state dict (got {type(obj).__name__})")
    return obj


def _aggregator_key_map(names: Sequence[str], prefix: str | None, file: Path) -> dict[str, str]:
    """Model key -> checkpoint key: strip ``prefix`` (auto: ``aggregator.`` when present), drop the rest."""
    if prefix is None:
        prefix = "aggregator." if any(k.startswith("aggregator.") for k in names) else ""
    mapping = {k[len(prefix) :]: k for k in names if k.startswith(prefix) and not k.startswith(HEAD_PREFIXES)}
    if not mapping:
        raise VGGTCheckpointError(f"{file}: no key starts with prefix {prefix!r}")
    return mapping


def _key_list(names: Sequence[str], limit: int = 12) -> str:
    names = sorted(names)
    extra = f" ... and {len(names) - limit} more" if len(names) > limit else ""
    return f"{len(names)} [{', '.join(names[:limit])}{extra}]"


def check_state_dict(model: nn.Module, state: Mapping[str, torch.Tensor], file: Path) -> None:
    """Raise one error naming missing, unexpected and mis-shaped keys (strict-load contract)."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k}: checkpoint {list(state[k].shape)} vs model {list(shape)}"
        for k, shape in expected.items()
        if k in state and tuple(state[k].shape) != shape
    ]
    if missing or unexpected or shapes:
        parts = [f"{file} does not match VGGTAggregator({model.config})"]
        if missing:
            parts.append(f"missing keys: {_key_list(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_key_list(unexpected)}")
        if shapes:
            parts.append(f"shape mismatches: {_key_list(shapes)}")
        raise VGGTCheckpointError("; ".join(parts))
