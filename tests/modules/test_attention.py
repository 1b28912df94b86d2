"""The CPU training attention path computes what SDPA computes: outputs and gradients, all mask kinds."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from transformers import CLIPTextConfig, CLIPTextModel, GPT2Config, GPT2Model, ViTMAEConfig, ViTMAEModel

from stemvla.modules.attention import HF_ATTENTION, attention, sdpa_only, use_matmul_attention


def _qkv(q_len: int = 7, k_len: int = 7, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = [(2, 3, q_len, 8), (2, 3, k_len, 8), (2, 3, k_len, 8)]
    return [torch.randn(*s, generator=g, dtype=torch.float64).requires_grad_() for s in shapes]


def _out_and_grads(fn, tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    leaves = [t.detach().clone().requires_grad_() for t in tensors]
    out = fn(*leaves)
    weight = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
    (out * weight).sum().backward()
    return [out.detach()] + [t.grad for t in leaves]


def _bool_mask_with_empty_row(q_len: int, k_len: int) -> torch.Tensor:
    mask = torch.rand(2, 1, q_len, k_len, generator=torch.Generator().manual_seed(1)) > 0.4
    mask[..., 0] = True
    mask[1, 0, 2] = False  # this query may attend to nothing: SDPA gives zeros
    return mask


CASES = {
    "no mask": dict(),
    "bool mask, one empty row": dict(attn_mask=_bool_mask_with_empty_row(5, 9)),
    "float mask": dict(attn_mask=torch.randn(2, 1, 5, 9, dtype=torch.float64)),
    "causal, L < S": dict(is_causal=True),
    "scale": dict(scale=0.3),
}


@pytest.mark.parametrize("case", list(CASES))
def test_matmul_path_matches_sdpa_outputs_and_gradients(case: str) -> None:
    kwargs = CASES[case]
    tensors = _qkv(5, 9)
    assert use_matmul_attention(*tensors)
    ours = _out_and_grads(lambda q, k, v: attention(q, k, v, **kwargs), tensors)
    ref = _out_and_grads(lambda q, k, v: F.scaled_dot_product_attention(q, k, v, **kwargs), tensors)
    for name, a, b in zip(("out", "dq", "dk", "dv"), ours, ref, strict=True):
        # SDPA's CPU kernel agrees with the exact result to ~1e-7 even in float64
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5, msg=f"{case}: {name}")
    if case.startswith("bool"):
        assert ours[0][1, :, 2].abs().max() == 0  # the empty row: zeros, not NaN


def test_dispatch_rules() -> None:
    q, k, v = _qkv()
    assert use_matmul_attention(q, k, v)
    with torch.no_grad():
        assert not use_matmul_attention(q, k, v)  # inference: SDPA
    assert not use_matmul_attention(q.detach(), k.detach(), v.detach())  # nothing to differentiate
    with sdpa_only():
        assert not use_matmul_attention(q, k, v)
    assert use_matmul_attention(q, k, v)  # restored


def test_bf16_autocast_is_close_to_fp32() -> None:
    q, k, v = (t.float() for t in _qkv())
    ref = F.scaled_dot_product_attention(q, k, v)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = attention(q, k, v)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, atol=3e-2, rtol=3e-2)


def _pair(build, attn: str = HF_ATTENTION):
    """The same random model twice: with our attention and with transformers' SDPA."""
    torch.manual_seed(0)
    ours = build(attn).double()  # float64: differences are the kernels', not fp32 rounding
    torch.manual_seed(0)
    ref = build("sdpa").double()
    assert ours.config._attn_implementation == attn
    return ours, ref


def _gpt2(attn: str) -> GPT2Model:
    cfg = GPT2Config(
        n_embd=32,
        n_layer=2,
        n_head=4,
        n_positions=32,
        vocab_size=1,
        attn_pdrop=0.0,
        resid_pdrop=0.0,
        embd_pdrop=0.0,
    )
    cfg._attn_implementation = attn
    return GPT2Model(cfg)


def _vit(attn: str) -> ViTMAEModel:
    cfg = ViTMAEConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=4,
        intermediate_size=64,
        image_size=32,
        patch_size=8,
        mask_ratio=0.0,
    )
    cfg._attn_implementation = attn
    return ViTMAEModel(cfg)


def _clip(attn: str) -> CLIPTextModel:
    cfg = CLIPTextConfig(
        vocab_size=50,
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=4,
        intermediate_size=64,
        max_position_embeddings=16,
    )
    cfg._attn_implementation = attn
    return CLIPTextModel(cfg)


def _grads(model: torch.nn.Module, out: torch.Tensor) -> list[torch.Tensor]:
    out.pow(2).mean().backward()
    return [p.grad for p in model.parameters() if p.grad is not None]


def _assert_same(ours: torch.nn.Module, ref: torch.nn.Module, run) -> None:
    out_ours, out_ref = run(ours), run(ref)
    torch.testing.assert_close(out_ours, out_ref, atol=1e-6, rtol=1e-5)
    grads_ours, grads_ref = _grads(ours, out_ours), _grads(ref, out_ref)
    assert len(grads_ours) == len(grads_ref) > 0
    for a, b in zip(grads_ours, grads_ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_gpt2_with_our_attention_matches_sdpa_causal_and_4d_float_mask() -> None:
    ours, ref = _pair(_gpt2)
    x = torch.randn(3, 10, 32, dtype=torch.float64)
    _assert_same(ours, ref, lambda m: m(inputs_embeds=x).last_hidden_state)  # causal, no mask
    allowed = torch.rand(3, 1, 10, 10, generator=torch.Generator().manual_seed(2)) > 0.3
    allowed |= torch.eye(10, dtype=torch.bool)
    additive = torch.zeros(allowed.shape, dtype=torch.float64).masked_fill(
        ~allowed, torch.finfo(torch.float64).min
    )
    ours.zero_grad(), ref.zero_grad()
    _assert_same(ours, ref, lambda m: m(inputs_embeds=x, attention_mask=additive).last_hidden_state)


def test_vit_with_our_attention_matches_sdpa() -> None:
    ours, ref = _pair(_vit)
    images = torch.rand(2, 3, 32, 32, dtype=torch.float64)
    noise = torch.rand(2, 16)  # the MAE patch shuffle (mask_ratio 0 keeps every patch), the same for both
    _assert_same(ours, ref, lambda m: m(pixel_values=images, noise=noise).last_hidden_state)


def test_clip_text_with_our_attention_matches_sdpa_with_padding() -> None:
    ours, ref = _pair(_clip)
    ids = torch.randint(0, 50, (2, 9), generator=torch.Generator().manual_seed(3))
    pad = torch.ones(2, 9, dtype=torch.long)
    pad[1, 6:] = 0
    _assert_same(ours, ref, lambda m: m(input_ids=ids, attention_mask=pad).last_hidden_state)


def test_stemvla_blocks_use_our_attention() -> None:
    from stemvla import make_stemvla

    policy = make_stemvla("tiny")
    impls = {
        m.config._attn_implementation
        for m in policy.modules()
        if isinstance(m, GPT2Model | ViTMAEModel | CLIPTextModel)
    }
    assert impls == {HF_ATTENTION}
