"""The raw scanner on analytic shapes (sphere, torus). The noiseless mesh is the truth: casting
each scan point's own ray again against it gives the true depth and incidence, so every defect
of the scan (noise, holes, dropout, outliers) can be measured against its configured value."""

import dataclasses
import math

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from data_synth.scanner import (
    Scan,
    ScannerConfig,
    expected_depth_sigma,
    grazing_keep_probability,
    pixel_footprint,
    sample_scan_surface,
    scan_mesh,
    scan_to_trimesh,
)

RADIUS = 0.3


@pytest.fixture(scope="module")
def sphere_mesh():
    return trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)


@pytest.fixture(scope="module")
def sphere(sphere_mesh):
    return np.asarray(sphere_mesh.vertices), np.asarray(sphere_mesh.faces)


@pytest.fixture(scope="module")
def scan(sphere):
    return scan_mesh(*sphere, ScannerConfig(), np.random.default_rng(0))


def depth_error(scan: Scan, mesh: trimesh.Trimesh, config: ScannerConfig):
    """Per point: (measured - true depth) / configured sigma, and the incidence angle.

    The truth comes from casting each point's own ray again against the noiseless mesh; a
    ray that no longer meets it (an outlier pushed off the silhouette) gives NaN.
    """
    origin = scan.camera_centers[scan.camera].astype(np.float64)
    to_point = scan.points - origin
    range_meas = np.linalg.norm(to_point, axis=1)
    ray = to_point / range_meas[:, None]
    tri, idx, loc = mesh.ray.intersects_id(origin, ray, multiple_hits=False, return_locations=True)
    range_true = np.full(len(ray), np.nan)
    range_true[idx] = np.linalg.norm(loc - origin[idx], axis=1)
    incidence = np.full(len(ray), np.nan)
    incidence[idx] = np.arccos(np.abs(np.einsum("nk,nk->n", mesh.face_normals[tri], ray[idx])))
    cos_axis = np.einsum("nk,nk->n", ray, scan.camera_forward[scan.camera])
    sigma = expected_depth_sigma(range_true * cos_axis, config)
    return (range_meas - range_true) * cos_axis / sigma, incidence


def distance_to_front(scan: Scan) -> float:
    """Typical depth of the sphere's visible half: the camera distance minus half a radius."""
    return float(np.linalg.norm(scan.camera_centers, axis=1).mean()) - 0.5 * RADIUS


def test_output_types_and_shapes(scan):
    p = len(scan.points)
    assert p > 1000
    assert scan.points.shape == (p, 3) and scan.points.dtype == np.float32
    assert scan.normals.shape == (p, 3) and scan.normals.dtype == np.float32
    assert scan.camera.shape == (p,) and scan.camera.dtype == np.int8
    assert scan.faces.dtype == np.int32 and scan.faces.shape[1] == 3
    assert scan.faces.min() >= 0 and scan.faces.max() < p
    assert np.allclose(np.linalg.norm(scan.normals, axis=1), 1.0, atol=1e-5)
    # Every camera of the ring sees the sphere.
    assert set(np.unique(scan.camera)) == set(range(ScannerConfig().num_cameras))


def test_points_per_frame_match_the_spheres_projected_discs(scan):
    """Each camera sees the sphere as a disc of radius focal * tan(asin(R / D)) pixels; a
    pixel at a fraction rho of that radius sees the surface at an incidence of about
    asin(rho) (D >> R), so grazing dropout keeps the integral of keep(asin(rho)) 2 rho d rho
    of the disc, and the holes take hole_fraction of what is left."""
    config = ScannerConfig()
    distance = np.linalg.norm(scan.camera_centers.astype(np.float64), axis=1)
    focal = (config.image_size[0] / 2) / math.tan(config.fov_y / 2)
    disc = np.pi * (focal * np.tan(np.arcsin(RADIUS / distance))) ** 2
    rho = (np.arange(100000) + 0.5) / 100000  # midpoint rule on [0, 1]
    kept = np.mean(grazing_keep_probability(np.arcsin(rho), config) * 2 * rho)
    expected = disc.sum() * kept * (1 - config.hole_fraction)
    assert abs(len(scan.points) / expected - 1) < 0.04, (len(scan.points), expected)


def test_expected_depth_sigma_is_millimetre_level():
    sigma = expected_depth_sigma(np.array([1.0, 2.5]), ScannerConfig())
    assert 1e-3 < sigma[1] < 3e-3 and sigma[0] < sigma[1]


@pytest.mark.parametrize("distance", [2.5, 4.0])
def test_depth_noise_matches_configured_sigma(sphere, sphere_mesh, distance):
    config = ScannerConfig(distance=distance, outlier_fraction=0.0)
    scan = scan_mesh(*sphere, config, np.random.default_rng(1))
    err, _ = depth_error(scan, sphere_mesh, config)
    err = err[np.isfinite(err)]
    assert len(err) > 0.99 * len(scan.points)
    assert abs(np.mean(err)) < 0.1
    assert 0.8 < np.std(err) < 1.2


