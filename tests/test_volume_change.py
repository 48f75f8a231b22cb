"""The volume-change metric (Table 1 (b)): the cube's samples, the inside tests, the change.

Against analytic shapes (a sphere whose radius grows by a known amount, a sphere with a cap
cut off), an independent solid-angle formula (L'Huilier's) and trimesh's ``contains``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from minimal_autoavatar.metrics import (
    VOLUME_CUBE,
    VOLUME_SAMPLES,
    cube_offsets,
    inside_closed_mesh,
    scan_to_mesh_distance,
    volume_change,
    volume_change_error,
    volume_descriptor,
    winding_numbers,
)
from minimal_autoavatar.model import FROZEN_PARTS


def lhuilier_winding_numbers(points, verts, faces) -> np.ndarray:
    """Brute force, by another formula: each triangle's solid angle is the spherical excess
    E of its projection on the unit sphere around the point, tan(E / 4) =
    sqrt(tan(s / 2) tan((s - a) / 2) tan((s - b) / 2) tan((s - c) / 2)), a, b, c its arc
    lengths, s their half sum; the sign is that of the triple product."""
    out = []
    for p in np.asarray(points, np.float64):
        r = np.asarray(verts, np.float64)[faces] - p  # (F, 3, 3)
        u = r / np.linalg.norm(r, axis=2, keepdims=True)
        arc = [
            np.arccos(np.clip((u[:, i] * u[:, j]).sum(1), -1, 1))
            for i, j in ((1, 2), (2, 0), (0, 1))
        ]
        s = sum(arc) / 2
        t = np.tan(s / 2) * np.prod([np.tan((s - x) / 2) for x in arc], axis=0)
        excess = 4 * np.arctan(np.sqrt(np.clip(t, 0, None)))
        sign = np.sign(np.einsum("fi,fi->f", r[:, 0], np.cross(r[:, 1], r[:, 2])))
        out.append((sign * excess).sum() / (4 * math.pi))
    return np.array(out)


@pytest.fixture(scope="module")
def shapes():
    return {
        "sphere": trimesh.creation.icosphere(subdivisions=3, radius=0.3),
        "torus": trimesh.creation.torus(major_radius=0.3, minor_radius=0.1),
        "capsule": trimesh.creation.capsule(height=0.4, radius=0.12),
    }


def test_cube_offsets_fill_the_cube_the_same_way_every_time():
    off = cube_offsets(500, samples=40, side=0.05, seed=3)
    assert off.shape == (500, 40, 3)
    assert np.abs(off).max() <= 0.025
    np.testing.assert_allclose(off.mean((0, 1)), 0, atol=5e-4)
    np.testing.assert_allclose(off.reshape(-1, 3).var(0), 0.05**2 / 12, rtol=0.03)  # uniform
    np.testing.assert_array_equal(off, cube_offsets(500, samples=40, side=0.05, seed=3))
    assert not np.array_equal(off, cube_offsets(500, samples=40, side=0.05, seed=4))
    assert cube_offsets(7).shape == (7, VOLUME_SAMPLES, 3)
    assert np.abs(cube_offsets(7)).max() <= VOLUME_CUBE / 2
    for bad in (dict(n_vertices=0), dict(n_vertices=3, samples=0), dict(n_vertices=3, side=-1)):
        with pytest.raises(ValueError, match="must be"):
            cube_offsets(**bad)


def test_winding_numbers_are_the_exact_sum_and_trimesh_contains_on_closed_meshes(shapes):
    rng = np.random.default_rng(0)
    for name, mesh in shapes.items():
        q = rng.uniform(-0.45, 0.45, size=(3000, 3))
        w = winding_numbers(q, mesh.vertices, mesh.faces)
        exact = lhuilier_winding_numbers(q[:300], mesh.vertices, mesh.faces)
        np.testing.assert_allclose(w[:300], exact, atol=0.03, err_msg=name)
        np.testing.assert_allclose(exact, np.round(exact), atol=1e-6, err_msg=name)  # 0 or 1
        inside = mesh.contains(q)
        assert 0.02 < inside.mean() < 0.98, name  # both kinds of points are tested
        np.testing.assert_array_equal(w >= 0.5, inside, err_msg=name)
        np.testing.assert_array_equal(inside_closed_mesh(q, mesh.vertices, mesh.faces), inside)


def test_inside_closed_mesh_is_the_analytic_inside_away_from_the_facets():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    q = np.random.default_rng(1).uniform(-0.4, 0.4, size=(20000, 3))
    r = np.linalg.norm(q, axis=1)
    clear = np.abs(r - 0.3) > 1e-3  # the facets lie within 0.2 mm of the sphere
    inside = inside_closed_mesh(q, sphere.vertices, sphere.faces)
    np.testing.assert_array_equal(inside[clear], (r < 0.3)[clear])
    torus = trimesh.creation.torus(major_radius=0.25, minor_radius=0.08, major_sections=128,
                                   minor_sections=64)  # fmt: skip
    tube = np.hypot(np.hypot(q[:, 0], q[:, 1]) - 0.25, q[:, 2])
    clear = np.abs(tube - 0.08) > 1e-3
    inside = inside_closed_mesh(q, torus.vertices, torus.faces)
    np.testing.assert_array_equal(inside[clear], (tube < 0.08)[clear])


def test_the_winding_number_of_an_open_sphere_is_the_solid_angle_it_covers():
    """A sphere with a polar cap of half-angle theta cut off covers, seen from its centre,
    all but the cap's solid angle 2 pi (1 - cos theta): w = (1 + cos theta) / 2; inside
    means w >= 1/2 as long as less than a hemisphere is missing."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    centres = sphere.vertices[sphere.faces].mean(1)
    for theta in (0.3, 1.0, 1.4, 1.8):
        keep = centres[:, 2] / 0.3 < math.cos(theta)
        w = winding_numbers(np.zeros((1, 3)), sphere.vertices, sphere.faces[keep])[0]
        assert w == pytest.approx((1 + math.cos(theta)) / 2, abs=0.01), theta
    far = winding_numbers(np.array([[3.0, 0, 0]]), sphere.vertices, sphere.faces[keep])[0]
    assert abs(far) < 0.01


