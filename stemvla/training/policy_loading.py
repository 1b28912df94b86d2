"""Rebuilding a policy from a checkpoint: its architecture checked, its normalizers and weights loaded
strictly, each bad file a one-line :class:`~stemvla.training.errors.RunError`.

Example:
    >>> import tempfile
    >>> from stemvla import make_stemvla
    >>> from stemvla.training import save_checkpoint
    >>> ckpt = save_checkpoint(tempfile.mkdtemp() + "/step_0", make_stemvla("tiny"))
    >>> load_policy(ckpt, expect_model=make_stemvla("tiny").config.to_dict()).config.preset
    'tiny'
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stemvla.training.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    STATS_FILE,
    read_checkpoint_config,
    resolve_checkpoint,
)
from stemvla.training.errors import RunError
from stemvla.training.run_dir import config_differences


def check_compatible(checkpoint: Path, saved_model: dict[str, Any], current_model: dict[str, Any]) -> None:
    """Raise a one-line :class:`RunError` when a checkpoint's architecture differs from this run's."""
    diffs = [d for d in config_differences(saved_model, current_model) if not d.startswith("preset:")]
    if not diffs:
        return
    shown = "; ".join(diffs[:4]) + (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else "")
    raise RunError(
        f"checkpoint {checkpoint} was trained with model preset {saved_model.get('preset')!r} but this run "
        f"builds {current_model.get('preset')!r}; they differ in {shown} (checkpoint vs this run); "
        f"set model={saved_model.get('preset')} or use a matching checkpoint"
    )


def load_policy(
    path: str | Path, *, device: torch.device | str = "cpu", expect_model: dict[str, Any] | None = None
) -> nn.Module:
    """Rebuild a :class:`~stemvla.policy.StemVLAPolicy` from ``config.json`` and load it strictly.

    ``path`` is a checkpoint or run directory. With ``expect_model`` (a model config dict), a
    checkpoint of another architecture raises a one-line :class:`RunError`. A format-2 checkpoint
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
        raise RunError(f"{ckpt / CONFIG_FILE}: not a StemVLA model config: {exc}") from exc
    if config.get("format", 1) >= 2:
        _checked_stats(ckpt, model_cfg)  # the normalizers load from the weights; the stats must agree
        with weights_file_errors(ckpt / MODEL_FILE):
            return StemVLAPolicy.from_pretrained(ckpt, config=model_cfg, device=device)
    policy = build_stemvla(model_cfg)
    _ensure_normalizers(policy, ckpt)
    load_weights(policy, ckpt / MODEL_FILE)
    return policy.to(device)


def load_weights(module: nn.Module, path: Path, **kwargs: Any) -> None:
    r"""``safetensors.torch.load_model(module, path, strict=True)`` with one-line :class:`RunError`\ s
    for a file that is not (a whole) safetensors file or whose tensors do not fit ``module``."""
    from safetensors.torch import load_model

    with weights_file_errors(path):
        load_model(module, str(path), strict=True, **kwargs)


@contextmanager
def weights_file_errors(path: Path) -> Iterator[None]:
    """Turn safetensors' and torch's errors on loading ``path`` into one-line run errors."""
    from safetensors import SafetensorError

    try:
        yield
    except SafetensorError as exc:
        raise RunError(
            f"{path}: not a complete safetensors file (truncated or another format?): {exc}"
        ) from exc
    except RuntimeError as exc:  # torch: "Error(s) in loading state_dict for X:\n\tsize mismatch for ..."
        lines = [line.strip() for line in str(exc).strip().splitlines()]
        raise RunError(f"{path}: does not match its config.json: {' '.join(lines[:2])}") from exc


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
            raise RunError(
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
