"""Marching cubes on analytic SDFs: accuracy, topology, orientation, and the saving of the
coarse-to-fine evaluation over a dense grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from minimal_autoavatar.meshing import CountedSDF, dense_grid_mesh, extract_mesh, make_grid

CENTRE = torch.tensor([0.1, -0.05, 0.2])


def sphere(q, radius=0.43):
    return (q - CENTRE).norm(dim=-1) - radius


def torus(q, major=0.5, minor=0.12):
    p = q - CENTRE
    ring = torch.sqrt(p[:, 0] ** 2 + p[:, 2] ** 2) - major
    return torch.sqrt(ring**2 + p[:, 1] ** 2) - minor


SPHERE_BOUNDS = (CENTRE.numpy() - 0.55, CENTRE.numpy() + 0.55)
TORUS_BOUNDS = (CENTRE.numpy() - [0.7, 0.2, 0.7], CENTRE.numpy() + [0.7, 0.2, 0.7])


@pytest.mark.parametrize(
    ("fn", "bounds", "volume", "euler"),
    [
        (sphere, SPHERE_BOUNDS, 4 / 3 * math.pi * 0.43**3, 2),
        (torus, TORUS_BOUNDS, 2 * math.pi**2 * 0.5 * 0.12**2, 0),
    ],
)
def test_mesh_is_on_the_surface_closed_and_outward(fn, bounds, volume, euler):
    verts, faces = extract_mesh(fn, bounds, resolution=64, coarse=16)
    voxel = make_grid(bounds, 64).voxel
    assert verts.dtype == np.float32 and faces.dtype == np.int64 and faces.shape[1] == 3
    assert fn(torch.from_numpy(verts)).abs().max() < voxel / 2
    mesh = trimesh.Trimesh(verts, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.euler_number == euler
    assert mesh.volume > 0  # outward normals give a positive signed volume
    assert abs(mesh.volume - volume) < 0.03 * volume
    # Normals agree with grad f: outwards.
    centres = torch.tensor(mesh.triangles_center, dtype=torch.float32).requires_grad_(True)
    (grad,) = torch.autograd.grad(fn(centres).sum(), centres)
    assert (np.einsum("ij,ij->i", mesh.face_normals, grad.numpy()) > 0.5).mean() > 0.99


def test_coarse_to_fine_matches_dense_with_far_fewer_evaluations():
    for fn, bounds in ((sphere, SPHERE_BOUNDS), (torus, TORUS_BOUNDS)):
        fine, dense = CountedSDF(fn), CountedSDF(fn)
        v, f = extract_mesh(fine, bounds, resolution=128, coarse=16)
        vd, fd = dense_grid_mesh(dense, bounds, resolution=128, coarse=16)
        shape = make_grid(bounds, 128, 8).shape
        assert dense.calls == shape[0] * shape[1] * shape[2]
        # 11x fewer evaluations for the sphere, 5.5x for the torus
        assert dense.calls > 5 * fine.calls, (dense.calls, fine.calls)
        # Same grid, every cell crossed by the surface evaluated: the same mesh.
        hausdorff = max(cKDTree(vd).query(v)[0].max(), cKDTree(v).query(vd)[0].max())
        assert hausdorff < 1e-5 and len(f) == len(fd)


def test_thin_features_between_coarse_points_are_found():
    """A 2 cm ball inside a 7 cm coarse cell: no coarse point changes sign, but the band
    |f| < cell diagonal marks its cell."""
    small = torch.tensor([0.013, 0.021, -0.017])

    def fn(q):
        return (q - small).norm(dim=-1) - 0.02

    bounds = ([-0.55, -0.55, -0.55], [0.55, 0.55, 0.55])
    v, f = extract_mesh(fn, bounds, resolution=128, coarse=16)
    vd, fd = dense_grid_mesh(fn, bounds, resolution=128, coarse=16)
    assert len(v) == len(vd) > 0
    assert np.abs(np.linalg.norm(v - small.numpy(), axis=1) - 0.02).max() < 0.005


def test_steeper_fields_need_a_larger_lipschitz_bound():
    def steep(q):
        return 3.0 * sphere(q)

    v, f = extract_mesh(steep, SPHERE_BOUNDS, resolution=64, coarse=16, lipschitz=3.0)
    vd, fd = dense_grid_mesh(steep, SPHERE_BOUNDS, resolution=64, coarse=16)
    assert len(f) == len(fd)


def test_grid_has_cubic_voxels_and_covers_the_bounds():
    bounds = ([-0.7, 0.0, -0.2], [0.7, 1.8, 0.3])  # a standing body's box
    grid = make_grid(bounds, 128, 8)
    assert grid.cells[1] == 128 and all(c % 8 == 0 for c in grid.cells)
    assert np.isclose(grid.voxel, 1.8 / 128)
    top = grid.origin + np.asarray(grid.cells) * grid.voxel
    assert (grid.origin <= np.asarray(bounds[0]) + 1e-9).all()
    assert (top >= np.asarray(bounds[1]) - 1e-9).all()


def test_empty_field_is_an_error():
    with pytest.raises(ValueError, match="no zero crossing"):
        extract_mesh(lambda q: q.norm(dim=-1) + 1.0, SPHERE_BOUNDS, resolution=32)
    with pytest.raises(ValueError, match="no zero crossing"):
        dense_grid_mesh(lambda q: -torch.ones(len(q)), SPHERE_BOUNDS, resolution=32)


def test_bad_arguments():
    with pytest.raises(ValueError, match="resolution must be coarse x a power of 2"):
        extract_mesh(sphere, SPHERE_BOUNDS, resolution=100, coarse=16)
    with pytest.raises(ValueError, match="resolution must be coarse x a power of 2"):
        extract_mesh(sphere, SPHERE_BOUNDS, resolution=8, coarse=16)
    with pytest.raises(ValueError, match="bounds must be"):
        extract_mesh(sphere, ([0, 0, 0], [1, -1, 1]), resolution=32)
    with pytest.raises(ValueError, match="sdf_fn must map"):
        extract_mesh(lambda q: q[:, :1], SPHERE_BOUNDS, resolution=32)
    with pytest.raises(ValueError, match="NaN"):
        extract_mesh(lambda q: q[:, 0] / 0 * 0, SPHERE_BOUNDS, resolution=32)
    with pytest.raises(TypeError, match="sdf_fn must be a function"):
        extract_mesh(None, SPHERE_BOUNDS)