def test_outlier_fraction_matches_config(sphere, sphere_mesh):
    config = ScannerConfig(outlier_fraction=0.01)
    n_points = n_far = expected = 0.0
    for seed in (2, 3):
        scan = scan_mesh(*sphere, config, np.random.default_rng(seed))
        err, _ = depth_error(scan, sphere_mesh, config)
        err = np.where(np.isfinite(err), err, np.inf)  # a ray pushed off the sphere: outlier
        n_points += len(err)
        n_far += np.sum(np.abs(err) > 8.0)
        # An outlier shift s ~ U(-m, m) along the ray exceeds 8 sigma (in depth) with
        # probability 1 - 8 sigma / (m cos_axis); cos_axis ~ 1 near the image centre.
        sigma = expected_depth_sigma(np.full(len(err), distance_to_front(scan)), config)
        expected += config.outlier_fraction * np.sum(1 - 8 * sigma / config.outlier_max_offset)
    assert 0.75 * expected < n_far < 1.3 * expected
    assert abs(n_far / n_points - config.outlier_fraction) < 0.004


def test_hole_fraction_matches_config(sphere):
    # Freeze everything else that removes or moves pixels, so both runs see the same hits.
    still = ScannerConfig(
        pixel_jitter=0.0, position_jitter=0.0, outlier_fraction=0.0,
        grazing_start=math.radians(89.0), grazing_max=math.radians(90.0),
    )  # fmt: skip
    full = scan_mesh(
        *sphere, dataclasses.replace(still, hole_fraction=0.0), np.random.default_rng(4)
    )
    holed = scan_mesh(
        *sphere, dataclasses.replace(still, hole_fraction=0.06), np.random.default_rng(4)
    )
    removed = 1.0 - len(holed.points) / len(full.points)
    assert abs(removed - 0.06) < 0.01


def test_no_points_beyond_grazing_max(scan, sphere_mesh):
    config = ScannerConfig()
    _, incidence = depth_error(scan, sphere_mesh, config)
    incidence = incidence[np.isfinite(incidence)]
    # Noise moves a point along its own ray, so re-casting that ray meets the same facet.
    assert incidence.max() <= config.grazing_max + 1e-4
    ramp = (incidence > config.grazing_start + math.radians(3)) & (
        incidence < config.grazing_max - math.radians(3)
    )
    assert ramp.sum() > 50  # the ramp is smooth: it keeps some points, not a hard cut


def test_grazing_keep_probability_ramp():
    config = ScannerConfig()
    mid = 0.5 * (config.grazing_start + config.grazing_max)
    angles = np.array([0.0, config.grazing_start, mid, config.grazing_max, math.pi / 2])
    p = grazing_keep_probability(angles, config)
    assert np.allclose(p, [1.0, 1.0, 0.5, 0.0, 0.0])
    fine = grazing_keep_probability(np.linspace(0, math.pi / 2, 200), config)
    assert np.all(np.diff(fine) <= 0)


def test_estimated_normals_match_sphere_and_face_outwards(scan):
    radial = scan.points / np.linalg.norm(scan.points, axis=1, keepdims=True)
    cos = np.einsum("nk,nk->n", scan.normals, radial)
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert np.median(angle) < 3.0
    assert np.mean(cos > 0) > 0.99


def test_faces_connect_only_nearby_points_of_one_camera(sphere):
    torus = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1)
    config = ScannerConfig()
    # The torus occludes itself: triangles must not bridge the depth jumps.
    for verts, faces in (sphere, (torus.vertices, torus.faces)):
        scan = scan_mesh(verts, faces, config, np.random.default_rng(5))
        cam = scan.camera[scan.faces]
        assert np.all(cam == cam[:, :1])
        p = scan.points[scan.faces].astype(np.float64)  # (Fs, 3, 3)
        depth = np.einsum("fck,fk->fc", p - scan.camera_centers[cam[:, 0]][:, None],
                          scan.camera_forward[cam[:, 0]])  # fmt: skip
        edges = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=-1).max(axis=1)
        assert np.all(edges < 5.0 * pixel_footprint(depth.max(axis=1), config))
        # Triangles are counter-clockwise seen from their camera, like the normals.
        fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        assert np.mean(np.einsum("fk,fk->f", fn, scan.normals[scan.faces[:, 0]]) > 0) > 0.99


