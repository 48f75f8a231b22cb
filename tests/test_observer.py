"""Signed heights (paper Sec. 3.1) against shapes whose heights are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from minimal_autoavatar.observer import (
    H_MIN,
    bracket_first_crossing,
    height_samples,
    points_along_normals,
    secant_step,
    signed_heights,
    signed_heights_from_mesh,
)

TOL = 1e-4  # 0.1 mm


def unit_dirs(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    return d / d.norm(dim=-1, keepdim=True)


def sphere_sdf(center, radius):
    c = torch.as_tensor(center, dtype=torch.float32)
    return lambda x: (x - c).norm(dim=-1) - radius


def segment_closest(x, a, b):
    ab = b - a
    t = (((x - a) * ab).sum(-1, keepdim=True) / (ab * ab).sum()).clamp(0.0, 1.0)
    return a + t * ab


def circle_closest(x, major):
    """Closest point of the circle of radius `major` in the xz-plane (the torus's core)."""
    flat = x * x.new_tensor([1.0, 0.0, 1.0])
    return major * flat / flat.norm(dim=-1, keepdim=True)


def on_offset_surface(x, closest, r0):
    """Points at distance r0 from a core curve, with the outward normals of that tube."""
    c = closest(x)
    n = (x - c) / (x - c).norm(dim=-1, keepdim=True)
    return c + r0 * n, n


@pytest.mark.parametrize("r", [0.30, 0.29, 0.31, 0.35, 0.375])
def test_concentric_spheres(r):
    n = unit_dirs(500)
    h = signed_heights(sphere_sdf([0, 0, 0], r), 0.3 * n, n)
    assert (h - (r - 0.3)).abs().max() < TOL


def test_offset_sphere_closed_form():
    # Rays leave the sphere at the larger root of |p + h n - c| = r: not along the gradient.
    n = unit_dirs(1000, seed=1)
    p, c, r = 0.3 * n, torch.tensor([0.015, -0.01, 0.02]), 0.33
    b = ((p - c) * n).sum(-1)
    h_true = -b + torch.sqrt(b * b - ((p - c) ** 2).sum(-1) + r * r)
    h = signed_heights(sphere_sdf(c, r), p, n)
    assert (h - h_true).abs().max() < TOL


def test_capsule():
    a, b = torch.tensor([0.0, -0.2, 0.0]), torch.tensor([0.0, 0.2, 0.05])
    x = 0.3 * unit_dirs(800, seed=2) * torch.tensor([1.0, 1.5, 1.0])
    p, n = on_offset_surface(x, lambda y: segment_closest(y, a, b), 0.06)
    sdf = lambda y: (y - segment_closest(y, a, b)).norm(dim=-1) - 0.1  # noqa: E731
    h = signed_heights(sdf, p, n)
    assert (h - 0.04).abs().max() < TOL


def test_torus():
    x = unit_dirs(800, seed=3) * torch.tensor([0.3, 0.05, 0.3])
    p, n = on_offset_surface(x, lambda y: circle_closest(y, 0.25), 0.07)
    sdf = lambda y: (y - circle_closest(y, 0.25)).norm(dim=-1) - 0.065  # noqa: E731
    h = signed_heights(sdf, p, n)
    assert (h + 0.005).abs().max() < TOL


def test_implicit_function_that_is_not_a_distance():
    # An ellipsoid as a quadratic, (x/a)^2 + ... - 1: curved along every ray.
    n = unit_dirs(1000, seed=4)
    p, axes = 0.3 * n, torch.tensor([0.34, 0.31, 0.36])
    qa = ((n / axes) ** 2).sum(-1)
    qb = 2 * (p * n / axes**2).sum(-1)
    qc = ((p / axes) ** 2).sum(-1) - 1
    h_true = (-qb + torch.sqrt(qb * qb - 4 * qa * qc)) / (2 * qa)
    h = signed_heights(lambda x: ((x / axes) ** 2).sum(-1) - 1, p, n)
    assert (h - h_true).abs().max() < TOL


def test_wavy_surface_against_a_dense_search():
    n = unit_dirs(1000, seed=5).double()

    def sdf(x):
        return x.norm(dim=-1) - 0.33 - 0.02 * torch.sin(30 * x).prod(dim=-1)

    ref = signed_heights(sdf, 0.3 * n, n, n_samples=201, n_iters=60, method="bisection")
    assert (signed_heights(sdf, 0.3 * n, n) - ref).abs().max() < 1e-5
    released = signed_heights(sdf, 0.3 * n, n, n_samples=5, n_iters=2, method="bisection")
    assert (released - ref).abs().max() < TOL


@pytest.mark.parametrize(
    "sdf",
    [
        sphere_sdf([0, 0, 0], 0.40),  # surface beyond h_max: inside all along the ray
        sphere_sdf([0, 0, 0], 0.27),  # surface below h_min: outside all along the ray
        lambda x: torch.ones(x.shape[:-1]),  # empty space
    ],
)
def test_no_crossing_gives_h_min(sdf):
    n = unit_dirs(100)
    h = signed_heights(sdf, 0.3 * n, n, h_min=-0.02, h_max=0.08)
    assert torch.equal(h, torch.full_like(h, -0.02))


def union(*sdfs):
    return lambda x: torch.stack([f(x) for f in sdfs]).amin(dim=0)


def test_several_crossings_give_the_smallest():
    # Along +x from the origin: exit sphere A at -1.5 cm, enter B at -0.5 cm, exit B at 1.5 cm.
    sdf = union(sphere_sdf([-0.025, 0, 0], 0.01), sphere_sdf([0.005, 0, 0], 0.01))
    p, n = torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]])
    h = signed_heights(sdf, p, n, n_samples=21)
    assert (h + 0.015).abs().max() < TOL
    # The 1 cm gap between A and B is thinner than the default 2 cm spacing: both of its
    # crossings fall into one interval, and the search sees only B's exit.
    assert (signed_heights(sdf, p, n) - 0.015).abs().max() < TOL


