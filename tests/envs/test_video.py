"""Evaluation videos: the banner (step, instruction, outcome), the MP4 writer, and the recorder's
frames on the real LIBERO simulator (``-m libero``): larger than, and apart from, the policy's images."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stemvla import keys
from stemvla.envs.video import SUCCESS_RGB, annotate, banner_height, side_by_side, write_episode_video


def _has_colour(image: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> bool:
    return bool((np.abs(image.astype(int) - np.array(rgb)).max(-1) < tol).any())


def test_banner_draws_step_instruction_and_outcome():
    frame = np.full((128, 256, 3), 90, np.uint8)
    plain = annotate(frame, step=3, instruction="put the bowl on the plate")
    done = annotate(frame, step=3, instruction="put the bowl on the plate", outcome=True)
    band = banner_height(256)
    assert plain.shape == (128 + band, 256, 3) and band % 2 == 0
    assert np.array_equal(plain[band:], frame)  # the camera frame itself is not drawn over
    assert plain[:band].max() > 200  # text in the banner
    assert _has_colour(done[:band], SUCCESS_RGB) and not _has_colour(plain[:band], SUCCESS_RGB)
    other = annotate(frame, step=4, instruction="put the bowl on the plate")
    assert not np.array_equal(plain[:band], other[:band])  # the step counter changes


def test_written_video_decodes_with_the_last_frame_held(tmp_path):
    import imageio.v3 as iio

    frames = torch.stack([torch.full((64, 128, 3), 20 * k, dtype=torch.uint8) for k in range(5)])
    path = write_episode_video(
        tmp_path / "ep.mp4", frames, fps=10, instruction="open it", success=False, hold_s=0.5
    )
    decoded = iio.imread(path)
    assert decoded.shape == (4 + 5, 64 + banner_height(128), 128, 3)  # 4 frames + the last one held 0.5 s
    with pytest.raises(ValueError, match="no frames"):
        write_episode_video(tmp_path / "none.mp4", [], fps=10, instruction="", success=False)


def test_side_by_side_keeps_the_views_in_order():
    a, b = np.zeros((2, 2, 3), np.uint8), np.full((2, 2, 3), 255, np.uint8)
    out = side_by_side(a, b)
    assert out.shape == (2, 4, 3) and out[:, :2].max() == 0 and out[:, 2:].min() == 255


@pytest.mark.libero
def test_recorder_renders_larger_frames_for_recorded_episodes_only():
    from stemvla.envs.libero import make_libero_env

    env = make_libero_env(
        "libero_object",
        0,
        image_size=64,
        init_state_ids=[0, 1],
        settle_steps=1,
        render_mode="lowpoly",
        record_size=256,
        record_init_state_ids=[0],
    )
    try:
        td = env.reset()  # init state 0: recorded
        assert td[keys.IMAGE].shape == (3, 64, 64) and td[keys.WRIST_IMAGE].shape == (3, 64, 64)
        frame = td[keys.VIDEO_FRAME]
        assert frame.shape == (256, 512, 3) and frame.dtype == torch.uint8
        left, right = frame[:, :256].float(), frame[:, 256:].float()
        assert left.std() > 10 and right.std() > 10 and (left - right).abs().mean() > 10  # two real views
        # the recorder's agentview is the policy's view, larger: same orientation (downsampled, compared)
        small = torch.nn.functional.interpolate(left.permute(2, 0, 1)[None], size=64, mode="area")[0]
        policy = td[keys.IMAGE].float()
        flipped = policy.flip(-1, -2)
        assert (small - policy).abs().mean() < (small - flipped).abs().mean()
        td = env.step(td.set(keys.ACTION, torch.zeros(7)))["next"]
        assert td[keys.VIDEO_FRAME].float().std() > 10
        td = env.reset()  # init state 1: not recorded, nothing rendered
        assert td[keys.VIDEO_FRAME].shape == (256, 512, 3) and td[keys.VIDEO_FRAME].max() == 0
        assert td[keys.IMAGE].shape == (3, 64, 64)
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"record_init_state_ids \[7\] are not among"):
        make_libero_env(
            "libero_object", 0, image_size=32, init_state_ids=[0], record_size=64, record_init_state_ids=[7]
        )
