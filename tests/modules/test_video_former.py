"""VideoFormerNet: shapes, per-frame latents, temporal mixing, padding masks, keys and errors."""

from __future__ import annotations

import argparse

import pytest
import torch
from tensordict import TensorDict

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.modules.video_former import TemporalAttention, VideoFormer, VideoFormerConfig, VideoFormerNet

CFG = VideoFormerConfig(in_dim=12, dim=16, depth=2, heads=2, dim_head=8, latents_per_frame=3, max_frames=5)
T, P = 4, 6


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def former() -> VideoFormerNet:
    return VideoFormerNet(CFG).eval()


class TestVideoFormerNet:
    @pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
    def test_shapes(self, former, batch):
        out = former(torch.randn(*batch, T, P, CFG.in_dim))
        assert out.shape == (*batch, T * 3, 16)
        assert former.num_tokens(T) == T * 3

    def test_fewer_frames_than_max(self, former):
        assert former(torch.randn(2, 1, P, CFG.in_dim)).shape == (2, 3, 16)

    def test_temporal_attention_mixes_frames(self, former):
        x = torch.randn(1, T, P, CFG.in_dim)
        y = x.clone()
        y[:, 0] += 1.0
        out_x, out_y = former(x).view(T, 3, 16), former(y).view(T, 3, 16)
        assert not torch.allclose(out_x[-1], out_y[-1])  # frame 0 reaches frame T-1 through time

    def test_padded_frames_do_not_affect_outputs(self, former):
        x = torch.randn(2, T, P, CFG.in_dim)
        mask = torch.tensor([[False, False, True, True], [True, True, True, True]])
        y = x.clone()
        y[0, :2] = torch.randn(2, P, CFG.in_dim) * 10  # change only padded frames' content
        out_x, out_y = former(x, mask), former(y, mask)
        torch.testing.assert_close(out_x, out_y)
        # ... and the mask matters: without it, those frames change the real frames' tokens.
        assert not torch.allclose(former(x)[0, 6:], former(y)[0, 6:])

    def test_all_real_mask_equals_no_mask(self, former):
        x = torch.randn(1, T, P, CFG.in_dim)
        full = torch.ones(1, T, dtype=torch.bool)
        torch.testing.assert_close(former(x, full), former(x))

    def test_all_padded_is_finite(self, former):
        out = former(torch.randn(2, T, P, CFG.in_dim), torch.zeros(2, T, dtype=torch.bool))
        assert torch.isfinite(out).all()

    def test_temporal_attention_key_mask(self):
        attn = TemporalAttention(16, heads=2, dim_head=8)
        x = torch.randn(3, 5, 16)
        mask = torch.tensor([True, True, False, True, False]).expand(3, 5)
        y = x.clone()
        y[:, [2, 4]] = 50.0
        out_x, out_y = attn(x, mask), attn(y, mask)
        torch.testing.assert_close(out_x[:, mask[0]], out_y[:, mask[0]])

    def test_gradients_reach_all_parameters(self):
        vf = VideoFormerNet(CFG)
        vf(torch.randn(2, T, P, CFG.in_dim)).sum().backward()
        assert all(p.grad is not None for p in vf.parameters())
        unused = vf.latents.grad[T:]  # latents of frame indices beyond T get no gradient signal
        assert torch.count_nonzero(unused) == 0

    def test_bad_inputs(self, former):
        with pytest.raises(StemVLAInputError, match=r"'features'.*\[\.\.\., \*, \*, 12\]"):
            former(torch.randn(2, T, P, 11))
        with pytest.raises(StemVLAInputError, match="max_frames=5"):
            former(torch.randn(2, 6, P, CFG.in_dim))
        with pytest.raises(StemVLAInputError, match="'mask'.*torch.bool"):
            former(torch.randn(2, T, P, CFG.in_dim), torch.ones(2, T))


class TestVideoFormer:
    @pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
    def test_keys_and_shapes(self, batch):
        mod = VideoFormer(CFG)
        assert mod.in_keys == [keys.HISTORY_GEOMETRY, keys.HISTORY_MASK]
        assert mod.out_keys == [keys.TOKENS_HISTORY]
        td = TensorDict(
            {
                keys.HISTORY_GEOMETRY: torch.randn(*batch, T, P, CFG.in_dim),
                keys.HISTORY_MASK: torch.ones(*batch, T, dtype=torch.bool),
            },
            batch,
        )
        assert mod(td)[keys.TOKENS_HISTORY].shape == (*batch, T * 3, 16)

    def test_bad_inputs_name_the_key(self):
        mod = VideoFormer(CFG)
        with pytest.raises(StemVLAInputError, match="missing input key.*'geometry'"):
            mod(TensorDict(batch_size=[2]))
        nan = torch.randn(2, T, P, CFG.in_dim)
        nan[0, 1, 2, 3] = float("nan")
        with pytest.raises(StemVLAInputError, match="'geometry'.*non-finite"):
            mod(TensorDict({keys.HISTORY_GEOMETRY: nan}, [2]))
        with pytest.raises(StemVLAInputError, match="'geometry'.*floating"):
            mod(TensorDict({keys.HISTORY_GEOMETRY: torch.zeros(2, T, P, CFG.in_dim, dtype=torch.long)}, [2]))
        td = TensorDict(
            {
                keys.HISTORY_GEOMETRY: torch.randn(2, T, P, CFG.in_dim),
                keys.HISTORY_MASK: torch.ones(2, T + 1),
            },
            [2],
        )
        with pytest.raises(StemVLAInputError, match=r"'mask'.*\[\.\.\., 4\].*\[2, 5\]"):
            mod(td)
        td[keys.HISTORY_MASK] = torch.ones(2, T)
        with pytest.raises(StemVLAInputError, match="'mask'.*torch.bool.*got torch.float32"):
            mod(td)
        free = TensorDict(  # no batch size, so a mask with other leading dims can be stored
            {
                keys.HISTORY_GEOMETRY: torch.randn(2, T, P, CFG.in_dim),
                keys.HISTORY_MASK: torch.ones(3, T).bool(),
            }
        )
        with pytest.raises(StemVLAInputError, match=r"'mask'.*\[2, 4\].*\[3, 4\]"):
            mod(free)


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