def test_entry_into_another_part_gives_h_min():
    # Starting outside (own surface below h_min), the ray enters a neighbour at 2 cm.
    p, n = torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]])
    h = signed_heights(sphere_sdf([0.03, 0, 0], 0.01), p, n)
    assert h.item() == pytest.approx(H_MIN)


def test_batched_frames_with_one_sdf_per_frame():
    n = unit_dirs(300)
    verts = 0.3 * n.expand(4, -1, -1)
    radii = torch.tensor([0.29, 0.30, 0.32, 0.36])

    def sdf(x):  # x: (4, N, 3), frame b has radius radii[b]
        return x.norm(dim=-1) - radii[:, None]

    h = signed_heights(sdf, verts, n.expand(4, -1, -1))
    assert h.shape == (4, 300)
    assert (h - (radii[:, None] - 0.3)).abs().max() < TOL


def test_heights_are_detached_and_chunking_changes_nothing():
    radius = torch.tensor(0.33, requires_grad=True)
    n = unit_dirs(200)
    h = signed_heights(lambda x: x.norm(dim=-1) - radius, 0.3 * n, n)
    assert not h.requires_grad
    small = signed_heights(lambda x: x.norm(dim=-1) - radius, 0.3 * n, n, max_points=64)
    assert torch.equal(h, small)


def test_building_blocks():
    hs = height_samples(6)
    assert torch.allclose(hs, torch.tensor([-0.02, 0.0, 0.02, 0.04, 0.06, 0.08]))
    values = torch.tensor(
        [
            [-3.0, -1.0, 1.0, -1.0, 1.0, 2.0],  # first exit between 0 and 2 cm
            [1.0, -1.0, 1.0, 1.0, 1.0, 1.0],  # starts outside: none
            [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0],  # never leaves: none
        ]
    )
    b = bracket_first_crossing(values, hs)
    assert b.found.tolist() == [True, False, False]
    assert (b.h_lo[0].item(), b.h_hi[0].item()) == pytest.approx((0.0, 0.02))
    assert (b.f_lo[0].item(), b.f_hi[0].item()) == (-1.0, 1.0)
    assert torch.equal(secant_step(b.h_lo, b.f_lo, b.h_hi, b.f_hi)[1:], torch.full((2,), -0.02))
    # A secant step lands on the zero of a line exactly.
    h = secant_step(torch.tensor(0.0), torch.tensor(-0.3), torch.tensor(0.02), torch.tensor(0.1))
    assert h.item() == pytest.approx(0.015)
    n = unit_dirs(5)
    assert points_along_normals(0.3 * n, n, hs).shape == (5, 6, 3)


