"""Synthetic batches with every key a StemVLA policy and its losses read (tests, benchmarks, docs).

Example:
    >>> from stemvla.policy.config import model_config
    >>> td = synthetic_batch(model_config("tiny"), batch_size=3)
    >>> td["vla_action", "chunk"].shape
    torch.Size([3, 4, 7])
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import NonTensorStack, TensorDict

from stemvla import keys

if TYPE_CHECKING:
    from stemvla.policy.config import StemVLAConfig

INSTRUCTIONS = (
    "pick up the alphabet soup and place it in the basket",
    "pick up the cream cheese and place it in the basket",
    "put the bowl on the plate",
)


def synthetic_batch(
    cfg: StemVLAConfig,
    batch_size: int = 2,
    *,
    seed: int = 0,
    history_len: int | None = None,
    learnable: bool = True,
) -> TensorDict:
    """A batch with observations, history, instruction, expert chunk (+ pad mask) and future frame.

    With ``learnable=True`` the target chunk is a deterministic function of the image and instruction,
    so a policy trained on a fixed batch can drive its loss down.
    """
    g = torch.Generator().manual_seed(seed)
    b, s = batch_size, cfg.camera_size
    t = history_len if history_len is not None else cfg.history_len
    image = torch.randint(0, 256, (b, 3, s, s), generator=g, dtype=torch.uint8)
    wrist = torch.randint(0, 256, (b, 3, s, s), generator=g, dtype=torch.uint8)
    history = torch.randint(0, 256, (b, t, 3, s, s), generator=g, dtype=torch.uint8)
    history[:, -1] = image
    mask = torch.ones(b, t, dtype=torch.bool)
    if t > 1:
        mask[0, : t - 1] = False  # the first sample sits at an episode start
    state = torch.randn(b, cfg.state_dim, generator=g)
    instr = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(b)]
    if learnable:
        level = image.float().mean(dim=(1, 2, 3)) / 127.5 - 1.0  # [-1, 1]
        steps = torch.linspace(0, 1, cfg.chunk_size)
        chunk = level[:, None, None] * steps[None, :, None] * torch.ones(cfg.action_dim)
        chunk = chunk.clone()
        chunk[..., -1] = torch.where(level > 0, 1.0, -1.0)[:, None]
    else:
        chunk = torch.rand(b, cfg.chunk_size, cfg.action_dim, generator=g) * 2 - 1
    pad = torch.zeros(b, cfg.chunk_size, dtype=torch.bool)
    pad[-1, cfg.chunk_size // 2 :] = True  # the last sample nears its episode end
    future = torch.randint(0, 256, (b, 3, s, s), generator=g, dtype=torch.uint8)
    return TensorDict(
        {
            keys.IMAGE: image,
            keys.WRIST_IMAGE: wrist,
            keys.STATE: state,
            keys.INSTRUCTION: NonTensorStack(*instr),
            keys.HISTORY_IMAGE: history,
            keys.HISTORY_MASK: mask,
            keys.ACTION_CHUNK: chunk,
            keys.ACTION_IS_PAD: pad,
            keys.TARGET_FUTURE_IMAGE: future,
        },
        batch_size=[b],
    )
