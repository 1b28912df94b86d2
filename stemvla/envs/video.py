"""Evaluation videos: the recorder's side-by-side camera frames with the step, instruction and outcome.

An env built with ``make_libero_env(..., record_size=S, record_init_state_ids=...)`` renders, for
the recorded episodes only, agentview and wrist at ``S x S`` next to each other under
``keys.VIDEO_FRAME`` (uint8 ``[S, 2S, 3]``; a second render of the MuJoCo cameras, apart from the
policy's own camera size). :func:`write_episode_video` puts a banner above each frame (step counter,
the instruction, and on the last frame, held for ``hold_s``, success or failure) and writes an MP4.
Text is drawn with Pillow's bundled default font (Pillow is already a dependency through
matplotlib).

Example:
    >>> import numpy as np
    >>> frames = np.zeros((3, 64, 128, 3), np.uint8)
    >>> annotate(frames[0], step=0, instruction="open the drawer").shape
    (98, 128, 3)
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = ["annotate", "banner_height", "side_by_side", "write_episode_video"]

SUCCESS_RGB = (40, 200, 80)
FAILURE_RGB = (230, 60, 50)
TEXT_RGB = (235, 235, 235)


def side_by_side(*views: np.ndarray) -> np.ndarray:
    """HWC uint8 views of one height, left to right.

    Example:
        >>> side_by_side(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8)).shape
        (4, 8, 3)
    """
    return np.ascontiguousarray(np.concatenate(views, axis=1))


def _font_size(width: int) -> int:
    return max(8, round(width * 0.028))


def banner_height(width: int) -> int:
    """Pixels of text banner above a frame ``width`` wide: three lines, even (H.264 wants even sizes).

    Example:
        >>> banner_height(512)
        52
    """
    tall = 3 * (_font_size(width) + 2) + 4
    return tall + tall % 2


@functools.cache
def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _wrap(draw, text: str, font, width: int) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        trial = f"{line} {word}".strip()
        if line and draw.textlength(trial, font=font) > width:
            lines.append(line)
            line = word
        else:
            line = trial
    return [*lines, line] if line else lines


def annotate(frame: np.ndarray, *, step: int, instruction: str, outcome: bool | None = None) -> np.ndarray:
    """``frame`` (HWC uint8) under a banner: ``step N``, the instruction, and ``SUCCESS``/``FAILURE``
    when ``outcome`` is given (the episode's last frame).

    Example:
        >>> annotate(np.zeros((32, 64, 3), np.uint8), step=3, instruction="pick", outcome=True).shape
        (66, 64, 3)
    """
    from PIL import Image, ImageDraw

    height, width = frame.shape[:2]
    band = banner_height(width)
    canvas = Image.new("RGB", (width, band + height), (0, 0, 0))
    canvas.paste(Image.fromarray(np.ascontiguousarray(frame)), (0, band))
    draw = ImageDraw.Draw(canvas)
    size = _font_size(width)
    font = _font(size)
    pad = 2
    draw.text((pad, pad), f"step {step}", fill=TEXT_RGB, font=font)
    if outcome is not None:
        label = "SUCCESS" if outcome else "FAILURE"
        x = width - pad - draw.textlength(label, font=font)
        draw.text((x, pad), label, fill=SUCCESS_RGB if outcome else FAILURE_RGB, font=font)
    for i, line in enumerate(_wrap(draw, instruction, font, width - 2 * pad)[:2]):
        draw.text((pad, pad + (i + 1) * (size + 2)), line, fill=TEXT_RGB, font=font)
    return np.asarray(canvas)


def write_episode_video(
    path: str | Path,
    frames: Sequence[np.ndarray] | torch.Tensor,
    *,
    fps: int,
    instruction: str,
    success: bool,
    hold_s: float = 1.0,
) -> Path:
    """Write one episode's frames (``[T, H, W, 3]`` uint8, frame ``k`` after ``k`` env steps) as an MP4
    with :func:`annotate`'s banner; the last frame, marked success or failure, is held ``hold_s``.

    Example:
        >>> write_episode_video("ep.mp4", np.zeros((5, 64, 128, 3), np.uint8), fps=10,
        ...                     instruction="open the drawer", success=False)  # doctest: +SKIP
    """
    import imageio.v2 as imageio

    path = Path(path)
    if len(frames) == 0:
        raise ValueError(f"{path}: no frames to write")
    if isinstance(frames, torch.Tensor):
        frames = frames.cpu().numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    last = len(frames) - 1
    with imageio.get_writer(path, fps=fps, macro_block_size=1) as writer:
        for step, frame in enumerate(frames[:last]):
            writer.append_data(annotate(np.asarray(frame), step=step, instruction=instruction))
        end = annotate(np.asarray(frames[last]), step=last, instruction=instruction, outcome=success)
        for _ in range(max(1, round(hold_s * fps))):
            writer.append_data(end)
    return path
