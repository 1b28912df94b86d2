import itertools

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from stemvla import keys
from stemvla.data.augment import RandomShift, random_shift


def _offset(padded: torch.Tensor, crop: torch.Tensor, pad: int) -> tuple[int, int] | None:
    size = crop.shape[-1]
    for dy, dx in itertools.product(range(2 * pad + 1), repeat=2):
        if torch.equal(padded[..., dy : dy + size, dx : dx + size], crop):
            return dy, dx
    return None


def test_each_sample_is_a_crop_of_its_padded_image_with_one_shift_per_window():
    gen = torch.Generator().manual_seed(3)
    x = torch.randint(0, 256, (6, 3, 3, 12, 12), dtype=torch.uint8)  # [B, T, C, H, W]
    y = random_shift(x, 2, gen)
    assert y.shape == x.shape and y.dtype == torch.uint8
    padded = F.pad(x.reshape(6, -1, 12, 12).float(), (2, 2, 2, 2), mode="replicate")
    offsets = [_offset(padded[b], y[b].reshape(-1, 12, 12).float(), 2) for b in range(6)]
    assert all(o is not None for o in offsets)  # every frame of a window moved by the same offset
    assert len(set(offsets)) > 1  # samples get different shifts


def test_transform_shifts_camera_keys_only_and_is_seeded():
    td = TensorDict(
        {
            keys.IMAGE: torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8),
            keys.WRIST_IMAGE: torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8),
            keys.STATE: torch.randn(4, 8),
        },
        batch_size=[4],
    )
    a = RandomShift(pad=4, seed=1)(td.clone())
    b = RandomShift(pad=4, seed=1)(td.clone())
    assert torch.equal(a[keys.IMAGE], b[keys.IMAGE])
    assert not torch.equal(a[keys.IMAGE], td[keys.IMAGE])
    assert torch.equal(a[keys.STATE], td[keys.STATE])
    assert torch.equal(RandomShift(pad=0)(td.clone())[keys.IMAGE], td[keys.IMAGE])


def test_bad_arguments_name_the_value():
    with pytest.raises(ValueError, match="pad must be >= 0"):
        RandomShift(pad=-1)
    with pytest.raises(ValueError, match=r"expected images \[B, ..., C, H, W\]"):
        random_shift(torch.zeros(3, 8, 8), 2)