def test_a_growing_sphere_changes_the_inside_fraction_by_its_cross_section():
    """Around a point of a sphere of radius R, a cube of side s whose centre stays there
    while R grows by delta (delta, s << R) gains the volume delta A(n) s^2 inside, A(n) the
    area of the unit cube's central cross-section normal to the sphere's normal n: 1 along
    an axis, sqrt(2) along a face diagonal, 3 sqrt(3) / 4 along the space diagonal."""
    R, s, delta, S = 1.0, VOLUME_CUBE, 0.002, 40000
    normals = np.array([[1, 0, 0], [1, 1, 0], [1, 1, 1]], np.float64)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    areas = np.array([1, math.sqrt(2), 3 * math.sqrt(3) / 4])
    offsets = cube_offsets(3, samples=S, side=s, seed=0)
    points = R * normals[:, None] + offsets  # (3, S, 3)
    r = np.linalg.norm(points, axis=2)
    d = volume_descriptor(np.stack([r < R, r < R + delta]))  # (2 frames, 3 vertices)
    change = volume_change(d)[0]
    expected = delta * areas / s
    sigma = np.sqrt(expected * (1 - expected) / S)
    np.testing.assert_array_less(np.abs(change - expected), 4 * sigma)
    np.testing.assert_allclose(d[0], 0.5, atol=0.01)  # half the cube is inside
    # The same through the meshed sphere, as a prediction or a reference is tested.
    meshes = [trimesh.creation.icosphere(subdivisions=6, radius=x) for x in (R, R + delta)]
    inside = [inside_closed_mesh(points.reshape(-1, 3), m.vertices, m.faces) for m in meshes]
    d_mesh = volume_descriptor(np.stack(inside).reshape(2, 3, S))
    np.testing.assert_allclose(volume_change(d_mesh)[0], change, atol=4 * sigma.max())


