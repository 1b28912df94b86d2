"""Scaled dot-product attention that trains faster on CPU, for our blocks and the transformers models.

torch's CPU ``scaled_dot_product_attention`` runs a flash-attention kernel whose backward is slow at
the sizes StemVLA trains on the CPU (sequences of 4-72 tokens, head dim 16-32): forward plus
backward of the ``small`` preset's attention calls are slower than the plain ``softmax(q k^T) v``
written as two matmuls (torch 2.13, 2 cores; measured with ``python bench/attention.py``:
docs/results/training-throughput.md). Plain
matmuls materialise the ``[L, S]`` score matrix, which is cheap here and what SDPA's math backend
does too. So :func:`attention` takes the matmul path only where it wins, **on the CPU while autograd
records** (training), and calls SDPA everywhere else (inference, GPUs, where the fused kernels are
faster and use less memory). Both paths compute the same function, masked rows included (a query
whose keys are all masked gets zeros, as SDPA gives); ``tests/modules/test_attention.py`` checks
outputs and gradients against SDPA.

:data:`HF_ATTENTION` is the same dispatch registered with ``transformers``' ``AttentionInterface``
(and SDPA's mask format), so the ViT, GPT-2 and CLIP text model inside StemVLA use it through
``attn_implementation=HF_ATTENTION``.

Example:
    >>> q = torch.randn(2, 4, 10, 8, requires_grad=True)
    >>> out = attention(q, q, q)
    >>> torch.allclose(out, torch.nn.functional.scaled_dot_product_attention(q, q, q), atol=1e-6)
    True
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn.functional as F

__all__ = ["HF_ATTENTION", "attention", "sdpa_only", "use_matmul_attention"]

HF_ATTENTION = "stemvla_sdpa"
_SDPA_ONLY = False


@contextlib.contextmanager
def sdpa_only() -> Iterator[None]:
    """Inside the block, :func:`attention` always calls SDPA (benchmarks, debugging).

    Example:
        >>> q = torch.randn(1, 1, 2, 4, requires_grad=True)
        >>> with sdpa_only():
        ...     use_matmul_attention(q, q, q)
        False
    """
    global _SDPA_ONLY
    previous, _SDPA_ONLY = _SDPA_ONLY, True
    try:
        yield
    finally:
        _SDPA_ONLY = previous


def use_matmul_attention(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> bool:
    """Whether :func:`attention` takes the matmul path: CPU tensors while autograd records.

    Example:
        >>> use_matmul_attention(*[torch.randn(1, 1, 2, 4, requires_grad=True)] * 3)
        True
        >>> with torch.no_grad():
        ...     use_matmul_attention(*[torch.randn(1, 1, 2, 4, requires_grad=True)] * 3)
        False
    """
    return (
        not _SDPA_ONLY
        and query.device.type == "cpu"
        and torch.is_grad_enabled()
        and (query.requires_grad or key.requires_grad or value.requires_grad)
    )


def _matmul_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attn_mask: torch.Tensor | None,
    dropout_p: float,
    is_causal: bool,
    scale: float | None,
) -> torch.Tensor:
    scale = query.shape[-1] ** -0.5 if scale is None else scale
    scores = (query * scale) @ key.transpose(-2, -1)
    keep = None  # a boolean "may attend" mask, when there is one
    if is_causal:
        q_len, k_len = query.shape[-2], key.shape[-2]
        # SDPA's causal mask is aligned to the top left when L != S
        keep = torch.ones(q_len, k_len, dtype=torch.bool, device=query.device).tril()
    if attn_mask is not None:
        if attn_mask.dtype == torch.bool:
            keep = attn_mask if keep is None else keep & attn_mask
        else:
            scores = scores + attn_mask
    if keep is not None:
        # the lowest finite value, not -inf: a fully masked row must not put NaN in the backward
        scores = scores.masked_fill(~keep, torch.finfo(scores.dtype).min)
    # softmax in fp32 under bf16/fp16 autocast, as SDPA accumulates
    probs = scores.softmax(-1, dtype=torch.float32).to(value.dtype)
    if keep is not None:  # SDPA gives zeros, not NaN, for a query that may attend to nothing
        probs = probs.masked_fill(~keep.any(-1, keepdim=True), 0.0)
    if dropout_p > 0.0:
        probs = F.dropout(probs, dropout_p)
    return probs @ value


def attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attn_mask: torch.Tensor | None = None,
    dropout_p: float = 0.0,
    is_causal: bool = False,
    scale: float | None = None,
) -> torch.Tensor:
    """``F.scaled_dot_product_attention`` with the same arguments (no GQA), faster CPU training.

    ``attn_mask``: boolean (``True`` = may attend) or additive float, broadcast to ``[..., L, S]``.

    Example:
        >>> q, k = torch.randn(1, 2, 3, 4), torch.randn(1, 2, 5, 4)
        >>> attention(q, k, k, attn_mask=torch.ones(3, 5, dtype=torch.bool)).shape
        torch.Size([1, 2, 3, 4])
    """
    if use_matmul_attention(query, key, value):
        return _matmul_attention(query, key, value, attn_mask, dropout_p, is_causal, scale)
    return F.scaled_dot_product_attention(
        query, key, value, attn_mask=attn_mask, dropout_p=dropout_p, is_causal=is_causal, scale=scale
    )


def _hf_attention_forward(
    module: torch.nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    is_causal: bool | None = None,
    **kwargs: Any,
) -> tuple[torch.Tensor, None]:
    """``transformers``' attention-function signature: ``[B, H, L, d]`` in, ``[B, L, H, d]`` out."""
    from transformers.integrations.sdpa_attention import sdpa_attention_forward

    grouped = getattr(module, "num_key_value_groups", 1) > 1
    special = kwargs.get("position_bias") is not None or kwargs.get("softcap") is not None
    if not (grouped or special) and use_matmul_attention(query, key, value):
        # the causal rule of transformers' SDPA path: a decoder without a mask, more than one query
        causal = is_causal if is_causal is not None else getattr(module, "is_causal", True)
        causal = query.shape[2] > 1 and attention_mask is None and causal
        if not (causal and key.shape[2] != query.shape[2]):  # a KV cache: transformers crops for SDPA
            out = _matmul_attention(query, key, value, attention_mask, dropout, causal, scaling)
            return out.transpose(1, 2).contiguous(), None
    return sdpa_attention_forward(
        module,
        query,
        key,
        value,
        attention_mask,
        dropout=dropout,
        scaling=scaling,
        is_causal=is_causal,
        **kwargs,
    )


def _register() -> None:
    from transformers import AttentionInterface
    from transformers.masking_utils import ALL_MASK_ATTENTION_FUNCTIONS, sdpa_mask

    AttentionInterface.register(HF_ATTENTION, _hf_attention_forward)
    ALL_MASK_ATTENTION_FUNCTIONS.register(HF_ATTENTION, sdpa_mask)


_register()
