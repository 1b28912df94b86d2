"""HistoryEncoder: raw frames vs cached features, frozen feature encoder, masks, keys and errors."""

from __future__ import annotations

import argparse
import importlib.util

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.history_encoder import HistoryEncoder
from stemvla.modules.video_former import VideoFormerConfig

T, H, W, PATCH, CG = 3, 16, 16, 8, 10
CFG = VideoFormerConfig(in_dim=CG, dim=16, depth=1, heads=2, dim_head=8, latents_per_frame=2, max_frames=4)

_has_vggt = importlib.util.find_spec("stemvla.modules.vggt") is not None


class ConvFeatures(nn.Module):
    """Stand-in for VGGTFeaturesNet: a patchify conv, ``[N, 3, H, W]`` -> ``[N, P, CG]``."""

    out_dim = CG
    num_tokens = (H // PATCH) * (W // PATCH)

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, CG, kernel_size=PATCH, stride=PATCH)
        self.dropout = nn.Dropout(0.5)  # makes train/eval mode observable
        self.calls = 0

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames
        return self.dropout(self.conv(x).flatten(2).transpose(1, 2))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _frames(batch: tuple[int, ...], t: int = T) -> torch.Tensor:
    return torch.randint(0, 256, (*batch, t, 3, H, W), dtype=torch.uint8)


class TestHistoryEncoder:
    @pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
    def test_keys_and_shapes(self, batch):
        enc = HistoryEncoder(CFG, ConvFeatures())
        assert enc.in_keys == [keys.HISTORY_IMAGE, keys.HISTORY_GEOMETRY, keys.HISTORY_MASK]
        assert enc.out_keys == [keys.TOKENS_HISTORY]
        out = enc(TensorDict({keys.HISTORY_IMAGE: _frames(batch)}, batch))[keys.TOKENS_HISTORY]
        assert out.shape == (*batch, T * 2, 16)

    def test_raw_frames_equal_cached_features(self):
        enc = HistoryEncoder(CFG, ConvFeatures(), frames_per_chunk=4).train()
        frames = _frames((2,))
        mask = torch.tensor([[False, True, True], [True, True, True]])
        features = enc.net.encode_frames(frames)
        assert features.shape == (2, T, ConvFeatures.num_tokens, CG)
        raw = enc(TensorDict({keys.HISTORY_IMAGE: frames, keys.HISTORY_MASK: mask}, [2]))
        cache_only = HistoryEncoder(enc.net.video_former)
        assert cache_only.in_keys == [keys.HISTORY_GEOMETRY, keys.HISTORY_MASK]
        cached = cache_only(TensorDict({keys.HISTORY_GEOMETRY: features, keys.HISTORY_MASK: mask}, [2]))
        torch.testing.assert_close(raw[keys.TOKENS_HISTORY], cached[keys.TOKENS_HISTORY])

    def test_cache_wins_over_frames(self):
        feat_enc = ConvFeatures()
        enc = HistoryEncoder(CFG, feat_enc)
        frames = _frames((2,))
        features = enc.net.encode_frames(frames)
        calls = feat_enc.calls
        td = TensorDict({keys.HISTORY_IMAGE: torch.zeros_like(frames), keys.HISTORY_GEOMETRY: features}, [2])
        out = enc(td)[keys.TOKENS_HISTORY]
        assert feat_enc.calls == calls  # the frozen pass was skipped
        ref = enc(TensorDict({keys.HISTORY_IMAGE: frames}, [2]))[keys.TOKENS_HISTORY]
        torch.testing.assert_close(out, ref)

    def test_feature_encoder_frozen_in_eval_without_grads(self):
        enc = HistoryEncoder(CFG, ConvFeatures())
        enc.train()
        assert not enc.feature_encoder.training and enc.net.video_former.training
        assert not any(p.requires_grad for p in enc.feature_encoder.parameters())
        enc(TensorDict({keys.HISTORY_IMAGE: _frames((2,))}, [2]))[keys.TOKENS_HISTORY].sum().backward()
        assert all(p.grad is None for p in enc.feature_encoder.parameters())
        assert all(p.grad is not None for p in enc.net.video_former.parameters())

    def test_unfrozen_feature_encoder_trains(self):
        enc = HistoryEncoder(CFG, ConvFeatures(), freeze_feature_encoder=False).train()
        assert enc.feature_encoder.training
        enc(TensorDict({keys.HISTORY_IMAGE: _frames((2,))}, [2]))[keys.TOKENS_HISTORY].sum().backward()
        assert enc.feature_encoder.conv.weight.grad is not None

    def test_padded_frames_ignored(self):
        enc = HistoryEncoder(CFG, ConvFeatures())
        frames = _frames((1,))
        other = frames.clone()
        other[:, 0] = 255 - other[:, 0]
        mask = torch.tensor([[False, True, True]])
        out = [
            enc(TensorDict({keys.HISTORY_IMAGE: f, keys.HISTORY_MASK: mask}, [1])) for f in (frames, other)
        ]
        torch.testing.assert_close(out[0][keys.TOKENS_HISTORY], out[1][keys.TOKENS_HISTORY])

    def test_out_dim_mismatch(self):
        with pytest.raises(ValueError, match="out_dim=10 does not match VideoFormer in_dim=11"):
            HistoryEncoder(VideoFormerConfig(in_dim=11, dim=16, depth=1, heads=2, dim_head=8), ConvFeatures())

    def test_cache_only_needs_geometry(self):
        enc = HistoryEncoder(CFG)
        with pytest.raises(
            StemVLAInputError, match=r"missing input key \('history', 'geometry'\).*no feature_encoder"
        ):
            enc(TensorDict({keys.HISTORY_IMAGE: _frames((2,))}, [2]))

    def test_bad_inputs_name_the_key(self):
        enc = HistoryEncoder(CFG, ConvFeatures())
        with pytest.raises(StemVLAInputError, match=r"missing input key \('history', 'image'\)"):
            enc(TensorDict(batch_size=[2]))
        with pytest.raises(
            StemVLAInputError, match=r"\('history', 'image'\).*\[\.\.\., \*, 3, \*, \*\].*\[2, 4, 16, 16\]"
        ):
            enc(TensorDict({keys.HISTORY_IMAGE: torch.zeros(2, 4, H, W, dtype=torch.uint8)}, [2]))
        with pytest.raises(StemVLAInputError, match=r"\('history', 'image'\).*got torch.int32"):
            enc(TensorDict({keys.HISTORY_IMAGE: torch.zeros(2, T, 3, H, W, dtype=torch.int32)}, [2]))
        with pytest.raises(StemVLAInputError, match=r"\('history', 'geometry'\).*\[\.\.\., \*, \*, 10\]"):
            enc(TensorDict({keys.HISTORY_GEOMETRY: torch.zeros(2, T, 4, 9)}, [2]))
        nan = torch.zeros(2, T, 4, CG)
        nan[..., 0] = float("nan")
        with pytest.raises(StemVLAInputError, match=r"\('history', 'geometry'\).*non-finite"):
            enc(TensorDict({keys.HISTORY_GEOMETRY: nan}, [2]))
        td = TensorDict({keys.HISTORY_IMAGE: _frames((2,)), keys.HISTORY_MASK: torch.ones(2, T)}, [2])
        with pytest.raises(StemVLAInputError, match=r"\('history', 'mask'\).*torch.bool"):
            enc(td)


