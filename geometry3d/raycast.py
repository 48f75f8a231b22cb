"""Ray casting against triangle meshes: trimesh's results, faster.

The virtual cameras of the world (`data_synth.scanner`) and the method's signed heights on a
raw scan (`minimal_autoavatar.observer`) cast rays at triangle meshes (the true surface, a
raw scan mesh). trimesh does this with embree when embreex is installed; the two functions
here return exactly what trimesh's embree path returns (same float32 scene, same float32
rays, same query; `all_hits` with a ``max_distance`` returns the part of it up to there), so
data built with either is the same bytes. They are only faster:

- no ``trimesh.Trimesh`` and its caches for a mesh that is used once;
- one embree device per process for every scene (creating one costs time);
- the mesh is copied into embree from Python floats and face tuples, which embreex reads
  element by element through Python indexing faster than numpy arrays (the tuples of a
  mesh whose faces were seen before are cached);
- `all_hits` can stop looking at ``max_distance`` along each ray (trimesh follows every
  ray through the whole mesh).

``python benchmarks/raycast.py`` measures both on tutorial frames: 2.2x faster than trimesh
for the cameras' first hits, 1.5x for the heights' crossings.

Without embreex both fall back to trimesh's numpy ray casting.
"""

from __future__ import annotations

import gc
from collections import OrderedDict

import numpy as np
import trimesh

try:  # trimesh's ray casting backend, when it is installed
    from embreex import rtcore_scene as _embree_scene
    from embreex.mesh_construction import TriangleMesh as _EmbreeTriangles
    from embreex.rtcore import EmbreeDevice as _EmbreeDevice
except ImportError:  # pragma: no cover - trimesh then casts rays in numpy
    _embree_scene = _EmbreeTriangles = _EmbreeDevice = None

__all__ = ["first_hits", "all_hits", "mesh_scale", "face_normals"]

# trimesh.ray.ray_pyembree: rays that hit a triangle step past its plane by this much
# (times the mesh's scale) before they are cast again.
_RAY_OFFSET_FACTOR = 1e-6
_RAY_OFFSET_FLOOR = 1e-8
_MAX_HITS = 100  # trimesh's default: no ray is followed through more triangles
_REACH_MARGIN = 1e-3  # how much farther than asked a ray with a reach may look


def mesh_scale(verts: np.ndarray, faces: np.ndarray) -> float:
    """``trimesh.Trimesh(verts, faces, process=False).scale``, without the Trimesh: the
    diagonal of the bounding box of the vertices that faces use (1 if that is ~0)."""
    referenced = np.zeros(len(verts), dtype=bool)
    referenced[faces] = True
    used = verts[referenced]
    extents = np.ptp(np.array([used.min(axis=0), used.max(axis=0)]), axis=0)
    scale = float((extents**2).sum() ** 0.5)
    return 1.0 if scale < trimesh.tol.zero else scale


def face_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``trimesh.Trimesh(verts, faces, process=False).face_normals``,
    without the Trimesh: unit normals (F, 3) float64, zero for a degenerate face."""
    tris = np.asarray(verts, dtype=np.float64)[faces]
    unit, valid = trimesh.triangles.normals(triangles=tris, crosses=trimesh.triangles.cross(tris))
    if valid.all():
        return unit
    normals = np.zeros((len(tris), 3))
    normals[valid] = unit
    return normals


# Faces as embree wants them, per face array: the true surface of every frame of a sequence
# has the same faces, so its scans reuse them.
_FACE_TUPLES: OrderedDict[bytes, np.ndarray] = OrderedDict()
_CACHED_FACE_ARRAYS = 8


def _face_tuples(faces: np.ndarray, cache: bool) -> np.ndarray:
    key = faces.tobytes() if cache else None
    if key in _FACE_TUPLES:
        _FACE_TUPLES.move_to_end(key)
        return _FACE_TUPLES[key]
    # Tens of thousands of new tuples would set off the garbage collector many times over,
    # each time walking every object of the process: it is paused while they are made
    # (tuples of ints hold no reference cycles).
    paused = gc.isenabled()
    gc.disable()
    try:
        columns = faces.astype(np.int32).T.tolist()
        tuples = np.fromiter(zip(*columns, strict=True), dtype=object, count=len(faces))
    finally:
        if paused:
            gc.enable()
    if cache:
        _FACE_TUPLES[key] = tuples
        if len(_FACE_TUPLES) > _CACHED_FACE_ARRAYS:
            _FACE_TUPLES.popitem(last=False)
    return tuples


_DEVICE = None


class _Scene:
    """One mesh in embree, as ``trimesh.ray.ray_pyembree`` builds it: vertices moved to
    their minimum and scaled to a 100-unit box, in float32; rays transformed the same way."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, cache_faces: bool):
        global _DEVICE
        if _DEVICE is None:
            _DEVICE = _EmbreeDevice()
        self.mesh_scale = mesh_scale(verts, faces)
        self.scale = float(100.0 / self.mesh_scale)
        self.origin = verts.min(axis=0)
        scaled = ((verts - self.origin) * self.scale).astype(np.float32)
        self.scene = _embree_scene.EmbreeScene(_DEVICE)
        _EmbreeTriangles(self.scene, scaled.astype(object), _face_tuples(faces, cache_faces))

    def run(self, origins: np.ndarray, directions: np.ndarray, reach=None) -> np.ndarray:
        """Index of the first triangle each ray hits, -1 for none; with reach (R,), metres,
        only triangles up to about that far along the ray (a little farther) count."""
        scaled = (origins - self.origin) * self.scale
        if reach is not None:
            # A relative margin for the float32 ray, an absolute one for a reach near zero.
            reach = (reach * (1 + _REACH_MARGIN) + _REACH_MARGIN * self.mesh_scale) * self.scale
            reach = reach.astype(np.float32)
        return self.scene.run(scaled.astype(np.float32), directions.astype(np.float32), dists=reach)


