"""Bad data: every error names the file and the key."""

from __future__ import annotations

import re

import h5py
import numpy as np
import pytest

from stemvla.data.errors import StemVLADataError
from stemvla.data.libero_hdf5 import LiberoHDF5Dataset, read_libero_hdf5
from stemvla.data.store import build_frame_store


def _edit(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)
    return path


def test_missing_key_names_file_and_key(libero_file):
    _edit(libero_file, lambda f: f.__delitem__("data/demo_1/obs/eye_in_hand_rgb"))
    with pytest.raises(
        StemVLADataError, match=re.escape(f"{libero_file}: data/demo_1/obs/eye_in_hand_rgb: missing")
    ):
        read_libero_hdf5(libero_file)


def test_missing_data_group(make_libero_file):
    path = make_libero_file("x_demo.hdf5", [2])
    _edit(path, lambda f: f.move("data", "other"))
    with pytest.raises(StemVLADataError, match=re.escape(f"{path}: data: missing group")):
        LiberoHDF5Dataset(path)


def test_wrong_image_shape(libero_file):
    def break_image(f):
        del f["data/demo_2/obs/agentview_rgb"]
        f["data/demo_2/obs/agentview_rgb"] = np.zeros((6, 8, 8), dtype=np.uint8)

    _edit(libero_file, break_image)
    expected = (
        f"{libero_file}: data/demo_2/obs/agentview_rgb: expected shape (T,H,W,3) uint8, got (6, 8, 8) uint8"
    )
    with pytest.raises(StemVLADataError, match=re.escape(expected)):
        read_libero_hdf5(libero_file)


def test_wrong_image_dtype(libero_file):
    def break_image(f):
        del f["data/demo_0/obs/eye_in_hand_rgb"]
        f["data/demo_0/obs/eye_in_hand_rgb"] = np.zeros((5, 8, 8, 3), dtype=np.float32)

    _edit(libero_file, break_image)
    with pytest.raises(
        StemVLADataError, match=r"data/demo_0/obs/eye_in_hand_rgb: expected shape \(T,H,W,3\) uint8"
    ):
        read_libero_hdf5(libero_file)


def test_length_mismatch(libero_file):
    def shorten(f):
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = np.zeros((4, 7))

    _edit(libero_file, shorten)
    with pytest.raises(
        StemVLADataError, match=re.escape(f"{libero_file}: data/demo_0/actions: expected 5 rows")
    ):
        read_libero_hdf5(libero_file)


def test_truncated_file(libero_file):
    data = libero_file.read_bytes()
    libero_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(StemVLADataError, match=re.escape(f"{libero_file}: data: cannot open the HDF5 file")):
        LiberoHDF5Dataset(libero_file)


def test_corrupt_pixels_name_the_dataset(libero_file):
    key = "data/demo_2/obs/agentview_rgb"

    def compress(f):  # gzip chunks, so damaged bytes fail to decode on read
        pixels = f[key][()]
        del f[key]
        f.create_dataset(key, data=pixels, chunks=pixels.shape, compression="gzip")

    _edit(libero_file, compress)
    with h5py.File(libero_file) as f:
        chunk = f[key].id.get_chunk_info(0)
    with open(libero_file, "r+b") as fh:
        fh.seek(chunk.byte_offset)
        fh.write(b"\xff" * chunk.size)
    dataset = LiberoHDF5Dataset(libero_file)  # headers are intact
    with pytest.raises(StemVLADataError, match=re.escape(f"{libero_file}: {key}: cannot read")):
        list(dataset.iter_episodes())


def test_empty_file_has_no_demos(tmp_path):
    path = tmp_path / "empty_demo.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data")
    with pytest.raises(StemVLADataError, match=re.escape(f"{path}: data: no demo_* groups (empty dataset)")):
        LiberoHDF5Dataset(path)


def test_empty_directory(tmp_path):
    with pytest.raises(StemVLADataError, match=re.escape(f"{tmp_path}: *.hdf5: no HDF5 files")):
        build_frame_store(tmp_path)


def test_zero_length_demo(make_libero_file):
    path = make_libero_file("z_demo.hdf5", [2])

    def empty(f):
        for key in (
            "obs/agentview_rgb",
            "obs/eye_in_hand_rgb",
            "actions",
            "obs/ee_states",
            "obs/gripper_states",
        ):
            shape = f["data/demo_0"][key].shape
            dtype = f["data/demo_0"][key].dtype
            del f["data/demo_0"][key]
            f["data/demo_0"].create_dataset(key, shape=(0, *shape[1:]), dtype=dtype)

    _edit(path, empty)
    with pytest.raises(
        StemVLADataError, match=re.escape(f"{path}: data/demo_0/obs/agentview_rgb: episode has 0 frames")
    ):
        read_libero_hdf5(path)


def test_bad_image_convention(make_libero_file):
    path = make_libero_file("c_demo.hdf5", [2], convention="directx")
    with pytest.raises(StemVLADataError, match=r"data.attrs\[macros_image_convention\]"):
        read_libero_hdf5(path)