def test_refinement_keeps_the_bracket_and_is_the_second_half_of_the_search():
    """Exercise 1.2's reference refinement, on the brackets of the coarse search, gives the
    heights of signed_heights, one SDF call on M points a step, never outside the bracket."""
    from minimal_autoavatar.course.exercises.nb01 import refine_bracket

    n = unit_dirs(300, seed=6).double()
    v = 0.3 * n

    def flat(x):  # a wavy sphere flattened by tanh: not a distance, curved along every ray
        return 0.002 * torch.tanh(
            (x.norm(dim=-1) - 0.33 - 0.02 * torch.sin(30 * x).prod(-1)) / 0.002
        )

    hs = height_samples(6, dtype=torch.float64)
    b = bracket_first_crossing(flat(points_along_normals(v, n, hs)), hs)
    seen = []

    def recording(x):
        seen.append(((x - v) * n).sum(-1))  # the height of each point on its own ray
        return flat(x)

    for method in ("secant", "bisection"):
        seen.clear()
        h = refine_bracket(recording, v, n, b, 4, method=method)
        assert torch.equal(h, signed_heights(flat, v, n, n_iters=4, method=method))
        assert len(seen) == 4 and all(s.shape == (300,) for s in seen)  # one call of M a step
        lo, hi = b.h_lo - 1e-12, b.h_hi + 1e-12
        assert all(bool(((s >= lo) & (s <= hi))[b.found].all()) for s in seen)  # never leaves
    # no step: the secant point of the coarse bracket, h_min where there is none
    first = torch.where(b.found, secant_step(b.h_lo, b.f_lo, b.h_hi, b.f_hi), b.h_lo)
    assert torch.equal(refine_bracket(flat, v, n, b, 0), first)


def test_bad_inputs_give_clear_errors():
    n = unit_dirs(10)
    sdf = sphere_sdf([0, 0, 0], 0.33)
    with pytest.raises(ValueError, match="verts must have shape"):
        signed_heights(sdf, torch.zeros(10, 2), n)
    with pytest.raises(ValueError, match="same shape"):
        signed_heights(sdf, 0.3 * n, n[:5])
    with pytest.raises(ValueError, match="h_min must be smaller than h_max"):
        signed_heights(sdf, 0.3 * n, n, h_min=0.08, h_max=0.08)
    with pytest.raises(ValueError, match=r"squeeze\(-1\)"):
        signed_heights(lambda x: sdf(x)[..., None], 0.3 * n, n)
    with pytest.raises(ValueError, match="NaN"):
        signed_heights(lambda x: sdf(x) * float("nan"), 0.3 * n, n)
    with pytest.raises(ValueError, match="method"):
        signed_heights(sdf, 0.3 * n, n, method="newton")
    with pytest.raises(ValueError, match="n_samples"):
        signed_heights(sdf, 0.3 * n, n, n_samples=1)
    with pytest.raises(ValueError, match="h_min must be smaller"):
        signed_heights_from_mesh(np.zeros((3, 3)), np.zeros((1, 3), int), 0.3 * n, n, 0.1, 0.0)
    with pytest.raises(ValueError, match="mesh_faces must hold integer indices"):
        signed_heights_from_mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]), 0.3 * n, n)
    with pytest.raises(ValueError, match="window"):
        signed_heights_from_mesh(np.zeros((3, 3)), np.zeros((1, 3), int), 0.3 * n, n, window=-1)


@pytest.fixture(scope="module")
def sphere_scan():
    """A finely tessellated sphere of radius 0.33 m (10242 vertices, edges about 1 cm)."""
    return trimesh.creation.icosphere(subdivisions=5, radius=0.33)


def test_mesh_heights_on_a_tessellated_sphere(sphere_scan):
    n = unit_dirs(2000).double()
    h = signed_heights_from_mesh(sphere_scan.vertices, sphere_scan.faces, 0.3 * n, n)
    assert h.dtype == torch.float64 and h.shape == (2000,)
    # Flat faces lie inside the sphere, by at most their sagitta: r - (distance to the plane).
    plane_dist = np.abs((sphere_scan.face_normals * sphere_scan.triangles[:, 0]).sum(-1))
    sagitta = float(0.33 - plane_dist.min())
    assert 0.05e-3 < sagitta < 0.1e-3
    err = h - 0.03
    assert err.max() < 1e-6 and err.min() > -sagitta - 1e-6
    h_sdf = signed_heights(sphere_sdf([0, 0, 0], 0.33), 0.3 * n.float(), n.float())
    assert (h.float() - h_sdf).abs().max() < sagitta + 1e-6