def test_fresh_sampling_every_frame_but_reproducible(sphere):
    config = ScannerConfig()
    a = scan_mesh(*sphere, config, np.random.default_rng(6))
    b = scan_mesh(*sphere, config, np.random.default_rng(7))
    a2 = scan_mesh(*sphere, config, np.random.default_rng(6))
    for field in dataclasses.fields(Scan):
        assert np.array_equal(getattr(a, field.name), getattr(a2, field.name)), field.name
    shared = np.intersect1d(a.points.view("V12").ravel(), b.points.view("V12").ravel())
    assert len(shared) == 0
    # Not a shifted copy either: the nearest point of the other frame lies a sizeable fraction
    # of a pixel away.
    d, _ = cKDTree(b.points).query(a.points)
    assert np.median(d) > 0.1 * pixel_footprint(2.3, config)


def test_scan_covers_most_of_the_sphere(scan):
    samples, normals = sample_scan_surface(scan, 100_000, np.random.default_rng(8))
    assert samples.shape == (100_000, 3) and samples.dtype == np.float32
    assert normals.shape == (100_000, 3) and normals.dtype == np.float32
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert np.median(np.abs(np.linalg.norm(samples, axis=1) - RADIUS)) < 2e-3
    truth = np.random.default_rng(9).normal(size=(5000, 3))
    truth *= RADIUS / np.linalg.norm(truth, axis=1, keepdims=True)
    d, _ = cKDTree(samples).query(truth)
    assert np.mean(d < 0.01) > 0.9


def test_large_mesh_is_fitted_into_the_images():
    big = trimesh.creation.icosphere(subdivisions=3, radius=1.5)
    config = ScannerConfig()
    scan = scan_mesh(big.vertices, big.faces, config, np.random.default_rng(10))
    assert np.all(np.linalg.norm(scan.camera_centers, axis=1) > config.distance + 1.0)
    # The whole silhouette is inside every image: the scan reaches the sphere's equator.
    assert np.abs(scan.points[:, [0, 2]]).max() > 1.45


def test_scan_to_trimesh_keeps_order(scan):
    mesh = scan_to_trimesh(scan)
    assert np.array_equal(np.asarray(mesh.vertices, dtype=np.float32), scan.points)
    assert np.array_equal(mesh.faces, scan.faces)
    assert np.allclose(mesh.vertex_normals, scan.normals, atol=1e-6)


def test_argument_validation(sphere, scan):
    verts, faces = sphere
    config, rng = ScannerConfig(), np.random.default_rng(0)
    with pytest.raises(ValueError, match="verts must have shape"):
        scan_mesh(verts[:, :2], faces, config, rng)
    with pytest.raises(ValueError, match="faces must index verts"):
        scan_mesh(verts, faces + len(verts), config, rng)
    with pytest.raises(ValueError, match="faces must be integer"):
        scan_mesh(verts, faces.astype(float), config, rng)
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        scan_mesh(verts, faces, config, 0)
    with pytest.raises(ValueError, match="center must be"):
        scan_mesh(verts, faces, config, rng, center=np.zeros(2))
    with pytest.raises(ValueError, match="ScannerConfig.grazing_start"):
        ScannerConfig(grazing_start=math.radians(85.0))
    with pytest.raises(ValueError, match="ScannerConfig.hole_fraction"):
        ScannerConfig(hole_fraction=1.0)
    with pytest.raises(ValueError, match="ScannerConfig.image_size"):
        ScannerConfig(image_size=(64,))
    with pytest.raises(ValueError, match="n must be an integer"):
        sample_scan_surface(scan, 0, rng)


# ------------------------------------------------ the fast paths change no bit of a scan
# The dataset's bytes (and the shipped model tied to them) depend on every bit of a scan:
# these check the faster code against what it replaced.


def _posed_body():
    """A posed template (tiny), the mesh the dataset scans: concave, with gaps and limbs."""
    import torch

    from data_synth.body import build_template, pose_template
    from data_synth.motions import make_motion

    template = build_template("A", "tiny")
    motion = make_motion("jumping_jacks", 40, seed=3)
    with torch.no_grad():
        verts, _ = pose_template(template, motion.local_quats[-1:], motion.root_trans[-1:])
    return verts[0].double().numpy(), template.faces.numpy()


@pytest.fixture(scope="module")
def meshes(sphere):
    torus = trimesh.creation.torus(major_radius=0.4, minor_radius=0.12)
    return {"sphere": sphere, "torus": (torus.vertices, torus.faces), "body": _posed_body()}


def _same_scan(a: Scan, b: Scan) -> bool:
    return all(
        x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        for x, y in (
            (a.points, b.points),
            (a.normals, b.normals),
            (a.faces, b.faces),
            (a.camera, b.camera),
            (a.camera_centers, b.camera_centers),
            (a.camera_forward, b.camera_forward),
        )
    )