def test_volume_change_error_compares_the_changes_not_the_volumes():
    rng = np.random.default_rng(2)
    ref = rng.integers(0, 11, size=(6, 50)) / 10
    assert volume_change(ref).shape == (5, 50)
    np.testing.assert_allclose(volume_change([[0.1, 0.5], [0.3, 0.5], [0.2, 0.7]]),
                               [[0.2, 0.0], [-0.1, 0.2]])  # fmt: skip
    # The changes' squared difference, per pair of adjacent frames.
    np.testing.assert_allclose(
        volume_change_error(
            [[0.1, 0.5], [0.3, 0.5], [0.2, 0.7]], [[0.0, 0.5], [0.0, 0.6], [0.3, 0.6]]
        ),
        [(0.2**2 + 0.1**2) / 2, (0.4**2 + 0.2**2) / 2],
    )
    np.testing.assert_array_equal(volume_change_error(ref, ref), np.zeros(5))
    # A prediction offset by a constant volume has the reference's changes: no error.
    np.testing.assert_allclose(volume_change_error(ref, np.clip(ref, 0, 1) + 0.3), 0, atol=1e-12)
    # A prediction that never changes (Hold) pays the reference's whole change.
    held = np.repeat(ref[:1], 6, axis=0)
    np.testing.assert_allclose(
        volume_change_error(ref, held), (volume_change(ref) ** 2).mean(1), rtol=1e-12
    )
    mask = np.zeros(50, bool)
    mask[:10] = True
    np.testing.assert_allclose(
        volume_change_error(ref, held, mask), (volume_change(ref)[:, :10] ** 2).mean(1)
    )
    with pytest.raises(ValueError, match="same shape"):
        volume_change_error(ref, ref[:, :10])
    with pytest.raises(ValueError, match=r"vertices must be a \(50,\) bool mask"):
        volume_change_error(ref, ref, np.ones(49, bool))
    with pytest.raises(ValueError, match="K >= 2"):
        volume_change(ref[:1])
    with pytest.raises(ValueError, match="bool array"):
        volume_descriptor(ref)


def test_bad_meshes_and_points_are_named():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(ValueError, match=r"points must be finite and have shape \(P, 3\)"):
        winding_numbers(np.zeros((4, 2)), sphere.vertices, sphere.faces)
    with pytest.raises(ValueError, match="faces must index verts"):
        winding_numbers(np.zeros((4, 3)), sphere.vertices, sphere.faces + 100)
    with pytest.raises(ValueError, match="F >= 1"):
        inside_closed_mesh(np.zeros((4, 3)), sphere.vertices, np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="points must be finite"):
        inside_closed_mesh(np.full((4, 3), np.nan), sphere.vertices, sphere.faces)


def test_the_scans_winding_numbers_see_the_body_through_its_holes(tiny_dataset):
    """On a raw scan (open: holes, unseen soles and crown) the cubes' points inside by the
    winding number agree with the true surface's exact inside nearly everywhere: they
    differ only within the scan's noise of the surface and across its holes."""
    ds = tiny_dataset
    clip = ds.splits["extrapolation"][0]
    tpl = ds.template(clip.subject)
    body = ~tpl.part_mask(*FROZEN_PARTS).numpy()
    frame = clip.start + 10
    true = ds.true_surface(clip.subject, clip.motion)[frame].numpy()
    points = (true[body][:, None] + cube_offsets(int(body.sum()))).reshape(-1, 3)
    exact = inside_closed_mesh(points, true, tpl.faces.numpy())
    np.testing.assert_array_equal(winding_numbers(points, true, tpl.faces.numpy()) >= 0.5, exact)
    scan = ds.scan(clip.subject, clip.motion, frame)
    w = winding_numbers(points, scan.points, scan.faces)
    assert not trimesh.Trimesh(scan.points, scan.faces, process=False).is_watertight
    agree = ((w >= 0.5) == exact).mean()
    assert agree > 0.85, agree
    # Far from the surface the scan's inside is the body's: the disagreements lie close to it.
    depth = scan_to_mesh_distance(points, true, tpl.faces.numpy())
    wrong = (w >= 0.5) != exact
    assert wrong[depth > 0.01].mean() < wrong[depth < 0.005].mean() / 3
