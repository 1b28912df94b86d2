"""Frozen-feature precompute: per-frame encoder features and text embeddings, computed once into memmap.

A cache directory ``<cache_root>/<kind>-<fingerprint[:24]>/`` holds ``values.memmap`` (``[N, ...]``),
``meta.json`` and a ``COMPLETE`` marker with the full fingerprint. The fingerprint hashes the encoder
(class name, config, input size, and the bytes of every ``state_dict`` tensor), the data (the frame
store's fingerprint, or the instructions) and the storage dtype; so a changed encoder, changed
weights or changed data get a new directory and are recomputed, and the old cache is never read.

Writes are atomic: everything goes into ``<cache_root>/.tmp-...-<pid>-<rand>/``, files are fsynced,
the marker is written last, then the directory is renamed into place. An exception (or Ctrl-C)
during the precompute removes the temp directory; temp directories of dead processes (a kill -9) are
removed by the next precompute. Storage dtype: ``float32`` (default), ``float16`` or ``bfloat16``.

Example:
    >>> import tempfile, torch
    >>> images = torch.zeros(6, 3, 8, 8, dtype=torch.uint8)
    >>> enc = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 4, stride=4), torch.nn.Flatten(2))
    >>> encoder = lambda x: enc(x.float() / 255).transpose(1, 2)  # [N,3,H,W] uint8 -> [N,P,C]
    >>> root = tempfile.mkdtemp()
    >>> cache = precompute_frame_features(images, encoder, root, config={"name": "demo"}, progress=False)
    >>> cache.values.shape
    torch.Size([6, 4, 4])
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import MemoryMappedTensor
from torch import nn
from tqdm.auto import tqdm

from stemvla import keys
from stemvla.data.errors import data_error
from stemvla.data.store import FrameStore

VALUES = "values.memmap"
META = "meta.json"
MARKER = "COMPLETE"
_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def encoder_fingerprint(
    encoder: Callable, *, config: Any = None, input_size: Sequence[int] | None = None
) -> str:
    """Hash of the encoder's class name, configuration, ``input_size`` and weights.

    Configuration: ``config`` if given, else ``encoder.config``, else (for an ``nn.Module``) the plain
    public attributes of it and its submodules (numbers, strings, tuples, dtypes, dataclass configs),
    which catches settings like ``image_size``/``layers``/``pool`` that are not in the ``state_dict``.
    Weights are the bytes of every ``state_dict`` tensor (for ``nn.Module`` encoders, also when wrapped
    by a bound method); a plain function is identified by its name and ``config`` only.

    Example:
        >>> m = torch.nn.Linear(2, 2)
        >>> a = encoder_fingerprint(m)
        >>> with torch.no_grad():
        ...     _ = m.weight.add_(1)
        >>> a == encoder_fingerprint(m)
        False
    """
    digest = hashlib.blake2b(digest_size=32)
    module = encoder if isinstance(encoder, nn.Module) else getattr(encoder, "__self__", None)
    name = type(encoder) if isinstance(encoder, nn.Module) else encoder
    digest.update(f"{getattr(name, '__module__', '')}.{getattr(name, '__qualname__', repr(name))}".encode())
    if config is None:
        config = getattr(module if module is not None else encoder, "config", None)
    if config is None and isinstance(module, nn.Module):
        config = _module_attributes(module)
    digest.update(_config_text(config).encode())
    digest.update(repr(tuple(input_size) if input_size is not None else None).encode())
    if isinstance(module, nn.Module):
        for key, tensor in sorted(module.state_dict().items()):
            tensor = tensor.detach().cpu().contiguous()
            digest.update(f"{key}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


@dataclass
class FeatureCache:
    """A complete cache on disk: ``values`` is a read-only ``MemoryMappedTensor`` ``[N, ...]``."""

    path: Path
    values: torch.Tensor
    fingerprint: str
    data_fingerprint: str
    meta: dict

    def __len__(self) -> int:
        return int(self.values.shape[0])

    @classmethod
    def load(cls, path: str | Path) -> FeatureCache:
        """Open a complete cache directory; raise ``StemVLADataError`` if it is incomplete or damaged."""
        path = Path(path)
        marker = path / MARKER
        if not marker.is_file():
            raise data_error(path, MARKER, "missing: the cache is incomplete")
        try:
            meta = json.loads((path / META).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise data_error(path, META, f"cannot read: {exc}") from exc
        if marker.read_text().strip() != meta.get("fingerprint"):
            raise data_error(path, MARKER, "fingerprint differs from meta.json")
        dtype, shape = _DTYPES[meta["dtype"]], tuple(meta["shape"])
        expected = dtype.itemsize * int(torch.Size(shape).numel())
        values_file = path / VALUES
        if not values_file.is_file() or values_file.stat().st_size != expected:
            raise data_error(path, VALUES, f"expected {expected} bytes for {shape} {meta['dtype']}")
        values = (
            MemoryMappedTensor.from_filename(values_file, dtype, shape, mode="r")
            if expected
            else torch.empty(shape, dtype=dtype)
        )
        return cls(path, values, meta["fingerprint"], meta["data_fingerprint"], meta)


def precompute_frame_features(
    source: FrameStore | torch.Tensor,
    encoder: Callable[[torch.Tensor], torch.Tensor],
    cache_root: str | Path,
    *,
    batch_size: int = 32,
    dtype: torch.dtype = torch.float32,
    config: Any = None,
    image_key: Any = keys.IMAGE,
    device: torch.device | str | None = None,
    progress: bool = True,
) -> FeatureCache:
    """Run ``encoder`` (uint8 ``[n,3,H,W]`` -> ``[n,P,C]``) once over every frame; reuse a matching cache.

    ``source`` is a :class:`FrameStore` (rows aligned with its storage; the ``image_key`` column) or a
    uint8 tensor ``[N,3,H,W]``. Returns the cache; pass it as ``features=`` to ``make_replay_buffer``.
    """
    if isinstance(source, FrameStore):
        images, data_fp = source.column(image_key), source.fingerprint
    else:
        images, data_fp = source, _tensor_fingerprint(source)
    if images.ndim != 4 or images.shape[1] != 3 or images.dtype != torch.uint8:
        raise data_error(
            "<frames>", image_key, f"expected shape (N,3,H,W) uint8, got {tuple(images.shape)} {images.dtype}"
        )
    enc_fp = encoder_fingerprint(encoder, config=config, input_size=tuple(images.shape[1:]))

    def run(start: int, stop: int) -> torch.Tensor:
        batch = images[start:stop].as_subclass(torch.Tensor)
        return encoder(batch.to(device) if device is not None else batch)

    return _cached(
        cache_root,
        kind="frames",
        encoder=encoder,
        encoder_fp=enc_fp,
        data_fp=data_fp,
        rows=int(images.shape[0]),
        run=run,
        batch_size=batch_size,
        dtype=dtype,
        progress=progress,
        extra={"config": _config_text(config), "input_size": list(images.shape[1:])},
    )


def precompute_text_embeddings(
    source: FrameStore | Sequence[str],
    text_encoder: Callable[[list[str]], torch.Tensor],
    cache_root: str | Path,
    *,
    batch_size: int = 64,
    dtype: torch.dtype = torch.float32,
    config: Any = None,
    progress: bool = True,
) -> FeatureCache:
    """Embed every instruction (``list[str]`` -> ``[n,E]``) once; rows follow the task ids of ``source``."""
    instructions = list(source.instructions if isinstance(source, FrameStore) else source)
    if not instructions:
        raise data_error("<instructions>", keys.INSTRUCTION, "no instructions (empty dataset)")
    data_fp = instructions_fingerprint(instructions)
    enc_fp = encoder_fingerprint(text_encoder, config=config)
    return _cached(
        cache_root,
        kind="text",
        encoder=text_encoder,
        encoder_fp=enc_fp,
        data_fp=data_fp,
        rows=len(instructions),
        run=lambda start, stop: text_encoder(instructions[start:stop]),
        batch_size=batch_size,
        dtype=dtype,
        progress=progress,
        extra={"config": _config_text(config), "instructions": instructions},
    )


def instructions_fingerprint(instructions: Sequence[str]) -> str:
    """The data fingerprint of a text-embedding cache: a hash of the instruction list, in task-id order."""
    return hashlib.blake2b(json.dumps(list(instructions)).encode(), digest_size=16).hexdigest()


# ------------------------------------------------------------------------------------------------
def _cached(
    cache_root: str | Path,
    *,
    kind: str,
    encoder: Callable,
    encoder_fp: str,
    data_fp: str,
    rows: int,
    run: Callable[[int, int], torch.Tensor],
    batch_size: int,
    dtype: torch.dtype,
    progress: bool,
    extra: dict,
) -> FeatureCache:
    dtype_name = str(dtype).removeprefix("torch.")
    if dtype_name not in _DTYPES:
        raise ValueError(f"feature cache: dtype must be one of {sorted(_DTYPES)}, got {dtype}")
    fingerprint = hashlib.blake2b(
        f"{kind}|{encoder_fp}|{data_fp}|{dtype_name}".encode(), digest_size=32
    ).hexdigest()
    if rows == 0:
        raise data_error(cache_root, kind, "nothing to encode (empty dataset)")
    root = Path(cache_root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{kind}-{fingerprint[:24]}"
    if (final / MARKER).is_file():
        return FeatureCache.load(final)
    _remove_stale_temp_dirs(root)
    tmp = root / f".tmp-{final.name}-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        shape = _compute_into(tmp / VALUES, encoder, run, rows, batch_size, dtype, progress, kind)
        meta = {
            "fingerprint": fingerprint,
            "kind": kind,
            "encoder": _qualname(encoder),
            "encoder_fingerprint": encoder_fp,
            "data_fingerprint": data_fp,
            "dtype": dtype_name,
            "shape": list(shape),
            **extra,
        }
        _write_synced(tmp / META, json.dumps(meta, indent=1))
        _write_synced(tmp / MARKER, fingerprint)
        _fsync_dir(tmp)
        if final.exists():  # an incomplete leftover without a marker (never read): replace it
            shutil.rmtree(final)
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / MARKER).is_file():  # lost a race to a concurrent precompute: keep theirs
                raise
            shutil.rmtree(tmp, ignore_errors=True)
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FeatureCache.load(final)


def _compute_into(
    path: Path,
    encoder: Callable,
    run: Callable[[int, int], torch.Tensor],
    rows: int,
    batch_size: int,
    dtype: torch.dtype,
    progress: bool,
    kind: str,
) -> tuple[int, ...]:
    module = encoder if isinstance(encoder, nn.Module) else getattr(encoder, "__self__", None)
    was_training = module.training if isinstance(module, nn.Module) else None
    if was_training:
        module.eval()
    out: torch.Tensor | None = None
    try:
        with (
            torch.inference_mode(),
            tqdm(total=rows, desc=f"precompute {kind}", unit="row", disable=not progress) as bar,
        ):
            for start in range(0, rows, batch_size):
                stop = min(start + batch_size, rows)
                values = run(start, stop)
                if not isinstance(values, torch.Tensor) or values.shape[0] != stop - start:
                    got = tuple(values.shape) if isinstance(values, torch.Tensor) else type(values).__name__
                    raise data_error(
                        _qualname(encoder), kind, f"encoder must return [{stop - start}, ...] rows, got {got}"
                    )
                if out is None:
                    out = MemoryMappedTensor.empty((rows, *values.shape[1:]), dtype=dtype, filename=path)
                elif values.shape[1:] != out.shape[1:]:
                    raise data_error(
                        _qualname(encoder),
                        kind,
                        f"row shape changed from {tuple(out.shape[1:])} to {tuple(values.shape[1:])}",
                    )
                out[start:stop] = values.detach().to("cpu", dtype)
                bar.update(stop - start)
    finally:
        if was_training:
            module.train()
    shape = tuple(out.shape)
    del out
    with open(path, "rb+") as f:
        os.fsync(f.fileno())
    return shape


def _remove_stale_temp_dirs(root: Path) -> None:
    for tmp in root.glob(".tmp-*"):
        try:
            pid = int(tmp.name.split("-")[-2])
        except (ValueError, IndexError):
            continue
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except PermissionError:
            pass


def _write_synced(path: Path, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _qualname(obj: Any) -> str:
    target = obj if callable(obj) and hasattr(obj, "__qualname__") else type(obj)
    return f"{getattr(target, '__module__', '')}.{getattr(target, '__qualname__', repr(target))}"


def _config_text(config: Any) -> str:
    if config is None:
        return "null"
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    elif hasattr(config, "to_dict"):
        config = config.to_dict()
    return json.dumps(config, sort_keys=True, default=repr)


_PLAIN = (int, float, str, bool, tuple, list, torch.dtype, type(None))


def _module_attributes(module: nn.Module) -> dict[str, Any]:
    """Public plain attributes of a module and its submodules (what shapes the output besides weights)."""
    out: dict[str, Any] = {}
    for prefix, sub in module.named_modules():
        for name, value in vars(sub).items():
            if name.startswith("_") or name == "training":
                continue
            if isinstance(value, _PLAIN):
                out[f"{prefix}.{name}"] = repr(value)
            elif dataclasses.is_dataclass(value) and not isinstance(value, type):
                out[f"{prefix}.{name}"] = dataclasses.asdict(value)
    return out


def _tensor_fingerprint(tensor: torch.Tensor) -> str:
    digest = hashlib.blake2b(digest_size=16)
    digest.update(f"{tensor.dtype}:{tuple(tensor.shape)}".encode())
    digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()
