"""Read original LIBERO HDF5 files (the released datasets and our scripted expert's demos) into episodes.

Schema (robomimic style): ``data/demo_i/{actions (T,7), states, rewards, dones, obs/{agentview_rgb
(T,H,W,3) uint8, eye_in_hand_rgb, ee_states (T,6) = eef pos + axis-angle, ee_pos, ee_ori,
gripper_states (T,2), joint_states}}`` with ``problem_info`` (JSON, ``language_instruction``) and
``macros_image_convention`` attributes on ``data``.

Conversions at load:

- images are rotated 180 degrees (H and W flipped) when the file is in robosuite's raw ``"opengl"``
  convention (the default when the attribute is absent, as in the released datasets), so frames match
  torchrl's ``LiberoEnv(flip_image=True)``; ``"opencv"`` means already upright; then HWC -> CHW;
- state = ``dataset_state(ee_states[:, :3], ee_states[:, 3:], gripper_states)`` (8-D; falls back to
  ``ee_pos`` + ``ee_ori`` when ``ee_states`` is absent);
- instruction = derived from the file name like LIBERO's ``Task.language`` for task-named files
  (``<task>_demo.hdf5``; what evaluation envs prompt with), else ``problem_info["language_instruction"]``.

Example:
    >>> instruction_from_filename("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5")
    'turn on the stove'
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from tensordict import TensorDict

from stemvla import keys
from stemvla.data.errors import data_error
from stemvla.data.frames import Episode, FrameTable, TaskIndex
from stemvla.robot_state import dataset_state

AGENTVIEW = "obs/agentview_rgb"
WRIST = "obs/eye_in_hand_rgb"
_DEMO_RE = re.compile(r"^demo_(\d+)$")


def instruction_from_filename(name: str) -> str:
    """LIBERO's ``grab_language_from_filename`` applied to an HDF5/BDDL file name.

    Example:
        >>> instruction_from_filename("pick_up_the_black_bowl_demo.hdf5")
        'pick up the black bowl'
        >>> instruction_from_filename("LIVING_ROOM_SCENE10_put_the_mug_on_the_plate.bddl")
        'put the mug on the plate'
    """
    stem = Path(name).name
    for suffix in (".hdf5", ".h5", ".bddl"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    if stem.endswith("_demo"):
        stem = stem[: -len("_demo")]
    if stem[:1].isupper() and "SCENE" in stem:  # LIBERO-90 / LIBERO-10: "<ROOM>_SCENE<k>_<words>"
        match = re.search(r"SCENE\d+_", stem)
        stem = stem[match.end() :] if match else stem
    return " ".join(stem.split("_")).strip()


@dataclass(frozen=True)
class DemoIndex:
    """Where one demonstration lives and how long it is (read from the HDF5 headers only)."""

    path: Path
    demo: str  # e.g. "data/demo_3"
    length: int
    instruction: str
    flip: bool


def scan_libero_hdf5(path: str | Path, *, flip: bool | None = None) -> list[DemoIndex]:
    """Validate the layout of one file (names, shapes, dtypes; no pixel data read) and index its demos."""
    path = Path(path)
    with _open(path) as f:
        data = _group(f, "data", path)
        instruction = _instruction(data, path)
        do_flip = _flip_from_attrs(data, path) if flip is None else flip
        demos = _demo_names(data, path)
        return [
            DemoIndex(path, f"data/{d}", _demo_length(data[d], path, f"data/{d}"), instruction, do_flip)
            for d in demos
        ]


def read_demo(index: DemoIndex, handle: h5py.File | None = None) -> Episode:
    """Read one indexed demonstration into an :class:`Episode` (images CHW uint8, state 8-D)."""
    if handle is None:
        with _open(index.path) as f:
            return read_demo(index, f)
    group = handle[index.demo]
    agent = _read(group, AGENTVIEW, index)
    wrist = _read(group, WRIST, index)
    actions = _read(group, "actions", index).astype(np.float32)
    obs = group["obs"]
    if "ee_states" in obs:
        ee = _read(group, "obs/ee_states", index)
        pos, ori = ee[:, :3], ee[:, 3:6]
    else:
        pos, ori = _read(group, "obs/ee_pos", index), _read(group, "obs/ee_ori", index)
    state = dataset_state(pos, ori, _read(group, "obs/gripper_states", index))
    frames = TensorDict(
        {
            keys.IMAGE: _to_chw(agent, index.flip),
            keys.WRIST_IMAGE: _to_chw(wrist, index.flip),
            keys.STATE: torch.from_numpy(state),
            keys.ACTION: torch.from_numpy(actions),
        },
        batch_size=[index.length],
    )
    metadata = {"num_samples": int(group.attrs.get("num_samples", index.length))}
    if "init_state" in group.attrs:
        metadata["init_state"] = np.asarray(group.attrs["init_state"])
    return Episode(frames, index.instruction, f"{index.path}:{index.demo}", metadata)


def read_libero_hdf5(path: str | Path, *, flip: bool | None = None) -> list[Episode]:
    """Read every demo of one LIBERO HDF5 file, in ``demo_i`` order (numeric).

    Example:
        >>> # episodes = read_libero_hdf5("libero_object/pick_up_the_ketchup_demo.hdf5")
        >>> # episodes[0].frames[keys.IMAGE].shape -> torch.Size([T, 3, 128, 128])
    """
    index = scan_libero_hdf5(path, flip=flip)
    with _open(Path(path)) as f:
        return [read_demo(i, f) for i in index]


class LiberoHDF5Dataset:
    """One or many LIBERO HDF5 files (a file, a directory searched recursively, or a list of paths).

    The constructor only scans headers (fast, validates the layout); :meth:`iter_episodes` reads pixels
    file by file, so a whole suite streams into a replay buffer without being held in memory.

    Example:
        >>> # ds = LiberoHDF5Dataset("datasets/libero_object")
        >>> # ds.num_frames, ds.num_episodes, ds.instructions[:2]
        >>> # table = ds.to_frame_table()        # one flat [N] TensorDict (small datasets)
    """

    def __init__(self, path: str | Path | Sequence[str | Path], *, flip: bool | None = None) -> None:
        self.files = _resolve_files(path)
        self.demos: list[DemoIndex] = [d for f in self.files for d in scan_libero_hdf5(f, flip=flip)]
        tasks = TaskIndex()
        for d in self.demos:
            tasks.id(d.instruction)
        self.instructions: list[str] = tasks.instructions

    @property
    def num_frames(self) -> int:
        return sum(d.length for d in self.demos)

    @property
    def num_episodes(self) -> int:
        return len(self.demos)

    def __len__(self) -> int:
        return self.num_frames

    def iter_episodes(self) -> Iterator[Episode]:
        """Yield episodes in file order (files sorted by path), then ``demo_i`` order."""
        for path in self.files:
            demos = [d for d in self.demos if d.path == path]
            with _open(path) as f:
                for d in demos:
                    yield read_demo(d, f)

    def to_frame_table(self) -> FrameTable:
        """Load everything into one in-memory :class:`FrameTable` (use a frame store for big suites)."""
        return FrameTable.from_episodes(self.iter_episodes())

    def __repr__(self) -> str:
        return f"{type(self).__name__}(files={len(self.files)}, episodes={self.num_episodes}, frames={self.num_frames})"


# ------------------------------------------------------------------------------------------------
def _resolve_files(path: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(path, str | Path):
        p = Path(path)
        if p.is_dir():
            files = sorted(q for q in p.rglob("*") if q.suffix in (".hdf5", ".h5") and q.is_file())
            if not files:
                raise data_error(p, "*.hdf5", "no HDF5 files in this directory (empty dataset)")
            return files
        if not p.exists():
            raise data_error(p, "data", "file not found")
        return [p]
    files = [Path(p) for p in path]
    if not files:
        raise data_error("<paths>", "*.hdf5", "empty list of files (empty dataset)")
    for p in files:
        if not p.is_file():
            raise data_error(p, "data", "file not found")
    return files


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise data_error(path, "data", f"cannot open the HDF5 file (truncated or corrupt?): {exc}") from exc


def _group(parent: h5py.Group, name: str, path: Path) -> h5py.Group:
    if name not in parent:
        raise data_error(path, name, f"missing group (found {sorted(parent.keys())})")
    node = parent[name]
    if not isinstance(node, h5py.Group):
        raise data_error(path, name, "expected a group")
    return node


def _demo_names(data: h5py.Group, path: Path) -> list[str]:
    names = [n for n in data.keys() if _DEMO_RE.match(n)]
    if not names:
        raise data_error(path, "data", "no demo_* groups (empty dataset)")
    return sorted(names, key=lambda n: int(_DEMO_RE.match(n).group(1)))


def _attr_text(value: object) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _attr_text(value.item())
    return str(value)


def _instruction(data: h5py.Group, path: Path) -> str:
    # A task-named file (``<task>_demo.hdf5``, the released layout) takes its instruction from the
    # name, as LIBERO's ``Task.language`` does: the evaluation envs (torchrl's LiberoEnv, LIBERO's own
    # scripts) prompt with that string. The BDDL text in ``problem_info`` can differ ("pick the
    # alphabet soup ..." vs the task's "pick up the alphabet soup ..."), which would hand a policy an
    # instruction at evaluation that it never saw in training.
    if path.name.endswith("_demo.hdf5"):
        return instruction_from_filename(path.name)
    raw = data.attrs.get("problem_info")
    if raw is not None:
        try:
            info = json.loads(_attr_text(raw))
        except json.JSONDecodeError as exc:
            raise data_error(path, "data.attrs[problem_info]", f"not valid JSON: {exc}") from exc
        text = info.get("language_instruction") if isinstance(info, dict) else None
        if isinstance(text, list | tuple):
            text = " ".join(str(t) for t in text)
        if text and str(text).strip():
            return str(text).strip()
    return instruction_from_filename(path.name)


def _flip_from_attrs(data: h5py.Group, path: Path) -> bool:
    convention = data.attrs.get("macros_image_convention")
    if convention is None:
        return True  # released LIBERO datasets: raw robosuite (OpenGL) frames, upside down
    convention = _attr_text(convention).lower()
    if convention not in ("opengl", "opencv"):
        raise data_error(
            path, "data.attrs[macros_image_convention]", f"expected 'opengl' or 'opencv', got {convention!r}"
        )
    return convention == "opengl"


_SHAPES = {  # key -> (description, check(shape, dtype))
    AGENTVIEW: ("(T,H,W,3) uint8", lambda s, d: len(s) == 4 and s[-1] == 3 and d == np.uint8),
    WRIST: ("(T,H,W,3) uint8", lambda s, d: len(s) == 4 and s[-1] == 3 and d == np.uint8),
    "actions": ("(T,7) float", lambda s, d: len(s) == 2 and s[1] == 7 and np.issubdtype(d, np.floating)),
    "obs/ee_states": (
        "(T,6) float",
        lambda s, d: len(s) == 2 and s[1] == 6 and np.issubdtype(d, np.floating),
    ),
    "obs/ee_pos": ("(T,3) float", lambda s, d: len(s) == 2 and s[1] == 3 and np.issubdtype(d, np.floating)),
    "obs/ee_ori": ("(T,3) float", lambda s, d: len(s) == 2 and s[1] == 3 and np.issubdtype(d, np.floating)),
    "obs/gripper_states": (
        "(T,2) float",
        lambda s, d: len(s) == 2 and s[1] == 2 and np.issubdtype(d, np.floating),
    ),
}


def _demo_length(group: h5py.Group, path: Path, prefix: str) -> int:
    """Check every key the reader uses (presence, shape, dtype, equal lengths); return T."""
    required = [AGENTVIEW, WRIST, "actions", "obs/gripper_states"]
    obs = group.get("obs")
    if not isinstance(obs, h5py.Group):
        raise data_error(path, f"{prefix}/obs", "missing group")
    if "ee_states" in obs:
        required.append("obs/ee_states")
    else:
        required += ["obs/ee_pos", "obs/ee_ori"]
    length = None
    for key in required:
        if key not in group:
            hint = " (and no obs/ee_states)" if key in ("obs/ee_pos", "obs/ee_ori") else ""
            raise data_error(path, f"{prefix}/{key}", f"missing dataset{hint}")
        ds = group[key]
        if not isinstance(ds, h5py.Dataset):
            raise data_error(path, f"{prefix}/{key}", "expected a dataset")
        desc, ok = _SHAPES[key]
        if not ok(ds.shape, ds.dtype):
            raise data_error(path, f"{prefix}/{key}", f"expected shape {desc}, got {ds.shape} {ds.dtype}")
        if length is None:
            length = ds.shape[0]
        elif ds.shape[0] != length:
            raise data_error(
                path,
                f"{prefix}/{key}",
                f"expected {length} rows like {prefix}/{AGENTVIEW}, got {ds.shape[0]}",
            )
    if not length:
        raise data_error(path, f"{prefix}/{AGENTVIEW}", "episode has 0 frames (empty demo)")
    return int(length)


def _read(group: h5py.Group, key: str, index: DemoIndex) -> np.ndarray:
    try:
        return np.asarray(group[key][()])
    except (OSError, KeyError, ValueError) as exc:
        raise data_error(
            index.path, f"{index.demo}/{key}", f"cannot read (truncated or corrupt file?): {exc}"
        ) from exc


def _to_chw(frames_hwc: np.ndarray, flip: bool) -> torch.Tensor:
    if flip:
        frames_hwc = frames_hwc[:, ::-1, ::-1]
    return torch.from_numpy(np.ascontiguousarray(frames_hwc.transpose(0, 3, 1, 2)))
