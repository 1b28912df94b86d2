"""Seeding, saving and restoring every random stream of a run, so that a resumed run continues bitwise."""

from __future__ import annotations

import base64
import json
import random
from typing import Any

import numpy as np
import torch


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
