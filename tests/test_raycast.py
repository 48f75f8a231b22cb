"""geometry3d.raycast against trimesh's own ray casting, on a sphere, a torus, the
posed body and a raw scan (overlapping sheets, holes, flying pixels)."""

import numpy as np
import pytest
import torch
import trimesh

from data_synth.body import build_template, pose_template
from data_synth.motions import make_motion
from data_synth.scanner import ScannerConfig, scan_mesh
from geometry3d import raycast

needs_embree = pytest.mark.skipif(not raycast._use_embree(), reason="embreex is not installed")


@pytest.fixture(scope="module")
def body():
    template = build_template("A", "tiny")
    motion = make_motion("jumping_jacks", 40, seed=3)
    with torch.no_grad():
        verts, normals = pose_template(template, motion.local_quats[-1:], motion.root_trans[-1:])
    return verts[0].double().numpy(), template.faces.numpy(), normals[0].double().numpy()


@pytest.fixture(scope="module")
def meshes(body):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    torus = trimesh.creation.torus(major_radius=0.4, minor_radius=0.12)
    scan = scan_mesh(body[0], body[1], ScannerConfig(image_size=(96, 72)), np.random.default_rng(1))
    return {
        "sphere": (sphere.vertices, sphere.faces),
        "torus": (torus.vertices, torus.faces),
        "body": body[:2],
        "scan": (scan.points.astype(np.float64), scan.faces),
    }


def _rays(verts, n=20000, seed=5):
    """Rays from all around the mesh towards points near its centre."""
    rng = np.random.default_rng(seed)
    centre = verts.mean(axis=0)
    origins = centre + rng.normal(size=(n, 3)) * 2.0
    directions = centre + rng.normal(size=(n, 3)) * 0.3 - origins
    return origins, directions  # not unit: both functions normalise them, as trimesh does


def _trimesh_hits(verts, faces, origins, directions, multiple_hits):
    mesh = trimesh.Trimesh(np.asarray(verts, float), faces, process=False)
    tri, ray = mesh.ray.intersects_id(origins, directions, multiple_hits=multiple_hits)
    return np.asarray(tri), np.asarray(ray)


def _distances(verts, faces, tri, ray, origins, directions):
    """Distance along each ray to the plane of the triangle it hit."""
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    normals = raycast.face_normals(verts, faces)[tri]
    corner = np.asarray(verts, float)[faces[tri, 0]]
    return np.einsum("ij,ij->i", corner - origins[ray], normals) / np.einsum(
        "ij,ij->i", unit[ray], normals
    )


@pytest.mark.parametrize("name", ["sphere", "torus", "body", "scan"])
def test_first_hits_are_trimeshs(meshes, name):
    verts, faces = meshes[name]
    origins, directions = _rays(verts)
    want = _trimesh_hits(verts, faces, origins, directions, multiple_hits=False)
    for _ in range(2):  # the second call takes the cached face tuples
        tri, ray = raycast.first_hits(verts, faces, origins, directions)
        assert len(ray) > 1000
        assert np.array_equal(tri, want[0]) and np.array_equal(ray, want[1])


@pytest.mark.parametrize("name", ["sphere", "torus", "body", "scan"])
def test_all_hits_are_trimeshs(meshes, name):
    verts, faces = meshes[name]
    origins, directions = _rays(verts, n=5000)
    want_tri, want_ray = _trimesh_hits(verts, faces, origins, directions, multiple_hits=True)
    tri, ray = raycast.all_hits(verts, faces, origins, directions)
    # in and out of a sphere; through both sides of a torus, several limbs, several sheets
    assert np.bincount(want_ray).max() >= (2 if name == "sphere" else 4)
    assert np.array_equal(tri, want_tri) and np.array_equal(ray, want_ray)


@needs_embree
@pytest.mark.parametrize("name", ["torus", "body", "scan"])
def test_all_hits_within_max_distance_are_all_there(meshes, name):
    verts, faces = meshes[name]
    origins, directions = _rays(verts, n=5000)
    want_tri, want_ray = _trimesh_hits(verts, faces, origins, directions, multiple_hits=True)
    t_want = _distances(verts, faces, want_tri, want_ray, origins, directions)
    max_distance = float(np.median(t_want))  # about half of the hits lie beyond it
    tri, ray = raycast.all_hits(verts, faces, origins, directions, max_distance=max_distance)
    t = _distances(verts, faces, tri, ray, origins, directions)
    got = set(zip(ray.tolist(), tri.tolist(), strict=True))
    near = t_want <= max_distance
    # Every crossing up to max_distance is found, nothing that trimesh does not find is, and
    # what lies beyond is at most a sliver (the reach's margin).
    assert set(zip(want_ray[near].tolist(), want_tri[near].tolist(), strict=True)) <= got
    assert got <= set(zip(want_ray.tolist(), want_tri.tolist(), strict=True))
    assert len(got) == len(ray) < 0.75 * len(want_ray)
    margin = raycast._REACH_MARGIN
    assert t.max() <= max_distance * (1 + 2 * margin) + 2 * margin * raycast.mesh_scale(
        *meshes[name]
    )


def test_mesh_scale_and_face_normals_are_trimeshs(body):
    verts, faces = body[:2]
    verts = np.vstack((verts, [[5.0, 5.0, 5.0]]))  # an unused vertex stays out of the box
    faces = np.vstack((faces, [[0, 0, 1]]))  # a degenerate face gets a zero normal
    mesh = trimesh.Trimesh(verts, faces, process=False)
    assert raycast.mesh_scale(verts, faces) == mesh.scale
    normals = raycast.face_normals(verts, faces)
    assert np.array_equal(normals, mesh.face_normals) and not normals[-1].any()


def test_without_embree_trimesh_casts_the_rays(meshes, monkeypatch):
    verts, faces = meshes["sphere"]
    origins, directions = _rays(verts, n=500)
    want_first = raycast.first_hits(verts, faces, origins, directions)
    monkeypatch.setattr(raycast, "_use_embree", lambda: False)
    tri, ray = raycast.first_hits(verts, faces, origins, directions)
    assert np.array_equal(np.sort(ray), np.sort(want_first[1]))
    tri, ray = raycast.all_hits(verts, faces, origins, directions, max_distance=10.0)
    counts = np.bincount(ray, minlength=len(origins))
    assert np.array_equal(np.flatnonzero(counts), np.sort(want_first[1]))
    assert counts.max() == 2 and (counts == 2).sum() > 0.95 * len(want_first[1])  # in and out


def test_bad_rays_are_refused(meshes):
    verts, faces = meshes["sphere"]
    with pytest.raises(ValueError, match="origins and directions must both be"):
        raycast.first_hits(verts, faces, np.zeros((4, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="origins and directions must both be"):
        raycast.all_hits(verts, faces, np.zeros((4, 2)), np.ones((4, 2)))
    with pytest.raises(ValueError, match="max_distance must be > 0"):
        raycast.all_hits(verts, faces, np.zeros((4, 3)), np.ones((4, 3)), max_distance=0.0)
    with pytest.raises(ValueError, match="max_distance must be > 0"):
        raycast.all_hits(verts, faces, np.zeros((4, 3)), np.ones((4, 3)), max_distance=np.nan)
