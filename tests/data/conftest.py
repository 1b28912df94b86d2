"""Fixtures for the data tests: small synthetic LIBERO-schema HDF5 files written with h5py.

Values are recognizable: for a frame with global value ``v`` (a running frame counter across the
demos of a fixture), channel 0 of both cameras is ``v``, channel 1 is the pixel position
``h * W + w`` of the image as stored (so a 180-degree flip is visible), ``actions[:, :6] = v + k/10``,
``actions[:, 6] = +-1`` and ``ee_states = 10 v + k``, ``gripper_states = 10 v + 6, 10 v + 7``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch import nn

IMAGE_SIZE = 8


def write_libero_hdf5(
    path: Path,
    lengths: Sequence[int],
    *,
    start: int = 0,
    instruction: str | None = "pick up the black bowl",
    convention: str | None = "opengl",
    image_size: int = IMAGE_SIZE,
) -> Path:
    """Write a file in the released LIBERO layout; returns ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h = w = image_size
    position = (np.arange(h)[:, None] * w + np.arange(w)[None, :]).astype(np.uint8)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        problem = {"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite"}
        if instruction is not None:
            problem["language_instruction"] = instruction
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps(problem)
        data.attrs["bddl_file_name"] = f"libero/bddl_files/{path.stem.removesuffix('_demo')}.bddl"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation"})
        data.attrs["num_demos"] = len(lengths)
        data.attrs["total"] = int(sum(lengths))
        if convention is not None:
            data.attrs["macros_image_convention"] = convention
        value = start
        for i, n in enumerate(lengths):
            v = np.arange(value, value + n)
            value += n
            demo = data.create_group(f"demo_{i}")
            img = np.zeros((n, h, w, 3), dtype=np.uint8)
            img[..., 0] = v[:, None, None] % 256
            img[..., 1] = position
            img[..., 2] = 7
            actions = (v[:, None] + np.arange(7)[None, :] / 10).astype(np.float64)
            actions[:, 6] = np.where(v % 2 == 0, -1.0, 1.0)
            ee = (10.0 * v[:, None] + np.arange(6)[None, :]).astype(np.float64)
            grip = (10.0 * v[:, None] + np.array([6.0, 7.0])[None, :]).astype(np.float64)
            demo.create_dataset("actions", data=actions)
            demo.create_dataset("states", data=np.random.default_rng(i).normal(size=(n, 10)))
            demo.create_dataset("robot_states", data=np.zeros((n, 9)))
            rewards = np.zeros(n, dtype=np.uint8)
            rewards[-1] = 1
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=rewards.copy())
            obs = demo.create_group("obs")
            obs.create_dataset("agentview_rgb", data=img)
            obs.create_dataset("eye_in_hand_rgb", data=img.copy())
            obs.create_dataset("ee_states", data=ee)
            obs.create_dataset("ee_pos", data=ee[:, :3])
            obs.create_dataset("ee_ori", data=ee[:, 3:])
            obs.create_dataset("gripper_states", data=grip)
            obs.create_dataset("joint_states", data=np.zeros((n, 7)))
            demo.attrs["num_samples"] = n
            demo.attrs["init_state"] = np.zeros(10)
            demo.attrs["model_file"] = "<mujoco/>"
    return path


@pytest.fixture
def libero_file(tmp_path: Path) -> Path:
    """One file, three demos of lengths 5, 3, 6 (values 0..13), OpenGL convention."""
    return write_libero_hdf5(tmp_path / "pick_up_the_black_bowl_demo.hdf5", [5, 3, 6])


@pytest.fixture
def libero_dir(tmp_path: Path) -> Path:
    """Two files (sorted order): LIBERO-90-style name without instruction (demos 4, 2), then one with (demos 3)."""
    root = tmp_path / "suite"
    write_libero_hdf5(root / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", [4, 2], instruction=None)
    write_libero_hdf5(root / "pick_up_the_bowl_demo.hdf5", [3], start=6, instruction="pick up the bowl")
    return root


class TinyConvEncoder(nn.Module):
    """A frozen-encoder stand-in: uint8 ``[N,3,H,W]`` -> ``[N,P,C]`` with a stride-4 conv; counts calls."""

    def __init__(self, channels: int = 4) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = nn.Conv2d(3, channels, kernel_size=4, stride=4)
        self.scale = 1.0  # a setting outside the state_dict, like VGGTFeaturesNet's image_size
        self._calls = 0  # private: public attributes are part of the fingerprint
        self._frames = 0

    @property
    def calls(self) -> int:
        return self._calls

    @property
    def frames(self) -> int:
        return self._frames

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        self._calls += 1
        self._frames += images.shape[0]
        return self.scale * self.conv(images.float() / 255.0).flatten(2).transpose(1, 2)


class CountingTextEncoder:
    """``list[str] -> [N, E]``: embedding = (length, number of words, ...) so rows are recognizable."""

    def __init__(self, dim: int = 3) -> None:
        self.dim = dim
        self.calls = 0

    def __call__(self, texts: list[str]) -> torch.Tensor:
        self.calls += 1
        rows = [[float(len(t)), float(len(t.split()))] + [0.0] * (self.dim - 2) for t in texts]
        return torch.tensor(rows)


@pytest.fixture
def tiny_encoder() -> TinyConvEncoder:
    return TinyConvEncoder()


@pytest.fixture
def make_libero_file(tmp_path: Path) -> Callable[..., Path]:
    def make(name: str, lengths: Sequence[int], **kwargs) -> Path:
        return write_libero_hdf5(tmp_path / name, lengths, **kwargs)

    return make


@pytest.fixture
def text_encoder() -> CountingTextEncoder:
    return CountingTextEncoder()