@pytest.mark.skipif(not _has_vggt, reason="stemvla.modules.vggt not available")
class TestHistoryEncoderVGGT:
    def test_tiny_vggt_raw_equals_cached(self):
        from stemvla.modules.vggt import VGGTAggregator, VGGTAggregatorConfig, VGGTFeaturesNet

        vggt = VGGTFeaturesNet(VGGTAggregator(VGGTAggregatorConfig.tiny()), image_size=28)
        cfg = VideoFormerConfig(
            in_dim=vggt.out_dim, dim=16, depth=1, heads=2, dim_head=8, latents_per_frame=2, max_frames=4
        )
        enc = HistoryEncoder(cfg, vggt).train()
        assert not vggt.training and not any(p.requires_grad for p in vggt.parameters())
        frames = torch.randint(0, 256, (2, 2, 3, 32, 32), dtype=torch.uint8)
        raw = enc(TensorDict({keys.HISTORY_IMAGE: frames}, [2]))[keys.TOKENS_HISTORY]
        assert raw.shape == (2, 2 * 2, 16)
        features = enc.net.encode_frames(frames)
        assert features.shape == (2, 2, vggt.num_tokens, vggt.out_dim)
        cached = HistoryEncoder(enc.net.video_former)(TensorDict({keys.HISTORY_GEOMETRY: features}, [2]))
        torch.testing.assert_close(raw, cached[keys.TOKENS_HISTORY])


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
