"""LIBERO HDF5 reader: schema, 180-degree flip, 8-D state, instructions, multi-file datasets."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from stemvla import keys
from stemvla.data.frames import FrameTable
from stemvla.data.libero_hdf5 import LiberoHDF5Dataset, instruction_from_filename, read_libero_hdf5
from stemvla.robot_state import STATE_DIM, dataset_state

W = 8


def test_reads_every_demo_with_schema_shapes(libero_file):
    episodes = read_libero_hdf5(libero_file)
    assert [len(e) for e in episodes] == [5, 3, 6]
    e = episodes[1]
    assert e.frames[keys.IMAGE].shape == (3, 3, W, W) and e.frames[keys.IMAGE].dtype == torch.uint8
    assert e.frames[keys.WRIST_IMAGE].shape == (3, 3, W, W)
    assert e.frames[keys.STATE].shape == (3, STATE_DIM) and e.frames[keys.STATE].dtype == torch.float32
    assert e.frames[keys.ACTION].shape == (3, 7) and e.frames[keys.ACTION].dtype == torch.float32
    assert e.instruction == "pick up the black bowl"
    assert e.source.endswith("pick_up_the_black_bowl_demo.hdf5:data/demo_1")
    # values 5..7 belong to demo_1: channel 0 carries the frame value, actions[:, 0] too
    assert e.frames[keys.IMAGE][:, 0, 0, 0].tolist() == [5, 6, 7]
    assert e.frames[keys.ACTION][:, 0].tolist() == [5.0, 6.0, 7.0]


def test_state_is_dataset_state_of_ee_states_and_gripper(libero_file):
    e = read_libero_hdf5(libero_file)[0]
    with h5py.File(libero_file) as f:
        obs = f["data/demo_0/obs"]
        expected = dataset_state(obs["ee_states"][:, :3], obs["ee_states"][:, 3:], obs["gripper_states"][()])
    assert torch.equal(e.frames[keys.STATE], torch.from_numpy(expected))
    assert e.frames[keys.STATE][2].tolist() == [20.0 + k for k in range(8)]


def _position(img: torch.Tensor) -> np.ndarray:
    return img[1].numpy()  # channel 1 = stored pixel position h * W + w


@pytest.mark.parametrize("convention, flipped", [("opengl", True), (None, True), ("opencv", False)])
def test_images_rotated_180_unless_opencv(make_libero_file, convention, flipped):
    path = make_libero_file("t_demo.hdf5", [2], convention=convention)
    img = read_libero_hdf5(path)[0].frames[keys.IMAGE][0]
    stored = np.arange(W)[:, None] * W + np.arange(W)[None, :]
    expected = stored[::-1, ::-1] if flipped else stored
    assert np.array_equal(_position(img), expected)
    assert img[2].unique().tolist() == [7]  # channel order kept: HWC -> CHW


def test_flip_override(make_libero_file):
    path = make_libero_file("t_demo.hdf5", [2], convention="opengl")
    img = read_libero_hdf5(path, flip=False)[0].frames[keys.IMAGE][0]
    assert _position(img)[0, 0] == 0


def test_demos_sorted_numerically(make_libero_file):
    path = make_libero_file("t_demo.hdf5", [1] * 12)
    sources = [e.source.rsplit(":", 1)[1] for e in read_libero_hdf5(path)]
    assert sources == [f"data/demo_{i}" for i in range(12)]


def test_instruction_from_filename_like_libero():
    assert instruction_from_filename("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5") == "turn on the stove"
    assert instruction_from_filename("LIVING_ROOM_SCENE10_put_the_mug_demo.hdf5") == "put the mug"
    assert (
        instruction_from_filename("open_the_top_drawer_of_the_cabinet_demo.hdf5")
        == "open the top drawer of the cabinet"
    )


def test_directory_dataset_tasks_and_frame_table(libero_dir):
    ds = LiberoHDF5Dataset(libero_dir)
    assert [p.name for p in ds.files] == [
        "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5",
        "pick_up_the_bowl_demo.hdf5",
    ]
    assert (ds.num_episodes, ds.num_frames) == (3, 9)
    assert ds.instructions == ["turn on the stove", "pick up the bowl"]
    table = ds.to_frame_table()
    assert isinstance(table, FrameTable)
    f = table.frames
    assert f.batch_size == (9,)
    assert f[keys.EPISODE].tolist() == [0, 0, 0, 0, 1, 1, 2, 2, 2]
    assert f[keys.FRAME_INDEX].tolist() == [0, 1, 2, 3, 0, 1, 0, 1, 2]
    assert f[keys.TASK_ID].tolist() == [0] * 6 + [1] * 3
    assert f[keys.DONE].squeeze(-1).tolist() == [False, False, False, True, False, True, False, False, True]
    assert f[keys.IMAGE][:, 0, 0, 0].tolist() == list(range(9))


def test_list_of_files(libero_dir):
    files = sorted(libero_dir.glob("*.hdf5"), reverse=True)
    ds = LiberoHDF5Dataset(files)
    assert ds.instructions == ["pick up the bowl", "turn on the stove"]


def test_reads_files_of_our_hdf5_writer(tmp_path):
    writer = pytest.importorskip("stemvla.data.hdf5_writer")
    path = tmp_path / "KITCHEN_SCENE1_open_the_drawer_demo.hdf5"
    demos = [
        writer.DemoData.dummy(num_steps=4, image_size=8),
        writer.DemoData.dummy(num_steps=3, image_size=8),
    ]
    writer.write_libero_hdf5(path, demos, writer.FileAttrs.dummy())
    episodes = read_libero_hdf5(path)
    assert [len(e) for e in episodes] == [4, 3]
    assert episodes[0].frames[keys.IMAGE].shape == (4, 3, 8, 8)
    assert episodes[0].frames[keys.STATE].shape == (4, STATE_DIM)
    # a task-named file: the instruction is the task's (what the eval env prompts), not the BDDL text
    assert episodes[0].instruction == "open the drawer"
    other = tmp_path / "my_demos.hdf5"
    writer.write_libero_hdf5(other, demos, writer.FileAttrs.dummy())
    assert read_libero_hdf5(other)[0].instruction == "do nothing"  # problem_info otherwise
