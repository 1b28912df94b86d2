"""Input validation shared by every block: errors name the key, what was expected and what came.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla._checks import check_tensor
    >>> td = TensorDict({"x": torch.zeros(2, 3)}, batch_size=[2])
    >>> check_tensor(td, "x", trailing_shape=(3,), dtype=torch.float32, module="Demo")
    tensor([[0., 0., 0.],
            [0., 0., 0.]])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


class StemVLAInputError(ValueError):
    """Raised when a block receives a missing, mis-shaped, mis-typed or non-finite input."""


def _fmt_key(key: NestedKey) -> str:
    return repr(key)


def check_tensor(
    td: TensorDictBase,
    key: NestedKey,
    *,
    trailing_shape: Sequence[int | None] | None = None,
    dtype: torch.dtype | Sequence[torch.dtype] | None = None,
    floating: bool = False,
    finite: bool = True,
    module: str = "StemVLA",
) -> torch.Tensor:
    """Return ``td[key]`` after checking its presence, trailing shape, dtype and finiteness.

    ``trailing_shape`` lists the expected last dimensions; ``None`` entries match any size.
    """
    if key not in td.keys(include_nested=True, leaves_only=True):
        present = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise StemVLAInputError(
            f"{module}: missing input key {_fmt_key(key)}; the tensordict has keys {present}"
        )
    value = td.get(key)
    if not isinstance(value, torch.Tensor):
        raise StemVLAInputError(
            f"{module}: input {_fmt_key(key)} must be a tensor, got {type(value).__name__}"
        )
    return check_value(
        value,
        key,
        trailing_shape=trailing_shape,
        dtype=dtype,
        floating=floating,
        finite=finite,
        module=module,
    )


def check_value(
    value: torch.Tensor,
    key: NestedKey,
    *,
    trailing_shape: Sequence[int | None] | None = None,
    dtype: torch.dtype | Sequence[torch.dtype] | None = None,
    floating: bool = False,
    finite: bool = True,
    module: str = "StemVLA",
) -> torch.Tensor:
    """Same checks as :func:`check_tensor` on a tensor already in hand."""
    if trailing_shape is not None:
        trailing_shape = tuple(trailing_shape)
        got = tuple(value.shape[-len(trailing_shape) :]) if len(trailing_shape) else ()
        ok = value.ndim >= len(trailing_shape) and all(
            e is None or e == g for e, g in zip(trailing_shape, got)
        )
        if not ok:
            expected = "[..., " + ", ".join("*" if e is None else str(e) for e in trailing_shape) + "]"
            raise StemVLAInputError(
                f"{module}: input {_fmt_key(key)} expected shape {expected}, got {list(value.shape)}"
            )
    if dtype is not None:
        allowed = (dtype,) if isinstance(dtype, torch.dtype) else tuple(dtype)
        if value.dtype not in allowed:
            raise StemVLAInputError(
                f"{module}: input {_fmt_key(key)} expected dtype "
                f"{' or '.join(str(d) for d in allowed)}, got {value.dtype}"
            )
    if floating and not value.is_floating_point():
        raise StemVLAInputError(
            f"{module}: input {_fmt_key(key)} expected a floating-point dtype, got {value.dtype}"
        )
    if finite and value.is_floating_point() and not torch.isfinite(value).all():
        n_bad = int((~torch.isfinite(value)).sum())
        raise StemVLAInputError(
            f"{module}: input {_fmt_key(key)} has {n_bad} non-finite values (NaN or inf); expected all finite"
        )
    return value
