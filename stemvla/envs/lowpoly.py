"""Fewer triangles for the renderer, the same physics: decimate a MuJoCo model's visual-only meshes.

Under Mesa (llvmpipe, CPU rendering) a LIBERO frame costs time in proportion to the triangles drawn,
not the pixels: LIBERO-Object draws ~308k mesh triangles per camera pass (the basket alone 66k), far
more than a 128x128 image resolves. :func:`decimate_visual_meshes` rewrites the face lists of meshes
that only visual geoms use (``contype == conaffinity == 0`` on every geom that references them) with a
quadric-error decimation (``fast_simplification``, pyvista's wrapper of Fast-Quadric-Mesh-
Simplification); build the render context afterwards (:func:`stemvla.envs.libero.apply_render_mode`
does). Vertex, normal and texture-coordinate arrays are left as they are, so no collision mesh,
inertia or contact changes: the decimated mesh keeps a subset of the original vertices, and each
corner takes the normal and texture coordinate of an original corner at the kept vertex (the nearest
in texture space, or in normal space for untextured meshes, so texture seams stay seams).

Written here because no library decimates a compiled ``MjModel`` in place; the decimation itself is
``fast_simplification``'s. Results are cached per process by mesh content, so the hard reset of a
demo generator (which recompiles the model every episode) pays the decimation (2-3.6 s for
LIBERO-Object's scene) once, not every episode.

Example:
    >>> import mujoco
    >>> model = mujoco.MjModel.from_xml_string(xml)  # doctest: +SKIP
    >>> decimate_visual_meshes(model, keep=0.15)  # doctest: +SKIP
    LowPolyReport(meshes=59, faces_before=307993, faces_after=61100)
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["LowPolyReport", "decimate_visual_meshes", "visual_only_meshes"]

DEFAULT_KEEP = 0.15  # fraction of each large visual mesh's triangles kept (docs/envs.md, "lowpoly")
DEFAULT_MIN_FACES = 1000  # meshes with fewer triangles are left whole

_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
_DECIMATED: set[str] = set()  # content digests of meshes this module wrote: never decimated twice
_MAX_CANDIDATES = 64  # corners examined per kept vertex when choosing a collapsed corner's attributes


@dataclass(frozen=True)
class LowPolyReport:
    """What :func:`decimate_visual_meshes` changed: meshes rewritten and triangles before / after."""

    meshes: int
    faces_before: int
    faces_after: int


def visual_only_meshes(model: Any) -> list[int]:
    """Ids of the meshes that only non-colliding geoms (``contype == conaffinity == 0``) use.

    Example:
        >>> import mujoco
        >>> visual_only_meshes(mujoco.MjModel.from_xml_string("<mujoco/>"))
        []
    """
    import mujoco

    visual: dict[int, bool] = {}
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mesh = int(model.geom_dataid[g])
        collides = model.geom_contype[g] != 0 or model.geom_conaffinity[g] != 0
        visual[mesh] = visual.get(mesh, True) and not collides
    return sorted(m for m, only_visual in visual.items() if only_visual)


def decimate_visual_meshes(
    model: Any, keep: float = DEFAULT_KEEP, min_faces: int = DEFAULT_MIN_FACES
) -> LowPolyReport:
    """Decimate, in place, every visual-only mesh of ``model`` with at least ``min_faces`` triangles.

    Each such mesh keeps about ``max(min_faces, keep * faces)`` triangles. Call it before the render
    context is built (``mujoco.MjrContext`` uploads the meshes when it is made). A mesh this function
    already wrote is left as it is, so a second call on the same model changes nothing.

    Example:
        >>> import mujoco
        >>> decimate_visual_meshes(mujoco.MjModel.from_xml_string("<mujoco/>"))
        LowPolyReport(meshes=0, faces_before=0, faces_after=0)
    """
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep must be a fraction in (0, 1], got {keep}")
    if int(min_faces) < 4:
        raise ValueError(f"min_faces must be >= 4, got {min_faces}")
    meshes = before = after = 0
    for mesh in visual_only_meshes(model):
        n_faces = int(model.mesh_facenum[mesh])
        before += n_faces
        if n_faces < min_faces or keep == 1.0:
            after += n_faces
            continue
        digest = _digest(model, mesh)
        if digest in _DECIMATED:
            after += n_faces
            continue
        target = max(int(min_faces), int(n_faces * keep))
        if (digest, target) not in _CACHE:
            _CACHE[digest, target] = _decimate(*_mesh_arrays(model, mesh), target)
        faces, normals, texcoords = _CACHE[digest, target]
        start, kept = int(model.mesh_faceadr[mesh]), len(faces)
        model.mesh_face[start : start + kept] = faces
        model.mesh_facenormal[start : start + kept] = normals
        model.mesh_facetexcoord[start : start + kept] = texcoords
        model.mesh_facenum[mesh] = kept
        _DECIMATED.add(_digest(model, mesh))
        meshes += 1
        after += kept
    return LowPolyReport(meshes, before, after)


def _mesh_arrays(model: Any, mesh: int) -> tuple[np.ndarray, ...]:
    start, n = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
    faces = model.mesh_face[start : start + n].astype(np.int64)
    normals = model.mesh_facenormal[start : start + n].astype(np.int64)
    texcoords = model.mesh_facetexcoord[start : start + n].astype(np.int64)
    positions = model.mesh_vert[int(model.mesh_vertadr[mesh]) + faces.ravel()]
    if int(model.mesh_texcoordadr[mesh]) >= 0:  # a corner's look: its texture coordinate, else its normal
        look = model.mesh_texcoord[int(model.mesh_texcoordadr[mesh]) + texcoords.ravel()]
    else:
        look = model.mesh_normal[int(model.mesh_normaladr[mesh]) + normals.ravel()]
    return (
        faces,
        normals,
        texcoords,
        positions,
        np.asarray(look, np.float64),
        int(model.mesh_texcoordadr[mesh]) >= 0,
    )


def _digest(model: Any, mesh: int) -> str:
    """The mesh as drawn (corner positions and looks, in face order), hashed."""
    faces, _, _, positions, look, _ = _mesh_arrays(model, mesh)
    return hashlib.sha1(positions.tobytes() + faces.tobytes() + look.tobytes()).hexdigest()


def _decimate(
    faces: np.ndarray,
    normals: np.ndarray,
    texcoords: np.ndarray,
    positions: np.ndarray,
    look: np.ndarray,
    textured: bool,
    target: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        import fast_simplification
    except ImportError as exc:  # installed with the libero extra
        raise ImportError(
            "render_mode='lowpoly' decimates meshes with fast_simplification, which is not installed: "
            "pip install 'stemvla[libero]' (or pip install fast-simplification)"
        ) from exc

    # MuJoCo stores a vertex per corner; weld corners at one position (and, when textured, one texture
    # coordinate) so the decimation sees a surface. A textured mesh is thereby cut along its texture
    # seams, and their border vertices are kept: a collapse across a seam would stretch the texture
    # over the face, and two sides decimated apart would open cracks.
    weld = np.concatenate([positions, look], axis=1) if textured else positions
    unique, point = np.unique(weld, axis=0, return_inverse=True)
    point = point.reshape(-1, 3)
    _, _, collapses = fast_simplification.simplify(
        unique[:, :3].astype(np.float64),
        point,
        target_count=target,
        return_collapses=True,
        preserve_border=textured,
    )
    survivor = np.arange(len(unique))
    for kept, removed in np.asarray(collapses, np.int64).reshape(-1, 2):  # in order: removed -> kept
        survivor[removed] = kept
    while not np.array_equal(survivor[survivor], survivor):  # follow chains to the last survivor
        survivor = survivor[survivor]
    moved_point = survivor[point]
    alive = (
        (moved_point[:, 0] != moved_point[:, 1])
        & (moved_point[:, 1] != moved_point[:, 2])
        & (moved_point[:, 0] != moved_point[:, 2])
    )
    corner_point = point.ravel()
    target_point = moved_point[alive].ravel()
    own = np.flatnonzero(alive.repeat(3))  # flat corner ids of the surviving faces
    chosen = own.copy()
    moved = np.flatnonzero(target_point != corner_point[own])
    if len(moved):
        # a corner whose vertex collapsed takes the look of the kept vertex's corner nearest its own
        order = np.argsort(corner_point, kind="stable")
        sorted_point = corner_point[order]
        first = np.searchsorted(sorted_point, target_point[moved], "left")
        count = np.searchsorted(sorted_point, target_point[moved], "right") - first
        width = int(min(count.max(), _MAX_CANDIDATES))
        candidates = order[first[:, None] + np.minimum(np.arange(width)[None, :], count[:, None] - 1)]
        distance = ((look[candidates] - look[own[moved]][:, None, :]) ** 2).sum(-1)
        chosen[moved] = candidates[np.arange(len(moved)), distance.argmin(1)]
    shape = (-1, 3)
    return (
        faces.ravel()[chosen].reshape(shape),
        normals.ravel()[chosen].reshape(shape),
        texcoords.ravel()[chosen].reshape(shape),
    )
