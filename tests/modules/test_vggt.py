"""VGGT Aggregator: checkpoint layout, reference numerics, layer selection, loading, feature encoder."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.vggt import (
    VGGTAggregator,
    VGGTAggregatorConfig,
    VGGTCheckpointError,
    VGGTFeatures,
    VGGTFeaturesNet,
    rope_positions,
)

# The reference fixtures (../shared/reference/vggt) are vendored in tests/modules/data/vggt, so a
# clone anywhere runs them; a shared directory next to the repository, when present, wins (it may
# hold newer fixtures, e.g. aggregator_tiny_b).
_SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "vggt"
REF_DIR = _SHARED if _SHARED.is_dir() else Path(__file__).resolve().parent / "data" / "vggt"
FIXTURES = sorted(p.stem for p in REF_DIR.glob("aggregator_tiny_*.json"))
TOL = 1e-5


def _tiny(**kw) -> VGGTAggregator:
    torch.manual_seed(0)
    return VGGTAggregator(VGGTAggregatorConfig.tiny(**kw))


def _randomize(model: VGGTAggregator) -> VGGTAggregator:
    """Non-trivial weights (the init keeps LayerScale at 0.01 and special tokens near 0)."""
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return model


# --- checkpoint layout -------------------------------------------------------------------------


def test_meta_state_dict_matches_vggt_1b():
    ref = json.loads((REF_DIR / "vggt_1b_state_dict.json").read_text())
    expected = {
        k.removeprefix("aggregator."): shape
        for k, (shape, _) in ref["keys"].items()
        if k.startswith("aggregator.")
    }
    with torch.device("meta"):
        model = VGGTAggregator()
    got = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert list(got) == list(expected)  # same keys, same order
    assert got == expected
    assert len(got) == ref["num_keys_aggregator"]
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == ref["num_parameters_aggregator"]
    assert (
        sum(p.numel() for p in model.patch_embed.parameters()) == ref["num_parameters_aggregator_patch_embed"]
    )
    assert "_resnet_mean" not in got and "_resnet_std" not in got


# --- numerics against the reference fixtures -----------------------------------------------------


@pytest.mark.parametrize("name", FIXTURES)
def test_reference_fixture(name):
    spec = json.loads((REF_DIR / f"{name}.json").read_text())
    file = REF_DIR / f"{name}.safetensors"
    cfg = VGGTAggregatorConfig.from_fixture(spec)
    model = VGGTAggregator.from_pretrained(file, cfg, prefix="state_dict.")
    data = load_file(str(file))
    images = data["input.images"]
    b, s, _, h, w = images.shape
    gh, gw = h // cfg.patch_size, w // cfg.patch_size
    with torch.no_grad():
        outs, start = model(images, layers=range(cfg.depth))
        assert start == int(data["meta.patch_start_idx"]) == spec["patch_start_idx"]
        # intermediates first: they localise a mismatch
        torch.testing.assert_close(
            model.patch_embed.resized_pos_embed(gh, gw),
            data["debug.pos_embed_interpolated"],
            atol=TOL,
            rtol=0,
        )
        torch.testing.assert_close(
            model.patch_embed(model.normalize(images)), data["debug.patch_embed_out"], atol=TOL, rtol=0
        )
        torch.testing.assert_close(model.embed_tokens(images), data["debug.tokens_in"], atol=TOL, rtol=0)
    pos = rope_positions(gh, gw, start).expand(b * s, -1, -1)
    assert torch.equal(pos, data["debug.rope_pos"])
    assert sorted(outs) == list(range(spec["num_layers"]))
    diffs = [(outs[i] - data[f"output.layer_{i}"]).abs().max().item() for i in range(cfg.depth)]
    assert max(diffs) <= TOL, f"{name}: per-layer max abs diff {diffs}"


# --- layer selection, early stop, freezing ----------------------------------------------------


def test_only_requested_layers_and_early_stop():
    model = _randomize(_tiny(depth=4))
    images = torch.rand(2, 3, 3, 28, 42)
    with torch.no_grad():
        full, start = model(images, layers=range(4))
        calls = []
        hooks = [
            blk.register_forward_hook(lambda m, i, o, n=name: calls.append(n))
            for name, blk in [(f"f{i}", b) for i, b in enumerate(model.frame_blocks)]
            + [(f"g{i}", b) for i, b in enumerate(model.global_blocks)]
        ]
        part, _ = model(images, layers=[2, 0])
        for hook in hooks:
            hook.remove()
    assert start == 5
    assert sorted(part) == [0, 2]
    assert calls == ["f0", "g0", "f1", "g1", "f2", "g2"]  # nothing after layer 2, frame before global
    for i in part:
        assert part[i].shape == (2, 3, 5 + 2 * 3, 2 * model.config.embed_dim)
        torch.testing.assert_close(part[i], full[i], atol=0, rtol=0)
    # the frame half of layer 1 is frame block 1 applied to the global half of layer 0
    c = model.config.embed_dim
    rope = model._rope((28, 42), torch.float32, images.device)
    with torch.no_grad():
        frame_1 = model.frame_blocks[1](full[0][..., c:].reshape(6, -1, c), rope)
    torch.testing.assert_close(full[1][..., :c], frame_1.reshape(2, 3, -1, c), atol=1e-6, rtol=0)


def test_layer_resolution():
    assert VGGTAggregator(VGGTAggregatorConfig.tiny(depth=24)).resolve_layers() == (4, 11, 17, 23)
    model = _tiny(depth=3)
    assert model.resolve_layers() == (2,)  # defaults clipped to depth - 1
    assert model.resolve_layers(-1) == (2,)
    with pytest.raises(ValueError, match="layers"):
        model.resolve_layers([3])
    with pytest.raises(ValueError, match="layers"):
        model.resolve_layers([])


def test_config_variants():
    model = _tiny(num_register_tokens=2)  # DINOv2 registers follow the aggregator's count by default
    assert model.patch_start_idx == 3 and model.patch_embed.register_tokens.shape[1] == 2
    images = torch.rand(1, 2, 3, 28, 28)
    grouped = _randomize(_tiny(depth=4, aa_block_size=2))
    with torch.no_grad():
        outs, start = grouped(images, layers=(0, 3))
    assert sorted(outs) == [0, 3] and outs[3].shape == (1, 2, start + 4, 2 * grouped.config.embed_dim)
    with pytest.raises(ValueError, match="aa_block_size"):
        VGGTAggregatorConfig.tiny(depth=3, aa_block_size=2)
    with pytest.raises(ValueError, match="num_heads"):
        VGGTAggregatorConfig.tiny(num_heads=3)
    assert VGGTAggregatorConfig.preset("paper") == VGGTAggregatorConfig()


def test_first_frame_tokens_differ():
    model = _randomize(_tiny())
    images = torch.rand(1, 1, 3, 28, 28).expand(1, 3, 3, 28, 28)
    with torch.no_grad():
        tokens = model.embed_tokens(images)
    assert not torch.equal(tokens[0, :5], tokens[1, :5])
    assert torch.equal(tokens[1], tokens[2])


def test_frozen_by_default():
    model = _tiny()
    assert model.frozen and not model.training
    assert all(not p.requires_grad for p in model.parameters())
    model.train()
    assert not any(m.training for m in model.modules())
    out, _ = model(torch.rand(1, 2, 3, 28, 28))
    assert not out[2].requires_grad
    model.unfreeze().train()
    assert model.training and model.camera_token.requires_grad
    out, _ = model(torch.rand(1, 2, 3, 28, 28))
    out[2].sum().backward()
    assert model.frame_blocks[0].attn.qkv.weight.grad is not None


def test_bf16_autocast_close_to_fp32():
    model = _randomize(_tiny())
    images = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        ref, _ = model(images)
        low, _ = model(images, autocast_dtype=torch.bfloat16)
    assert torch.isfinite(low[2]).all()
    assert (low[2].float() - ref[2]).abs().max() < 0.2 * ref[2].abs().max()


def test_bad_images():
    model = _tiny()
    with pytest.raises(StemVLAInputError, match=r"\[B, S, 3, H, W\]"):
        model(torch.rand(2, 3, 28, 28))
    with pytest.raises(StemVLAInputError, match="multiples of 14"):
        model(torch.rand(1, 1, 3, 28, 30))
    bad = torch.rand(1, 1, 3, 28, 28)
    bad[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(StemVLAInputError, match="non-finite"):
        model(bad)


# --- from_pretrained --------------------------------------------------------------------------


def test_from_pretrained_pt_and_safetensors(tmp_path):
    model = _randomize(_tiny())
    cfg = model.config
    state = model.state_dict()
    full = {f"aggregator.{k}": v for k, v in state.items()}
    full["camera_head.trunk.0.weight"] = torch.zeros(3, 3)
    torch.save(full, tmp_path / "model.pt")
    (tmp_path / "st").mkdir()
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "st" / "weights.safetensors"))
    images = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        want, _ = model(images)
    for source in (tmp_path / "model.pt", tmp_path, tmp_path / "st" / "weights.safetensors", tmp_path / "st"):
        loaded = VGGTAggregator.from_pretrained(source, cfg)
        assert loaded.frozen and not loaded.training
        assert loaded._resnet_mean.device.type == "cpu"
        with torch.no_grad():
            got, _ = loaded(images)
        torch.testing.assert_close(got[2], want[2], atol=0, rtol=0)
    half = VGGTAggregator.from_pretrained(tmp_path / "model.pt", cfg, dtype=torch.bfloat16)
    assert half.camera_token.dtype == torch.bfloat16 and half._resnet_std.dtype == torch.float32
    with torch.no_grad():
        assert half(images)[0][2].dtype == torch.bfloat16


def test_from_pretrained_errors(tmp_path, monkeypatch):
    model = _tiny()
    state = {f"aggregator.{k}": v for k, v in model.state_dict().items()}
    del state["aggregator.frame_blocks.1.ls2.gamma"]
    state["aggregator.extra.weight"] = torch.zeros(1)
    torch.save(state, tmp_path / "model.pt")
    with pytest.raises(VGGTCheckpointError) as err:
        VGGTAggregator.from_pretrained(tmp_path / "model.pt", model.config)
    msg = str(err.value)
    assert "frame_blocks.1.ls2.gamma" in msg and "extra.weight" in msg and "model.pt" in msg
    with pytest.raises(VGGTCheckpointError, match="shape mismatches"):
        VGGTAggregator.from_pretrained(tmp_path / "model.pt", VGGTAggregatorConfig.tiny(embed_dim=64))
    with pytest.raises(VGGTCheckpointError, match="does not exist"):
        VGGTAggregator.from_pretrained(tmp_path / "nope.pt", model.config)

    import huggingface_hub

    def offline(*args, **kwargs):
        raise OSError("no network")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", offline)
    with pytest.raises(VGGTCheckpointError, match="facebook/VGGT-1B.*local file"):
        VGGTAggregator.from_pretrained("facebook/VGGT-1B", model.config)


def test_config_from_fixture_rejects_unsupported():
    spec = json.loads((REF_DIR / f"{FIXTURES[0]}.json").read_text())
    spec["patch_embed_vit"]["embed_dim"] = spec["aggregator_kwargs"]["embed_dim"] * 2
    with pytest.raises(ValueError, match="embed_dim"):
        VGGTAggregatorConfig.from_fixture(spec)


# --- feature encoder ---------------------------------------------------------------------------


@pytest.mark.parametrize("reduce", ["concat", "mean", "last"])
def test_feature_encoder_shapes(reduce):
    agg = _randomize(_tiny(depth=3))
    enc = VGGTFeaturesNet(agg, image_size=42, layers=(0, 2), reduce=reduce)
    frames = torch.randint(0, 256, (2, 3, 3, 128, 128), dtype=torch.uint8)
    with torch.no_grad():
        out = enc(frames)
    n_layers = 2 if reduce == "concat" else 1
    assert enc.num_tokens == 9 and enc.out_dim == 2 * agg.config.embed_dim * n_layers
    assert out.shape == (2, 3, 9, enc.out_dim)
    # each frame is its own scene: per-frame features do not depend on the other frames
    with torch.no_grad():
        single = enc(frames[1, 2])
    torch.testing.assert_close(single, out[1, 2], atol=1e-5, rtol=0)
    if reduce != "concat":
        with torch.no_grad():
            layer_out, start = agg(enc._prepare(frames[0])[:, None], layers=(0, 2))
        want = layer_out[2] if reduce == "last" else (layer_out[0] + layer_out[2]) / 2
        torch.testing.assert_close(out[0], want[:, 0, start:], atol=1e-5, rtol=0)


def test_feature_encoder_float_pool_and_chunks():
    agg = _randomize(_tiny())
    frames = torch.randint(0, 256, (5, 3, 128, 128), dtype=torch.uint8)
    enc = VGGTFeaturesNet(agg, image_size=56, pool=2, chunk_size=2)
    with torch.no_grad():
        a = enc(frames)
        b = enc(frames.float() / 255)
    assert a.shape == (5, 4, 2 * agg.config.embed_dim) and enc.grid_size == (2, 2)
    assert json.loads(json.dumps(enc.describe()))["pool"] == 2
    assert not enc.train().training and not agg.training
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    with pytest.raises(ValueError, match="pool"):
        VGGTFeaturesNet(agg, image_size=42, pool=2)
    with pytest.raises(ValueError, match="multiples of 14"):
        VGGTFeaturesNet(agg, image_size=50)
    with pytest.raises(ValueError, match="reduce"):
        VGGTFeaturesNet(agg, reduce="max")


def test_feature_encoder_bad_inputs():
    enc = VGGTFeaturesNet(_tiny(), image_size=28)
    with pytest.raises(StemVLAInputError, match="shape"):
        enc(torch.zeros(2, 4, 32, 32, dtype=torch.uint8))
    with pytest.raises(StemVLAInputError, match="dtype"):
        enc(torch.zeros(2, 3, 32, 32, dtype=torch.int32))
    with pytest.raises(StemVLAInputError, match="non-finite"):
        enc(torch.full((1, 3, 32, 32), float("nan")))
    with pytest.raises(StemVLAInputError, match=r"\[0, 1\]"):
        enc(torch.full((1, 3, 32, 32), 255.0))


def test_vggt_features_tensordict():
    enc = VGGTFeaturesNet(_tiny(), image_size=28, reduce="last")
    module = VGGTFeatures(enc)
    assert module.in_keys == [keys.HISTORY_IMAGE] and module.out_keys == [keys.HISTORY_GEOMETRY]
    td = TensorDict({keys.HISTORY_IMAGE: torch.zeros(2, 4, 3, 64, 64, dtype=torch.uint8)}, batch_size=[2])
    with torch.no_grad():
        out = module(td)
    assert out[keys.HISTORY_GEOMETRY].shape == (2, 4, enc.num_tokens, enc.out_dim)
    with pytest.raises(StemVLAInputError, match="missing input key.*history"):
        module(TensorDict({"other": torch.zeros(2)}, batch_size=[2]))
    td_bad = TensorDict({keys.HISTORY_IMAGE: torch.zeros(2, 4, 1, 64, 64, dtype=torch.uint8)}, batch_size=[2])
    with pytest.raises(StemVLAInputError, match="history.*shape"):
        module(td_bad)
    custom = VGGTFeatures(enc, in_key=("observation", "image"), out_key=("obs", "feat"))
    td = TensorDict({("observation", "image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8)}, batch_size=[2])
    with torch.no_grad():
        assert custom(td)["obs", "feat"].shape == (2, enc.num_tokens, enc.out_dim)


def test_rope_positions_layout():
    pos = rope_positions(2, 3, num_special=5)
    assert pos.shape == (11, 2) and pos[:5].eq(0).all()
    assert pos[5:].tolist() == [[y, x] for y in range(1, 3) for x in range(1, 4)]
    assert math.isclose(VGGTAggregatorConfig().rope_freq, 100.0)
