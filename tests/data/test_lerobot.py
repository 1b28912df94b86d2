"""LeRobot v3 through torchrl's LeRobotExperienceReplay.from_columns with our key_map (no network)."""

from __future__ import annotations

import torch
from torchrl.data.datasets import LeRobotExperienceReplay

from stemvla import keys
from stemvla.data.lerobot import LEROBOT_KEY_MAP, frame_table_from_lerobot, lerobot_from_columns
from stemvla.data.replay_buffer import make_replay_buffer


def _columns(hwc: bool = False, shuffle: bool = False):
    lengths, tasks = [4, 3], ["put the bowl on the plate", "open the drawer"]
    episode = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    frame = torch.cat([torch.arange(n) for n in lengths])
    value = torch.arange(len(episode))
    img = value.view(-1, 1, 1, 1).expand(-1, 3, 4, 4).to(torch.uint8).clone()
    cols = {
        "observation.images.image": img.permute(0, 2, 3, 1).contiguous() if hwc else img,
        "observation.images.wrist_image": img.clone(),
        "observation.state": value.view(-1, 1).expand(-1, 8).float(),
        "action": value.view(-1, 1).expand(-1, 7).float(),
        "episode_index": episode,
        "frame_index": frame,
        "task": [tasks[e] for e in episode.tolist()],
    }
    if shuffle:
        perm = torch.randperm(len(episode), generator=torch.Generator().manual_seed(0))
        cols = {
            k: (v[perm] if isinstance(v, torch.Tensor) else [v[i] for i in perm.tolist()])
            for k, v in cols.items()
        }
    return cols


def test_key_map_gives_stemvla_keys():
    rb = lerobot_from_columns(_columns(), batch_size=4, slice_len=2)
    assert isinstance(rb, LeRobotExperienceReplay)
    data = rb.storage.get(slice(None))
    for key in (keys.IMAGE, keys.WRIST_IMAGE, keys.STATE, keys.ACTION, keys.EPISODE, keys.FRAME_INDEX):
        assert key in data.keys(include_nested=True, leaves_only=True), key
    assert data.get(keys.INSTRUCTION).tolist()[0] == "put the bowl on the plate"
    assert rb.sample().batch_size == (4,)  # torchrl's own SliceSampler path still works


def test_frame_table_from_lerobot_sorted_and_hwc():
    table = frame_table_from_lerobot(
        LeRobotExperienceReplay.from_columns(_columns(hwc=True, shuffle=True), key_map=LEROBOT_KEY_MAP)
    )
    assert table.instructions == ["put the bowl on the plate", "open the drawer"]
    assert table.frames[keys.IMAGE].shape == (7, 3, 4, 4)
    assert table.frames[keys.IMAGE][:, 0, 0, 0].tolist() == list(range(7))
    assert table.frames[keys.FRAME_INDEX].tolist() == [0, 1, 2, 3, 0, 1, 2]


def test_same_windows_as_hdf5_path(tmp_path):
    rb = make_replay_buffer(
        lerobot_from_columns(_columns()),
        scratch_dir=tmp_path / "s",
        batch_size=7,
        history=2,
        chunk=3,
        replacement=False,
        seed=0,
    )
    s = rb.sample()
    s = s[torch.argsort(s["index"])]
    assert s[keys.HISTORY_IMAGE][:, :, 0, 0, 0].tolist() == [
        [0, 0],
        [0, 1],
        [1, 2],
        [2, 3],
        [4, 4],
        [4, 5],
        [5, 6],
    ]
    assert s[keys.HISTORY_MASK][:, 0].tolist() == [False, True, True, True, False, True, True]
    assert s[keys.ACTION_IS_PAD][3].tolist() == [False, True, True]
    assert s[keys.TARGET_FUTURE_IMAGE][:, 0, 0, 0].tolist() == [3, 3, 3, 3, 6, 6, 6]
    assert s.get(keys.INSTRUCTION).tolist()[4] == "open the drawer"
