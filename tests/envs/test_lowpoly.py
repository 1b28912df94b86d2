"""``stemvla.envs.lowpoly``: decimating a compiled MuJoCo model's visual-only meshes.

Pure MuJoCo (a model compiled from XML and an OBJ this test writes), plus the real LIBERO scene
under ``-m libero``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("fast_simplification")

from stemvla.envs.lowpoly import decimate_visual_meshes, visual_only_meshes  # noqa: E402


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere, 20 * 4**subdivisions triangles."""
    t = (1 + 5**0.5) / 2
    verts = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t)]
    verts += [(0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4)]
    faces += [(11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8)]
    faces += [(3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    v = [np.array(p, float) / np.linalg.norm(p) for p in verts]
    for _ in range(subdivisions):
        mid: dict[tuple[int, int], int] = {}
        new = []
        for a, b, c in faces:
            ab, bc, ca = (_middle(v, mid, i, j) for i, j in ((a, b), (b, c), (c, a)))
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.array(v), np.array(faces)


def _middle(v: list[np.ndarray], mid: dict[tuple[int, int], int], a: int, b: int) -> int:
    """Index of the unit vertex between ``a`` and ``b`` (added to ``v`` the first time)."""
    key = (min(a, b), max(a, b))
    if key not in mid:
        m = v[a] + v[b]
        v.append(m / np.linalg.norm(m))
        mid[key] = len(v) - 1
    return mid[key]


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    """An OBJ with longitude / latitude texture coordinates and a seam, as LIBERO's textured meshes:
    corners of faces that cross longitude 180 degrees get their own coordinate, shifted by one turn."""
    uv = np.stack([np.arctan2(verts[:, 1], verts[:, 0]) / (2 * np.pi) + 0.5, verts[:, 2] * 0.5 + 0.5], 1)
    corner_uv = uv[faces]  # [F, 3, 2]
    crossing = np.ptp(corner_uv[..., 0], axis=1) > 0.5
    shift = crossing[:, None] & (corner_uv[..., 0] < 0.5)
    corner_uv[..., 0] += shift
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    lines += [f"vt {u:.6f} {w:.6f}" for u, w in corner_uv.reshape(-1, 2)]
    lines += [
        "f " + " ".join(f"{v + 1}/{3 * i + k + 1}" for k, v in enumerate(face))
        for i, face in enumerate(faces)
    ]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def xml(tmp_path: Path) -> str:
    verts, faces = icosphere(4)  # 5120 triangles
    write_obj(tmp_path / "ball.obj", 0.05 * verts, faces)
    write_obj(tmp_path / "rock.obj", 0.04 * verts, faces)
    return f"""
    <mujoco>
      <compiler meshdir="{tmp_path}"/>
      <asset>
        <mesh name="ball" file="ball.obj"/>
        <mesh name="rock" file="rock.obj"/>
      </asset>
      <worldbody>
        <geom type="plane" size="1 1 0.1"/>
        <body pos="0 0 0.3">
          <freejoint/>
          <geom name="ball_visual" type="mesh" mesh="ball" contype="0" conaffinity="0" group="1"/>
          <geom name="ball_collision" type="sphere" size="0.05" group="3"/>
        </body>
        <body pos="0.3 0 0.3">
          <freejoint/>
          <geom name="rock_visual" type="mesh" mesh="rock" contype="0" conaffinity="0" group="1"/>
          <geom name="rock_collision" type="mesh" mesh="rock" group="3"/>
        </body>
      </worldbody>
    </mujoco>"""


def mesh_id(model, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, name)


def drawn_area(model, mesh: int) -> float:
    start, n = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    p = model.mesh_vert[model.mesh_vertadr[mesh] + model.mesh_face[start : start + n]]
    return float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


def max_texture_span(model, mesh: int) -> float:
    start, n = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    uv = model.mesh_texcoord[model.mesh_texcoordadr[mesh] + model.mesh_facetexcoord[start : start + n]]
    return float(np.ptp(uv, axis=1).max())


def test_only_meshes_of_non_colliding_geoms_are_decimated(xml):
    model = mujoco.MjModel.from_xml_string(xml)
    ball, rock = mesh_id(model, "ball"), mesh_id(model, "rock")
    assert visual_only_meshes(model) == [ball]  # rock is also a collision geom's mesh
    rock_faces = model.mesh_face.copy()
    arrays = {
        k: getattr(model, k).copy() for k in ("mesh_vert", "mesh_normal", "mesh_texcoord", "mesh_graph")
    }
    area, span = drawn_area(model, ball), max_texture_span(model, ball)

    report = decimate_visual_meshes(model, keep=0.1, min_faces=100)

    assert (report.meshes, report.faces_before) == (1, 5120)
    assert 400 <= report.faces_after <= 560 and model.mesh_facenum[ball] == report.faces_after
    start, n = model.mesh_faceadr[rock], model.mesh_facenum[rock]
    assert np.array_equal(model.mesh_face[start : start + n], rock_faces[start : start + n])
    for name, before in arrays.items():  # only face lists change: no vertex, normal, uv or hull
        assert np.array_equal(getattr(model, name), before), name
    faces = model.mesh_face[model.mesh_faceadr[ball] :][: model.mesh_facenum[ball]]
    assert faces.max() < model.mesh_vertnum[ball]
    corners = model.mesh_vert[model.mesh_vertadr[ball] + faces]
    assert (np.abs(corners[:, [0, 1, 2]] - corners[:, [1, 2, 0]]).sum(-1) > 0).all()  # no degenerate face
    assert drawn_area(model, ball) == pytest.approx(area, rel=0.08)  # a sphere still, not a point cloud
    assert (
        max_texture_span(model, ball) <= span + 0.1
    )  # collapsed corners took coordinates from their own side of the seam


def test_a_second_call_changes_nothing(xml):
    model = mujoco.MjModel.from_xml_string(xml)
    decimate_visual_meshes(model, keep=0.1, min_faces=100)
    faces, counts = model.mesh_face.copy(), model.mesh_facenum.copy()
    report = decimate_visual_meshes(model, keep=0.1, min_faces=100)
    assert report.meshes == 0 and report.faces_after == report.faces_before == int(
        counts[visual_only_meshes(model)].sum()
    )
    assert np.array_equal(model.mesh_face, faces) and np.array_equal(model.mesh_facenum, counts)


def test_meshes_below_min_faces_stay_whole(xml):
    model = mujoco.MjModel.from_xml_string(xml)
    counts = model.mesh_facenum.copy()
    assert decimate_visual_meshes(model, keep=0.1, min_faces=10_000).meshes == 0
    assert np.array_equal(model.mesh_facenum, counts)


def test_physics_is_unchanged(xml):
    trajectories = []
    for decimate in (False, True):
        model = mujoco.MjModel.from_xml_string(xml)
        if decimate:
            decimate_visual_meshes(model, keep=0.1, min_faces=100)
        data = mujoco.MjData(model)
        data.qvel[0] = 0.5  # the ball rolls
        for _ in range(300):  # falls, lands and rolls on the plane
            mujoco.mj_step(model, data)
        trajectories.append(data.qpos.copy())
    assert trajectories[0][2] < 0.1  # it landed
    assert np.array_equal(*trajectories)


@pytest.mark.parametrize(
    "kwargs, match", [({"keep": 0.0}, "keep"), ({"keep": 1.5}, "keep"), ({"min_faces": 2}, "min_faces")]
)
def test_bad_arguments_are_named(xml, kwargs, match):
    with pytest.raises(ValueError, match=match):
        decimate_visual_meshes(mujoco.MjModel.from_xml_string(xml), **kwargs)
