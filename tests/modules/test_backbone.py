import pytest
import torch
from tensordict import TensorDict

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.backbone import StemBackbone, StemBackboneConfig, build_attention_mask

D, Q, T = 32, 3, 2


def _backbone(**kw) -> StemBackbone:
    torch.manual_seed(0)
    cfg = StemBackboneConfig(
        hidden_size=D, num_layers=2, num_heads=2, num_action_queries=2, history_tokens_per_frame=Q, **kw
    )
    return StemBackbone(cfg).eval()


def _td(batch=(4,)) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            keys.TOKENS_HISTORY: torch.randn(*batch, T * Q, D, generator=g),
            keys.HISTORY_MASK: torch.ones(*batch, T, dtype=torch.bool),
            keys.TOKENS_TEXT: torch.randn(*batch, 1, D, generator=g),
            keys.TOKENS_STATE: torch.randn(*batch, 1, D, generator=g),
            keys.TOKENS_IMAGE: torch.randn(*batch, 5, D, generator=g),
        },
        batch_size=batch,
    )


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_shapes(batch):
    out = _backbone()(_td(batch))
    assert out[keys.LATENT_GEOMETRY].shape == (*batch, 9, D)
    assert out[keys.LATENT_ACTION].shape == (*batch, 2, D)


def test_mask_structure():
    m = build_attention_mask(2, 2, 3, 2, 1)
    n_hist = 4
    # history causal over frames
    assert m[0, 2] == False and m[2, 0] == True  # noqa: E712
    # inputs read all history and inputs, no queries
    assert m[n_hist, : n_hist + 3].all() and not m[n_hist, n_hist + 3 :].any()
    # geometry queries read inputs, not the action query
    geo = n_hist + 3
    assert m[geo, :geo].all() and not m[geo, -1]
    # action query reads geometry queries
    assert m[-1, geo : geo + 2].all()


def test_no_token_reads_the_action_queries():
    bb = _backbone()
    td = _td()
    ref = bb(td.clone())
    bb.net.action_queries.data += torch.randn_like(bb.net.action_queries)
    out = bb(td.clone())
    torch.testing.assert_close(out[keys.LATENT_GEOMETRY], ref[keys.LATENT_GEOMETRY])
    assert not torch.allclose(out[keys.LATENT_ACTION], ref[keys.LATENT_ACTION])


def test_action_reads_geometry_queries():
    bb = _backbone()
    td = _td()
    ref = bb(td.clone())
    bb.net.geometry_queries.data += torch.randn_like(bb.net.geometry_queries)
    out = bb(td.clone())
    assert not torch.allclose(out[keys.LATENT_ACTION], ref[keys.LATENT_ACTION])


def test_padded_history_frames_are_ignored():
    bb = _backbone()
    td = _td()
    td[keys.HISTORY_MASK][:, 0] = False
    ref = bb(td.clone())
    td2 = td.clone()
    td2[keys.TOKENS_HISTORY][:, :Q] = torch.randn(4, Q, D)
    out = bb(td2)
    torch.testing.assert_close(out[keys.LATENT_ACTION], ref[keys.LATENT_ACTION])
    torch.testing.assert_close(out[keys.LATENT_GEOMETRY], ref[keys.LATENT_GEOMETRY])


def test_without_history():
    cfg = StemBackboneConfig(hidden_size=D, num_layers=1, num_heads=2)
    bb = StemBackbone(cfg, history_key=None)
    td = _td().exclude(keys.TOKENS_HISTORY)
    assert keys.TOKENS_HISTORY not in bb.in_keys
    assert bb(td)[keys.LATENT_ACTION].shape == (4, 1, D)


def test_gradients_flow_to_inputs_and_queries():
    bb = _backbone().train()
    td = _td()
    td[keys.TOKENS_IMAGE].requires_grad_(True)
    out = bb(td)
    out[keys.LATENT_ACTION].sum().backward()
    assert td[keys.TOKENS_IMAGE].grad.abs().sum() > 0
    assert bb.net.action_queries.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda td: td.exclude(keys.TOKENS_TEXT), "missing input key .*'text'"),
        (
            lambda td: td.set(keys.TOKENS_STATE, torch.randn(4, 1, D + 1)),
            r"expected shape \[\.\.\., \*, 32\]",
        ),
        (lambda td: td.set(keys.TOKENS_IMAGE, torch.ones(4, 5, D, dtype=torch.long)), "floating-point"),
        (lambda td: td.set(keys.TOKENS_IMAGE, torch.full((4, 5, D), float("nan"))), "non-finite"),
        (lambda td: td.set(keys.HISTORY_MASK, torch.ones(4, T + 1, dtype=torch.bool)), "history"),
    ],
)
def test_bad_input(mutate, match):
    with pytest.raises(StemVLAInputError, match=match):
        _backbone()(mutate(_td()))


def test_gpt2_mlp_uses_the_fused_tanh_gelu_equal_to_gelu_new():
    from transformers.activations import ACT2FN

    backbone = StemBackbone(StemBackboneConfig(hidden_size=32, num_layers=1, num_heads=2))
    act = backbone.net.gpt2.h[0].mlp.act
    assert backbone.net.gpt2.config.activation_function == "gelu_pytorch_tanh"
    x = torch.linspace(-6, 6, 1001)
    torch.testing.assert_close(act(x), ACT2FN["gelu_new"](x), rtol=0, atol=1e-6)