def _use_embree() -> bool:
    return _embree_scene is not None and trimesh.ray.has_embree


def _rays(verts, faces, origins, directions):
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    origins = np.array(origins, dtype=np.float64)
    directions = np.array(directions, dtype=np.float64)
    if origins.shape != directions.shape or origins.ndim != 2 or origins.shape[1] != 3:
        raise ValueError(
            f"origins and directions must both be (R, 3), got {origins.shape} and "
            f"{directions.shape}."
        )
    return verts, faces, origins, trimesh.util.unitize(directions)


def first_hits(verts, faces, origins, directions) -> tuple[np.ndarray, np.ndarray]:
    """(triangle, ray) index pairs, one for every ray that hits the mesh, of the first
    triangle it hits: ``trimesh.Trimesh(verts, faces, process=False).ray.intersects_id(
    origins, directions, multiple_hits=False)``.

    verts (V, 3), faces (F, 3), origins and directions (R, 3) (directions need not be unit).
    The face tuples are cached: call it again with the same faces and it is faster.
    """
    verts, faces, origins, directions = _rays(verts, faces, origins, directions)
    if not _use_embree():
        mesh = trimesh.Trimesh(verts, faces, process=False)
        tri, ray = mesh.ray.intersects_id(origins, directions, multiple_hits=False)
        return np.asarray(tri), np.asarray(ray)
    query = _Scene(verts, faces, cache_faces=True).run(origins, directions)
    ray = np.flatnonzero(query != -1)
    return query[ray].astype(np.int64), ray


def all_hits(
    verts, faces, origins, directions, max_distance: float = np.inf, normals=None
) -> tuple[np.ndarray, np.ndarray]:
    """(triangle, ray) index pairs of every triangle every ray crosses, in the order of
    ``trimesh.Trimesh(verts, faces, process=False).ray.intersects_id(origins, directions,
    multiple_hits=True)``, whose algorithm this is, step for step.

    Each ray is cast, stepped just past the plane of the triangle it hit, and cast again,
    until it hits nothing. max_distance (metres): embree looks for triangles only up to about
    this far along each ray (``tfar``), so every hit up to ``max_distance`` is returned, in
    fewer and cheaper passes, and hits a little beyond it may be; with the default (inf) the
    result is trimesh's, whole. normals: ``face_normals(verts, faces)`` if the caller has
    them already. Meant for a mesh used once (its faces are not cached).
    """
    verts, faces, origins, directions = _rays(verts, faces, origins, directions)
    if not (max_distance > 0):
        raise ValueError(f"max_distance must be > 0 (metres, or inf), got {max_distance!r}.")
    if not _use_embree():
        mesh = trimesh.Trimesh(verts, faces, process=False)
        tri, ray = mesh.ray.intersects_id(origins, directions, multiple_hits=True)
        return np.asarray(tri), np.asarray(ray)
    scene = _Scene(verts, faces, cache_faces=False)
    if normals is None:
        normals = face_normals(verts, faces)
    start = origins.copy()
    limited = bool(np.isfinite(max_distance))
    base_offset = max(_RAY_OFFSET_FLOOR, scene.mesh_scale * _RAY_OFFSET_FACTOR)
    offsets = directions * base_offset
    tris, rays = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    last_hit = np.full(len(origins), -1, dtype=np.int64)
    live = np.arange(len(origins))
    for _ in range(_MAX_HITS):
        if limited:  # what is left of each ray's reach: triangles beyond it are not searched
            along = np.einsum("ij,ij->i", origins[live] - start[live], directions[live])
            query = scene.run(origins[live], directions[live], reach=max_distance - along)
        else:
            query = scene.run(origins[live], directions[live])
        hit = query != -1
        if not hit.any():
            break
        hit_rays, hit_tris = live[hit], query[hit]
        # A ray that hits the triangle it hit last time is stuck on it: it steps further.
        stuck = last_hit[hit_rays] == hit_tris
        last_hit[hit_rays] = hit_tris
        ok_rays, ok_tris, stuck_rays = hit_rays[~stuck], hit_tris[~stuck], hit_rays[stuck]
        points, valid = trimesh.intersections.planes_lines(
            plane_origins=verts[faces[ok_tris, 0]],
            plane_normals=normals[ok_tris],
            line_origins=origins[ok_rays],
            line_directions=directions[ok_rays],
        )
        ok_rays, ok_tris = ok_rays[valid], ok_tris[valid]
        tris.append(ok_tris)
        rays.append(ok_rays)
        origins[ok_rays] = points + offsets[ok_rays]
        offsets[ok_rays] = directions[ok_rays] * base_offset
        offsets[stuck_rays] *= 2.0
        origins[stuck_rays] += offsets[stuck_rays]
        # Rays that missed (or hit nothing within their reach) or grazed a plane are done.
        live = np.concatenate([ok_rays, stuck_rays])
    return np.concatenate(tris), np.concatenate(rays)