def test_mesh_heights_batched_numpy_in_torch_out(sphere_scan):
    n = unit_dirs(100).numpy()
    verts = np.stack([0.30 * n, 0.32 * n])
    h = signed_heights_from_mesh(sphere_scan.vertices, sphere_scan.faces, verts, np.stack([n, n]))
    assert isinstance(h, torch.Tensor) and h.dtype == torch.float32 and h.shape == (2, 100)
    assert (h - torch.tensor([[0.03], [0.01]])).abs().max() < TOL


def test_mesh_holes_and_wrong_winding_give_h_min(sphere_scan):
    n = unit_dirs(2000).double()
    centroids = sphere_scan.triangles_center / 0.33
    holed = sphere_scan.faces[centroids[:, 0] < 0.9]  # cut a cap around +x
    h = signed_heights_from_mesh(sphere_scan.vertices, holed, 0.3 * n, n)
    through_hole, on_scan = n[:, 0] > 0.95, n[:, 0] < 0.85
    assert through_hole.any() and torch.all(h[through_hole] == H_MIN)
    assert (h[on_scan] - 0.03).abs().max() < TOL
    # Faces wound inwards: every hit looks like an entry, so no height is found.
    flipped = sphere_scan.faces[:, ::-1]
    h = signed_heights_from_mesh(sphere_scan.vertices, flipped, 0.3 * n, n)
    assert torch.all(h == H_MIN)


def sphere_sheets(*radii, inward=()):
    """One mesh made of concentric icospheres (subdivisions 5, flat faces inside each sphere
    by < 0.1 mm) of the given radii, wound outwards, and of the radii in ``inward``, wound
    inwards (a ray from the centre enters there)."""
    spheres = [(r, False) for r in radii] + [(r, True) for r in inward]
    verts, faces, start = [], [], 0
    for r, flip in spheres:
        s = trimesh.creation.icosphere(subdivisions=5, radius=r)
        faces.append((s.faces[:, ::-1] if flip else s.faces) + start)
        verts.append(s.vertices)
        start += len(s.vertices)
    return np.concatenate(verts), np.concatenate(faces)


def test_mesh_overlapping_sheets_give_their_mean_exit():
    """Two closed sheets of one sphere 2 mm apart, like two cameras' overlapping depth maps
    of one surface: the height is the mean of the two exits, r + 1 mm, not the first one. A
    third sphere 3 cm further out (another surface, beyond the 1 cm window) stays out."""
    n = unit_dirs(2000).double()
    v = 0.3 * n
    two = sphere_sheets(0.33, 0.332)
    h = signed_heights_from_mesh(*two, v, n)
    err = h - 0.031
    assert err.max() < 1e-6 and err.min() > -TOL
    assert torch.equal(signed_heights_from_mesh(*two, v, n), h)  # deterministic
    first = signed_heights_from_mesh(*two, v, n, window=0.0)
    assert (first - 0.03).max() < 1e-6 and (first - 0.03).min() > -TOL
    three = sphere_sheets(0.33, 0.332, 0.362)
    assert (signed_heights_from_mesh(*three, v, n) - h).abs().max() < 1e-9
    # A window wide enough to reach it would average it in: (30 + 32 + 62) / 3 mm.
    wide = signed_heights_from_mesh(*three, v, n, window=0.04)
    assert (wide - 0.124 / 3).abs().max() < TOL
    # The mean of sheets straddling h_max is clipped to h_max.
    edge = signed_heights_from_mesh(*sphere_sheets(0.379, 0.385), v, n)
    assert torch.all(edge == 0.08)


def test_mesh_exits_behind_an_entry_are_another_part():
    """Two sheets of the surface, then a 3 mm thin part just outside it (entry at 5 mm, exit
    at 8 mm, within the window): the part's exit is not averaged in."""
    n = unit_dirs(2000).double()
    h = signed_heights_from_mesh(*sphere_sheets(0.33, 0.332, 0.338, inward=(0.335,)), 0.3 * n, n)
    err = h - 0.031
    assert err.max() < 1e-6 and err.min() > -TOL
