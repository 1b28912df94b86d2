"""Training-time image augmentation for sampled batches: per-sample random shift (DrQ / Diffusion Policy).

With tens of demonstrations a from-scratch image encoder memorises pixel positions; shifting each
sampled image by a few pixels (replicate-padded, then cropped back to its size) is the augmentation
that made pixel BC work at small data in DrQ (Kostrikov et al. 2020) and Diffusion Policy (random
crop). torchrl's ``Crop``/``CenterCrop`` are deterministic and torchvision's ``RandomCrop`` draws one
crop for a whole batch, so the per-sample gather is written here (two gathers, uint8 in, uint8 out).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from stemvla import keys
    >>> t = RandomShift(pad=4, in_keys=[keys.IMAGE], seed=0)
    >>> td = TensorDict({keys.IMAGE: torch.zeros(2, 3, 16, 16, dtype=torch.uint8)}, batch_size=[2])
    >>> t(td)[keys.IMAGE].shape
    torch.Size([2, 3, 16, 16])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from stemvla import keys


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Shift each image of ``images [..., C, H, W]`` by up to ``pad`` pixels (edge pixels repeat).

    All images sharing the leading index ``images[b]`` (e.g. the frames of one history window) get the
    same shift, so motion between them is preserved.

    Example:
        >>> x = torch.arange(16.0).view(1, 1, 4, 4)
        >>> random_shift(x, 0).equal(x)
        True
    """
    if pad == 0:
        return images
    if images.dim() < 4:
        raise ValueError(f"random_shift: expected images [B, ..., C, H, W], got shape {list(images.shape)}")
    b, h, w = images.shape[0], images.shape[-2], images.shape[-1]
    lead = images.shape[1:-2]
    flat = images.reshape(b, -1, h, w)
    shift = torch.randint(0, 2 * pad + 1, (2, b), generator=generator, device=images.device)
    # Replicate padding then cropping equals reading clamped row/column indices: two gathers on the
    # original dtype, ~3x faster than padding a float copy and one fancy-indexing gather.
    rows = (shift[0, :, None] - pad + torch.arange(h, device=images.device)).clamp_(0, h - 1)  # [B, H]
    cols = (shift[1, :, None] - pad + torch.arange(w, device=images.device)).clamp_(0, w - 1)  # [B, W]
    c = flat.shape[1]
    out = torch.gather(flat, 2, rows[:, None, :, None].expand(b, c, h, w))
    out = torch.gather(out, 3, cols[:, None, None, :].expand(b, c, h, w))
    return out.reshape(b, *lead, h, w)


class RandomShift(Transform):
    """Replay-buffer transform: per-sample random shift of the camera images (training only).

    ``in_keys`` default to the current agent-view and wrist images. Applies when a batch is sampled
    (``rb.sample()``) and, as an env transform, on every step (leave it out of evaluation envs).
    """

    def __init__(
        self,
        pad: int = 8,
        in_keys: Sequence[NestedKey] | None = None,
        seed: int | None = None,
    ) -> None:
        if pad < 0:
            raise ValueError(f"RandomShift: pad must be >= 0 pixels, got {pad}")
        in_keys = list(in_keys) if in_keys is not None else [keys.IMAGE, keys.WRIST_IMAGE]
        super().__init__(in_keys=in_keys, out_keys=in_keys)
        self.pad = int(pad)
        self.generator = torch.Generator()
        self.generator.manual_seed(0 if seed is None else int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is not None:
                tensordict.set(key, random_shift(value, self.pad, self.generator))
        return tensordict

    _call = forward
