"""Write demonstrations in the original LIBERO HDF5 layout (the one of the released datasets).

Layout (``scripts/create_dataset.py`` of LIBERO)::

    data                       attrs: env_name, problem_info (JSON), macros_image_convention,
                                      bddl_file_name, bddl_file_content, env_args (JSON), num_demos, total
    data/demo_i                attrs: num_samples, model_file (MJCF XML), init_state (D,) float64
        actions       (T, 7)   float64
        states        (T, D)   float64   flattened MuJoCo states
        robot_states  (T, 9)   float64   gripper qpos (2), eef pos (3), eef quat xyzw (4)
        rewards       (T,)     uint8     0 ... 0 1
        dones         (T,)     uint8     0 ... 0 1
        obs/agentview_rgb   (T, H, W, 3) uint8  raw robosuite image convention (see
        obs/eye_in_hand_rgb (T, H, W, 3) uint8  ``macros_image_convention``; readers flip "opengl")
        obs/ee_states       (T, 6) float64  eef pos + axis-angle (``stemvla.robot_state``)
        obs/ee_pos (T, 3), obs/ee_ori (T, 3), obs/gripper_states (T, 2), obs/joint_states (T, 7) float64

Files are written atomically: everything goes to ``<file>.tmp`` and is renamed over ``<file>`` only once
complete, so an existing file is never left half-written. Partial progress (one finished demo) is kept in
``.npz`` records written the same way (:func:`save_demo_record` / :func:`load_demo_record`).

Example:
    >>> import numpy as np, tempfile, os
    >>> demo = DemoData.dummy(num_steps=4, image_size=8)
    >>> path = os.path.join(tempfile.mkdtemp(), "x_demo.hdf5")
    >>> _ = write_libero_hdf5(path, [demo], FileAttrs.dummy())
    >>> count_demos(path)
    1
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stemvla.data.errors import data_error

OBS_IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
OBS_LOW_DIM_KEYS = ("ee_states", "ee_pos", "ee_ori", "gripper_states", "joint_states")
_OBS_DIMS = {"ee_states": 6, "ee_pos": 3, "ee_ori": 3, "gripper_states": 2, "joint_states": 7}
ACTION_DIM = 7
ROBOT_STATE_DIM = 9


def tmp_path(path: str | os.PathLike) -> Path:
    """The temporary sibling ``<file>.tmp`` an atomic write goes through.

    Example:
        >>> tmp_path("/d/a_demo.hdf5").name
        'a_demo.hdf5.tmp'
    """
    path = Path(path)
    return path.with_name(path.name + ".tmp")


@dataclass
class FileAttrs:
    """The ``data`` group attributes of a LIBERO HDF5 file (``num_demos`` and ``total`` are computed).

    ``problem_info`` and ``env_args`` are stored as JSON strings, like the released files.

    Example:
        >>> FileAttrs.dummy().macros_image_convention
        'opengl'
    """

    env_name: str
    problem_info: dict[str, Any]
    bddl_file_name: str
    bddl_file_content: str
    env_args: dict[str, Any]
    macros_image_convention: str = "opengl"
    extra_attrs: dict[str, str | int | float] = field(default_factory=dict)
    """Additional ``data`` attributes (provenance); the released files have none."""

    @classmethod
    def dummy(cls) -> FileAttrs:
        """Placeholder attributes for tests and doctests."""
        info = {"problem_name": "dummy", "domain_name": "robosuite", "language_instruction": "do nothing"}
        return cls("Dummy_Env", info, "dummy.bddl", "(define)", {"type": 1, "env_name": "Dummy_Env"})

    def to_h5(self) -> dict[str, Any]:
        """Attribute values as written to ``data.attrs``."""
        return dict(self.extra_attrs) | {
            "env_name": self.env_name,
            "problem_info": json.dumps(self.problem_info),
            "macros_image_convention": self.macros_image_convention,
            "bddl_file_name": self.bddl_file_name,
            "bddl_file_content": self.bddl_file_content,
            "env_args": json.dumps(self.env_args),
        }


@dataclass
class DemoData:
    """One demonstration: per-step arrays (``states[t]`` and ``obs[*][t]`` are observed before
    ``actions[t]``), the model XML and the init state.

    ``extra_attrs`` are stored as additional demo attributes (e.g. the generation slot and seed).

    Example:
        >>> DemoData.dummy(num_steps=3).num_samples
        3
    """

    actions: np.ndarray
    states: np.ndarray
    robot_states: np.ndarray
    obs: dict[str, np.ndarray]
    model_file: str
    init_state: np.ndarray | None = None
    extra_attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def num_samples(self) -> int:
        return int(len(self.actions))

    @classmethod
    def dummy(cls, num_steps: int = 5, image_size: int = 8, state_dim: int = 10) -> DemoData:
        """A well-formed demo of zeros, for tests and doctests."""
        t = num_steps
        obs = {k: np.zeros((t, image_size, image_size, 3), np.uint8) for k in OBS_IMAGE_KEYS}
        obs.update({k: np.zeros((t, d)) for k, d in _OBS_DIMS.items()})
        return cls(np.zeros((t, 7)), np.zeros((t, state_dim)), np.zeros((t, 9)), obs, "<mujoco/>")

    def validate(self, source: str | os.PathLike) -> None:
        """Raise a :class:`~stemvla.data.errors.StemVLADataError` naming ``source`` and the bad key."""
        t = self.num_samples
        if t == 0:
            raise data_error(source, "actions", "empty demonstration (0 steps)")
        _check_shape(source, "actions", self.actions, (t, ACTION_DIM))
        _check_shape(source, "states", self.states, (t, None))
        _check_shape(source, "robot_states", self.robot_states, (t, ROBOT_STATE_DIM))
        for key in OBS_IMAGE_KEYS + OBS_LOW_DIM_KEYS:
            if key not in self.obs:
                raise data_error(source, f"obs/{key}", "missing")
        size = (
            self.obs[OBS_IMAGE_KEYS[0]].shape[1:3] if self.obs[OBS_IMAGE_KEYS[0]].ndim == 4 else (None, None)
        )
        for key in OBS_IMAGE_KEYS:
            _check_shape(source, f"obs/{key}", self.obs[key], (t, size[0], size[1], 3))
            if self.obs[key].dtype != np.uint8:
                raise data_error(source, f"obs/{key}", f"expected uint8 images, got {self.obs[key].dtype}")
        for key, dim in _OBS_DIMS.items():
            _check_shape(source, f"obs/{key}", self.obs[key], (t, dim))

    def init_state_or_first(self) -> np.ndarray:
        """``init_state`` if set, else ``states[0]`` (what LIBERO stores)."""
        return np.asarray(self.states[0] if self.init_state is None else self.init_state, dtype=np.float64)


def _check_shape(source: Any, key: str, value: np.ndarray, shape: tuple[int | None, ...]) -> None:
    arr = np.asarray(value)
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise data_error(source, key, f"expected shape {want}, got {tuple(arr.shape)}")


def rewards_and_dones(num_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """LIBERO's sparse ``rewards`` / ``dones``: uint8 zeros with a 1 at the last step.

    Example:
        >>> rewards_and_dones(3)[0].tolist()
        [0, 0, 1]
    """
    r = np.zeros(num_samples, dtype=np.uint8)
    r[-1] = 1
    return r, r.copy()


def _write_demo(group: Any, demo: DemoData, compression: str | None) -> None:
    """Fill one ``data/demo_i`` group."""
    img_kw = {"compression": compression} if compression else {}
    obs = group.create_group("obs")
    for key in OBS_LOW_DIM_KEYS:
        obs.create_dataset(key, data=np.asarray(demo.obs[key], dtype=np.float64))
    for key in OBS_IMAGE_KEYS:
        obs.create_dataset(key, data=np.asarray(demo.obs[key], dtype=np.uint8), **img_kw)
    group.create_dataset("actions", data=np.asarray(demo.actions, dtype=np.float64))
    group.create_dataset("states", data=np.asarray(demo.states, dtype=np.float64))
    group.create_dataset("robot_states", data=np.asarray(demo.robot_states, dtype=np.float64))
    rewards, dones = rewards_and_dones(demo.num_samples)
    group.create_dataset("rewards", data=rewards)
    group.create_dataset("dones", data=dones)
    group.attrs["num_samples"] = demo.num_samples
    group.attrs["model_file"] = demo.model_file
    group.attrs["init_state"] = demo.init_state_or_first()
    for key, value in demo.extra_attrs.items():
        group.attrs[key] = value


def write_libero_hdf5(
    path: str | os.PathLike,
    demos: Iterable[DemoData],
    attrs: FileAttrs,
    compression: str | None = None,
) -> Path:
    """Write ``demos`` (consumed lazily, one at a time) to ``path`` atomically; return ``path``.

    The data go to ``<path>.tmp`` first and replace ``path`` only after the file is closed; on any error
    the temporary file is removed and a pre-existing ``path`` is untouched. ``compression`` (``"gzip"``,
    ``"lzf"`` or ``None``, the released files' choice) applies to the image datasets.

    Example:
        >>> import tempfile, os
        >>> p = write_libero_hdf5(os.path.join(tempfile.mkdtemp(), "t_demo.hdf5"), [DemoData.dummy()], FileAttrs.dummy())
        >>> p.name
        't_demo.hdf5'
    """
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    try:
        # libver v108+ stores attributes densely, so a model XML over 64 KiB still fits in an attribute.
        with h5py.File(tmp, "w", libver=("v108", "latest")) as f:
            data = f.create_group("data")
            for key, value in attrs.to_h5().items():
                data.attrs[key] = value
            total = num = 0
            for demo in demos:
                demo.validate(f"{path}:data/demo_{num}")
                _write_demo(data.create_group(f"demo_{num}"), demo, compression)
                total += demo.num_samples
                num += 1
            data.attrs["num_demos"] = num
            data.attrs["total"] = total
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def count_demos(path: str | os.PathLike) -> int | None:
    """``num_demos`` of a complete file written by :func:`write_libero_hdf5`; ``None`` if the file is
    missing or unreadable.

    Example:
        >>> count_demos("/nonexistent_demo.hdf5") is None
        True
    """
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return int(f["data"].attrs["num_demos"])
    except (OSError, KeyError):
        return None


def iter_hdf5_demos(path: str | os.PathLike) -> Iterator[DemoData]:
    """Read the demos of a LIBERO HDF5 file back as :class:`DemoData`, in ``demo_i`` order.

    Example:
        >>> # for demo in iter_hdf5_demos("x_demo.hdf5"): print(demo.num_samples)
    """
    import h5py

    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise data_error(path, "data", "missing")
        names = sorted((k for k in f["data"] if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        for name in names:
            g = f["data"][name]
            try:
                obs = {k: g["obs"][k][()] for k in OBS_IMAGE_KEYS + OBS_LOW_DIM_KEYS}
                extra = {
                    k: v for k, v in g.attrs.items() if k not in ("num_samples", "model_file", "init_state")
                }
                yield DemoData(
                    actions=g["actions"][()],
                    states=g["states"][()],
                    robot_states=g["robot_states"][()],
                    obs=obs,
                    model_file=str(g.attrs["model_file"]),
                    init_state=np.asarray(g.attrs["init_state"]),
                    extra_attrs=extra,
                )
            except KeyError as err:
                raise data_error(path, f"data/{name}", f"missing key {err}") from err


# --------------------------------------------------------------------------------------------------------
# Per-demo progress records
# --------------------------------------------------------------------------------------------------------


def save_demo_record(path: str | os.PathLike, demo: DemoData) -> Path:
    """Save one finished demo as an ``.npz`` record, atomically (``<path>.tmp`` then rename).

    Example:
        >>> import tempfile, os
        >>> p = save_demo_record(os.path.join(tempfile.mkdtemp(), "slot_00000.npz"), DemoData.dummy())
        >>> load_demo_record(p).num_samples
        5
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    arrays = {f"obs/{k}": v for k, v in demo.obs.items()}
    arrays.update(
        actions=demo.actions,
        states=demo.states,
        robot_states=demo.robot_states,
        init_state=demo.init_state_or_first(),
        model_file=np.array(demo.model_file),
        extra_attrs=np.array(json.dumps(demo.extra_attrs)),
    )
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_demo_record(path: str | os.PathLike) -> DemoData:
    """Load a record written by :func:`save_demo_record`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            obs = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("obs/")}
            return DemoData(
                actions=z["actions"],
                states=z["states"],
                robot_states=z["robot_states"],
                obs=obs,
                model_file=str(z["model_file"]),
                init_state=z["init_state"],
                extra_attrs=json.loads(str(z["extra_attrs"])),
            )
    except (OSError, ValueError, KeyError) as err:
        raise data_error(path, "npz", f"unreadable demo record ({err})") from err
