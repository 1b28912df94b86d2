"""Resampler, image (MAE ViT), text (CLIP) and state encoders: keys, shapes, freezing, loading, errors."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict
from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.image_encoder import ImageEncoder, ImageEncoderConfig
from stemvla.modules.resampler import PerceiverResampler, PerceiverResamplerConfig, PerceiverResamplerNet
from stemvla.modules.state_encoder import StateEncoder, StateEncoderConfig
from stemvla.modules.text_encoder import ByteTokenizer, TextEncoder, TextEncoderConfig

BATCH_SHAPES = [(), (2,), (2, 3)]

TINY_IMAGE = ImageEncoderConfig(
    out_dim=24,
    image_size=32,
    patch_size=8,
    hidden_size=32,
    num_layers=1,
    num_heads=2,
    intermediate_size=64,
    num_latents=4,
    resampler_depth=1,
    resampler_heads=2,
    resampler_dim_head=16,
)
TINY_TEXT = TextEncoderConfig(out_dim=24, hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64)
TINY_STATE = StateEncoderConfig(out_dim=24, token_dim=16, heads=2, mlp_hidden=32)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _images(batch: tuple[int, ...], size: int = 40) -> torch.Tensor:
    return torch.randint(0, 256, (*batch, 3, size, size), dtype=torch.uint8)


def _image_td(batch: tuple[int, ...]) -> TensorDict:
    return TensorDict({keys.IMAGE: _images(batch), keys.WRIST_IMAGE: _images(batch)}, batch_size=batch)


def _strings_td(batch: tuple[int, ...]) -> TensorDict:
    td = TensorDict(batch_size=batch)
    n = torch.Size(batch).numel()
    words = [f"put the bowl number {i} on the plate" for i in range(n)]
    if not batch:
        td.set(keys.INSTRUCTION, NonTensorData(words[0]))
    else:
        td.set(keys.INSTRUCTION, NonTensorStack.from_list(_nest(words, batch)))
    return td


def _nest(flat: list[str], shape: tuple[int, ...]) -> list:
    if len(shape) == 1:
        return flat
    step = len(flat) // shape[0]
    return [_nest(flat[i * step : (i + 1) * step], shape[1:]) for i in range(shape[0])]


def _tiny_clip_tokenizer() -> CLIPTokenizer:
    """A real CLIP BPE tokenizer over single letters (54 ids), built without any download."""
    letters = "abcdefghijklmnopqrstuvwxyz"
    vocab = {c: i for i, c in enumerate(letters)}
    vocab.update({c + "</w>": len(vocab) + i for i, c in enumerate(letters)})
    vocab.update({"<|startoftext|>": len(vocab), "<|endoftext|>": len(vocab) + 1})
    return CLIPTokenizer(vocab=vocab, merges=[])


class TestPerceiverResampler:
    @pytest.mark.parametrize("batch", BATCH_SHAPES)
    def test_shapes(self, batch):
        cfg = PerceiverResamplerConfig(dim=16, depth=2, num_latents=3, heads=2, dim_head=8)
        out = PerceiverResamplerNet(cfg)(torch.randn(*batch, 10, 16))
        assert out.shape == (*batch, 3, 16)

    def test_mask_hides_tokens(self):
        cfg = PerceiverResamplerConfig(dim=16, depth=2, num_latents=3, heads=2, dim_head=8)
        res = PerceiverResamplerNet(cfg)
        x = torch.randn(2, 10, 16)
        mask = torch.ones(2, 10, dtype=torch.bool)
        mask[:, 7:] = False
        y = x.clone()
        y[:, 7:] = 100.0
        torch.testing.assert_close(res(x, mask), res(y, mask))
        torch.testing.assert_close(res(x, mask), res(x[:, :7]))

    def test_module_keys(self):
        cfg = PerceiverResamplerConfig(dim=16, depth=1, num_latents=3, heads=2, dim_head=8)
        mod = PerceiverResampler(cfg, in_key=("a", "x"), out_key="y")
        assert mod.in_keys == [("a", "x")] and mod.out_keys == ["y"]
        td = mod(TensorDict({("a", "x"): torch.randn(2, 5, 16)}, [2]))
        assert td["y"].shape == (2, 3, 16)
        with pytest.raises(StemVLAInputError, match=r"\('a', 'x'\).*\[\.\.\., \*, 16\]"):
            mod(TensorDict({("a", "x"): torch.randn(2, 5, 15)}, [2]))


class TestImageEncoder:
    @pytest.mark.parametrize("batch", BATCH_SHAPES)
    def test_keys_and_shapes(self, batch):
        enc = ImageEncoder.from_config(TINY_IMAGE)
        assert enc.in_keys == [keys.IMAGE, keys.WRIST_IMAGE] and enc.out_keys == [keys.TOKENS_IMAGE]
        out = enc(_image_td(batch))[keys.TOKENS_IMAGE]
        assert enc.num_tokens == 2 * (4 + 1)
        assert out.shape == (*batch, 10, 24)

    def test_no_wrist_no_cls_and_custom_keys(self):
        enc = ImageEncoder.from_config(
            TINY_IMAGE, use_wrist=False, use_cls=False, image_key="rgb", out_key="tok"
        )
        assert enc.in_keys == ["rgb"]
        td = enc(TensorDict({"rgb": _images((2,))}, [2]))
        assert td["tok"].shape == (2, 4, 24)

    def test_patch_order_is_raster(self):
        # With zero ViT layers the output is LayerNorm(patch_embed + pos): compare against it directly.
        enc = ImageEncoder.from_config(TINY_IMAGE, num_layers=0, trainable=False)
        pixels = torch.randn(2, 3, 32, 32)
        emb = enc.net.vit.embeddings
        expected = enc.net.vit.layernorm(emb.patch_embeddings(pixels) + emb.position_embeddings[:, 1:])
        torch.testing.assert_close(enc.net.vit_tokens(pixels)[:, 1:], expected)

    def test_preprocess_resizes_and_normalizes(self):
        enc = ImageEncoder.from_config(TINY_IMAGE)
        white = torch.full((1, 3, 50, 70), 255, dtype=torch.uint8)
        x = enc.net.preprocess(white)
        assert x.shape == (1, 3, 32, 32)
        mean, std = torch.tensor(TINY_IMAGE.image_mean), torch.tensor(TINY_IMAGE.image_std)
        torch.testing.assert_close(x[0, :, 0, 0], (1 - mean) / std)
        torch.testing.assert_close(enc.net.preprocess(white.float() / 255), x)

    def test_random_init_trainable_by_default(self):
        enc = ImageEncoder.from_config(TINY_IMAGE)
        enc(_image_td((2,)))[keys.TOKENS_IMAGE].sum().backward()
        assert all(p.grad is not None for p in enc.net.vit.parameters() if p.requires_grad)
        assert any(p.requires_grad for p in enc.net.vit.parameters())

    def test_pretrained_roundtrip_frozen(self, tmp_path):
        ref = ImageEncoder.from_config(TINY_IMAGE, trainable=False)
        ref.net.vit.save_pretrained(tmp_path / "mae")
        enc = ImageEncoder.from_pretrained(str(tmp_path / "mae"), TINY_IMAGE, hidden_size=999)
        assert enc.config.pretrained == str(tmp_path / "mae")
        assert enc.net.vit.config.hidden_size == 32  # sizes come from the checkpoint
        # Share the trainable (non-ViT) weights, keep the ViT that was loaded from disk.
        own = {k: v for k, v in ref.state_dict().items() if not k.startswith("net.vit.")}
        missing, unexpected = enc.load_state_dict(own, strict=False)
        assert not unexpected and all(k.startswith("net.vit.") for k in missing)
        td = _image_td((2,))
        torch.testing.assert_close(enc(td.clone())[keys.TOKENS_IMAGE], ref(td.clone())[keys.TOKENS_IMAGE])
        # Frozen: no grads for the ViT, eval mode kept under train(), resampler still learns.
        assert not any(p.requires_grad for p in enc.net.vit.parameters())
        enc.train()
        assert not enc.net.vit.training and enc.net.resampler.training
        enc(td.clone())[keys.TOKENS_IMAGE].sum().backward()
        assert all(p.grad is None for p in enc.net.vit.parameters())
        assert all(p.grad is not None for p in enc.net.resampler.parameters())

    def test_bad_inputs_name_the_key(self):
        enc = ImageEncoder.from_config(TINY_IMAGE)
        td = _image_td((2,))
        del td[keys.WRIST_IMAGE]
        with pytest.raises(StemVLAInputError, match="missing input key.*wrist_image"):
            enc(td)
        bad_shape = _image_td((2,)).set(keys.IMAGE, torch.zeros(2, 4, 40, 40, dtype=torch.uint8))
        with pytest.raises(StemVLAInputError, match=r"'image'.*\[\.\.\., 3, \*, \*\].*\[2, 4, 40, 40\]"):
            enc(bad_shape)
        bad_dtype = _image_td((2,)).set(keys.IMAGE, torch.zeros(2, 3, 40, 40, dtype=torch.int64))
        with pytest.raises(StemVLAInputError, match="'image'.*torch.uint8.*got torch.int64"):
            enc(bad_dtype)
        nan = _image_td((2,)).set(keys.WRIST_IMAGE, torch.full((2, 3, 40, 40), float("nan")))
        with pytest.raises(StemVLAInputError, match="wrist_image.*non-finite"):
            enc(nan)
        mismatch = TensorDict({keys.IMAGE: _images((2,)), keys.WRIST_IMAGE: _images((3,))})
        with pytest.raises(StemVLAInputError, match="wrist_image.*leading dims"):
            enc(mismatch)


class TestTextEncoder:
    def test_byte_tokenizer(self):
        tok = ByteTokenizer(max_length=6)
        out = tok(["héllo world", "a"])
        ids, mask = out["input_ids"], out["attention_mask"]
        assert ids.shape == (2, 6)
        assert ids[0, 0] == tok.bos_token_id and ids[0, -1] == tok.eos_token_id
        assert ids[1].tolist() == [257, 97, 258, 256, 256, 256]
        assert mask[1].tolist() == [1, 1, 1, 0, 0, 0]
        assert tok("a", padding="max_length")["input_ids"].shape == (1, 6)

    @pytest.mark.parametrize("batch", BATCH_SHAPES)
    def test_keys_and_shapes(self, batch):
        enc = TextEncoder.from_config(TINY_TEXT)
        assert enc.in_keys == [keys.INSTRUCTION, keys.TEXT_EMBEDDING] and enc.out_keys == [keys.TOKENS_TEXT]
        out = enc(_strings_td(batch))[keys.TOKENS_TEXT]
        assert out.shape == (*batch, 1, 24)

    def test_single_string_broadcast(self):
        enc = TextEncoder.from_config(TINY_TEXT)
        td = TensorDict(batch_size=[2, 3])
        td[keys.INSTRUCTION] = "open the drawer"
        out = enc(td)[keys.TOKENS_TEXT]
        assert out.shape == (2, 3, 1, 24)
        torch.testing.assert_close(out[0, 0], out[1, 2])

    def test_pools_at_eos_and_ignores_padding(self):
        enc = TextEncoder.from_config(TINY_TEXT, trainable=False)
        net = enc.net
        assert net.clip.config.eos_token_id == ByteTokenizer.eos_token_id
        alone = net.embed(["go"])
        padded = net.embed(["go", "a much longer instruction to force padding"])[:1]
        torch.testing.assert_close(alone, padded)
        batch = net.tokenizer(["go"])
        hidden = net.clip(**batch).last_hidden_state
        torch.testing.assert_close(alone[0], hidden[0, 3])  # [BOS, g, o, EOS]

    def test_cache_hit_when_frozen(self):
        enc = TextEncoder.from_config(TINY_TEXT, trainable=False)
        first = enc(_strings_td((2,)))[keys.TOKENS_TEXT]
        assert (enc.net.cache_hits, enc.net.cache_misses) == (0, 2)
        second = enc(_strings_td((2,)))[keys.TOKENS_TEXT]
        assert (enc.net.cache_hits, enc.net.cache_misses) == (2, 2)
        torch.testing.assert_close(first, second)
        enc.net.clear_cache()
        torch.testing.assert_close(enc(_strings_td((2,)))[keys.TOKENS_TEXT], first)

    def test_cache_is_bounded_and_off_when_trainable(self):
        enc = TextEncoder.from_config(TINY_TEXT, trainable=False, cache_size=2)
        enc.net.embed(["a", "b", "c"])
        assert list(enc.net._cache) == ["b", "c"]
        trainable = TextEncoder.from_config(TINY_TEXT)
        trainable.net.embed(["a"])
        assert not trainable.net._cache

    def test_precomputed_embedding_skips_clip(self, monkeypatch):
        enc = TextEncoder.from_config(TINY_TEXT, trainable=False)
        emb = enc.net.embed(["stack the blocks"] * 2)
        monkeypatch.setattr(enc.net, "clip", None)
        td = _strings_td((2,)).set(keys.TEXT_EMBEDDING, emb)
        out = enc(td)[keys.TOKENS_TEXT]
        assert out.shape == (2, 1, 24)
        torch.testing.assert_close(out, enc.net.project(emb))

    def test_frozen_no_grads_and_eval(self):
        enc = TextEncoder.from_config(TINY_TEXT, trainable=False)
        enc.train()
        assert not enc.net.clip.training and enc.net.proj.training
        enc(_strings_td((2,)))[keys.TOKENS_TEXT].sum().backward()
        assert all(p.grad is None and not p.requires_grad for p in enc.net.clip.parameters())
        assert enc.net.proj.weight.grad is not None

    def test_pretrained_roundtrip(self, tmp_path):
        tokenizer = _tiny_clip_tokenizer()
        clip = CLIPTextModel(
            CLIPTextConfig(
                vocab_size=len(tokenizer),
                hidden_size=32,
                intermediate_size=64,
                num_hidden_layers=1,
                num_attention_heads=2,
                max_position_embeddings=32,
                bos_token_id=tokenizer.bos_token_id,
                eos_token_id=tokenizer.eos_token_id,
                pad_token_id=tokenizer.pad_token_id,
            )
        )
        clip.save_pretrained(tmp_path / "clip")
        tokenizer.save_pretrained(tmp_path / "clip")
        enc = TextEncoder.from_pretrained(str(tmp_path / "clip"), TINY_TEXT)
        assert isinstance(enc.net.tokenizer, CLIPTokenizer) and not enc.net.trainable
        assert enc.net.max_length == 32
        texts = ["pick up the bowl", "open the top drawer"]
        with torch.no_grad():
            expected = clip.eval()(**tokenizer(texts, padding=True, return_tensors="pt")).pooler_output
        torch.testing.assert_close(enc.net.embed(texts), expected)

    def test_random_init_follows_given_tokenizer(self):
        tokenizer = _tiny_clip_tokenizer()
        enc = TextEncoder.from_config(TINY_TEXT, tokenizer=tokenizer)
        assert enc.net.clip.config.eos_token_id == tokenizer.eos_token_id
        assert enc(_strings_td((2,)))[keys.TOKENS_TEXT].shape == (2, 1, 24)
        with pytest.raises(ValueError, match="vocab_size must be >= 259"):
            TextEncoder.from_config(TINY_TEXT, vocab_size=100)

    def test_bad_inputs_name_the_key(self):
        enc = TextEncoder.from_config(TINY_TEXT)
        with pytest.raises(StemVLAInputError, match="missing input key.*language_instruction"):
            enc(TensorDict(batch_size=[2]))
        td = TensorDict(batch_size=[2])
        td.set(keys.INSTRUCTION, NonTensorStack.from_list([1, 2]))
        with pytest.raises(StemVLAInputError, match="language_instruction.*str"):
            enc(td)
        wrong = _strings_td((2,)).set(keys.TEXT_EMBEDDING, torch.zeros(2, 31))
        with pytest.raises(StemVLAInputError, match=r"\('text', 'embedding'\).*\[\.\.\., 32\].*\[2, 31\]"):
            enc(wrong)
        ints = _strings_td((2,)).set(keys.TEXT_EMBEDDING, torch.zeros(2, 32, dtype=torch.long))
        with pytest.raises(StemVLAInputError, match="embedding.*floating"):
            enc(ints)
        nan = _strings_td((2,)).set(keys.TEXT_EMBEDDING, torch.full((2, 32), float("nan")))
        with pytest.raises(StemVLAInputError, match="embedding.*non-finite"):
            enc(nan)


class TestStateEncoder:
    @pytest.mark.parametrize("batch", BATCH_SHAPES)
    def test_keys_and_shapes(self, batch):
        enc = StateEncoder(TINY_STATE)
        assert enc.in_keys == [keys.STATE] and enc.out_keys == [keys.TOKENS_STATE]
        out = enc(TensorDict({keys.STATE: torch.randn(*batch, 8)}, batch))[keys.TOKENS_STATE]
        assert out.shape == (*batch, 1, 24)

    def test_trains_and_uses_every_dimension(self):
        enc = StateEncoder(TINY_STATE)
        state = torch.randn(4, 8, requires_grad=True)
        enc.net(state).sum().backward()
        assert (state.grad.abs() > 0).all()
        assert all(p.grad is not None for p in enc.parameters())

    def test_normalization(self):
        enc = StateEncoder(TINY_STATE)
        state = torch.randn(3, 8)
        mean, std = torch.randn(8), torch.rand(8) + 0.5
        ref = enc.net((state - mean) / std)
        enc.net.set_normalization(mean, std)
        torch.testing.assert_close(enc.net(state), ref)
        assert "net.state_mean" in enc.state_dict()

    def test_bad_inputs_name_the_key(self):
        enc = StateEncoder(TINY_STATE)
        with pytest.raises(StemVLAInputError, match="missing input key.*'state'"):
            enc(TensorDict(batch_size=[2]))
        with pytest.raises(StemVLAInputError, match=r"'state'.*\[\.\.\., 8\].*\[2, 7\]"):
            enc(TensorDict({keys.STATE: torch.zeros(2, 7)}, [2]))
        with pytest.raises(StemVLAInputError, match="'state'.*floating"):
            enc(TensorDict({keys.STATE: torch.zeros(2, 8, dtype=torch.long)}, [2]))
        nan = torch.zeros(2, 8)
        nan[1, 3] = float("nan")
        with pytest.raises(StemVLAInputError, match="'state'.*non-finite"):
            enc(TensorDict({keys.STATE: nan}, [2]))

    def test_custom_keys(self):
        enc = StateEncoder(dataclasses.replace(TINY_STATE, state_dim=3), state_key="s", out_key=("t", "s"))
        assert enc(TensorDict({"s": torch.zeros(3)}))[("t", "s")].shape == (1, 24)


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