@pytest.mark.parametrize("name", ["sphere", "torus", "body"])
def test_casting_only_rays_near_the_mesh_changes_nothing(meshes, name, monkeypatch):
    import data_synth.scanner as S

    verts, faces = meshes[name]
    config = ScannerConfig(image_size=(96, 72))
    culled = [scan_mesh(verts, faces, config, np.random.default_rng(seed)) for seed in (0, 1)]
    monkeypatch.setattr(S, "_coverage", lambda *args: None)  # cast every ray of the box
    for seed, scan in enumerate(culled):
        assert _same_scan(scan, scan_mesh(verts, faces, config, np.random.default_rng(seed)))


def test_coverage_holds_every_pixel_that_hits(meshes):
    from data_synth.scanner import _coverage, camera_directions

    verts, faces = meshes["body"]
    config = ScannerConfig(image_size=(64, 48))
    height, width = config.image_size
    focal = (height / 2) / math.tan(config.fov_y / 2)
    dirs, right = camera_directions(config)
    forward, up = -dirs, np.cross(right, -dirs)
    centre = 0.5 * (verts.min(axis=0) + verts.max(axis=0))
    origins = centre + 2.5 * dirs
    offset = np.random.default_rng(0).uniform(-0.5, 0.5, (len(dirs), 2))
    cover = _coverage(verts, faces, origins, forward, right, up, offset, config)
    cam, i, j = (g.ravel() for g in np.meshgrid(*map(np.arange, cover.shape), indexing="ij"))
    x = (j + 0.5 - width / 2 + offset[cam, 1]) / focal
    y = -(i + 0.5 - height / 2 + offset[cam, 0]) / focal
    rays = forward[cam] + x[:, None] * right[cam] + y[:, None] * up[cam]
    mesh = trimesh.Trimesh(verts, faces, process=False)
    _, hit = mesh.ray.intersects_id(origins[cam], rays, multiple_hits=False)
    assert len(hit) > 500 and cover.ravel()[hit].all()
    assert cover.mean() < 0.5  # and it leaves out most of the image
    behind = origins.copy()
    behind[0] = centre  # a camera inside the mesh: no bound, every ray is cast
    assert _coverage(verts, faces, behind, forward, right, up, offset, config) is None


def _triangulate_reference(index, depth, config):
    """`_triangulate` as it was first written (boolean masks of corner views)."""
    a, b = index[:, :-1, :-1], index[:, :-1, 1:]
    c, d = index[:, 1:, :-1], index[:, 1:, 1:]
    za, zb, zc, zd = depth[:, :-1, :-1], depth[:, :-1, 1:], depth[:, 1:, :-1], depth[:, 1:, 1:]
    va, vb, vc, vd = a >= 0, b >= 0, c >= 0, d >= 0
    candidates = (
        ((a, c, b), (za, zc, zb), va & vb & vc),
        ((c, d, b), (zc, zd, zb), vb & vc & vd),
        ((a, c, d), (za, zc, zd), va & vc & vd & ~vb),
        ((a, d, b), (za, zd, zb), va & vb & vd & ~vc),
    )
    tris = []
    for corners, zs, present in candidates:
        z0, z1, z2 = (zi[present] for zi in zs)
        limit = pixel_footprint((z0 + z1 + z2) / 3, config) * config.max_jump_pixels
        spread = np.maximum(np.maximum(z0, z1), z2) - np.minimum(np.minimum(z0, z1), z2)
        tris.append(np.stack([ci[present][spread <= limit] for ci in corners], axis=-1))
    return np.concatenate(tris).astype(np.int32)


def test_triangulation_is_the_reference_one():
    from data_synth.scanner import _triangulate

    rng = np.random.default_rng(6)
    config = ScannerConfig()
    shape = (3, 40, 30)
    valid = rng.random(shape) < 0.8
    index = np.where(valid, np.cumsum(valid).reshape(shape) - 1, -1)
    depth = np.where(valid, 2.5 + np.cumsum(rng.normal(0, 0.01, shape), axis=2), np.nan)
    got = _triangulate(index, depth, config)
    assert len(got) > 1000 and np.array_equal(got, _triangulate_reference(index, depth, config))


def test_surface_samples_are_the_reference_ones(scan):
    def reference(scan, n, rng):  # sample_scan_surface as it was first written
        p = scan.points.astype(np.float64)[scan.faces]
        nrm = scan.normals.astype(np.float64)[scan.faces]
        area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=-1)
        face = rng.choice(len(area), size=n, p=area / area.sum())
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1.0
        u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
        w = np.stack((1.0 - u - v, u, v), axis=-1)[:, :, None]
        points = (w * p[face]).sum(axis=1)
        normals = (w * nrm[face]).sum(axis=1)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        return points.astype(np.float32), normals.astype(np.float32)

    got = sample_scan_surface(scan, 3000, np.random.default_rng(7))
    want = reference(scan, 3000, np.random.default_rng(7))
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
