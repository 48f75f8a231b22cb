"""UV splatting and resampling (paper Sec. 3.2): a cube with six charts, where every answer
is known, and the template body's own atlas."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from data_synth.body import build_template
from minimal_autoavatar.uv import UVRasterizer, barycentric, texel_centres

SIDE = 0.25  # each cube face is a SIDE x SIDE chart in a 3 x 2 grid of cells in [0, 1]^2


def cube_atlas(n: int = 8):
    """A unit cube (metres) with one chart per face: 6 (n x n)-quad grids, the 12 edges
    seams (2 UV copies per edge vertex, 3 per corner). Returns (verts (V, 3), faces (F, 3),
    uv (U, 2), uv_faces (F, 3), uv_to_vert (U,), chart of each UV copy (U,))."""
    axes = [(0, 1, 2), (0, 2, 1), (1, 2, 0)]
    pos, uv, chart, faces = [], [], [], []
    a, b = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="xy")
    a, b = a.ravel(), b.ravel()
    for c in range(6):
        i, j, k = axes[c // 2]
        sign = 1.0 if c % 2 else -1.0
        p = np.zeros((len(a), 3))
        p[:, i], p[:, j], p[:, k] = a - 0.5, b - 0.5, 0.5 * sign
        pos.append(p)
        origin = np.array([(c % 3) / 3 + (1 / 3 - SIDE) / 2, (c // 3) / 2 + (1 / 2 - SIDE) / 2])
        uv.append(origin + SIDE * np.stack((a, b), 1))
        chart.append(np.full(len(a), c))
        g = np.arange(len(a)).reshape(n + 1, n + 1) + c * len(a)
        q = np.stack((g[:-1, :-1], g[:-1, 1:], g[1:, 1:], g[1:, :-1]), -1).reshape(-1, 4)
        faces += [q[:, [0, 1, 2]], q[:, [0, 2, 3]]]
    pos, uv, chart = np.concatenate(pos), np.concatenate(uv), np.concatenate(chart)
    verts, uv_to_vert = np.unique(np.round(pos, 9), axis=0, return_inverse=True)
    uv_faces = np.concatenate(faces)
    return (
        torch.tensor(verts, dtype=torch.float32),
        torch.from_numpy(uv_to_vert.ravel()[uv_faces]),
        torch.tensor(uv, dtype=torch.float32),
        torch.from_numpy(uv_faces),
        torch.from_numpy(uv_to_vert.ravel()),
        torch.from_numpy(chart),
    )


@pytest.fixture(scope="module")
def cube():
    return cube_atlas()


@pytest.fixture(scope="module")
def template():
    return build_template("A", "tutorial")


def linear_field(x: torch.Tensor) -> tuple[torch.Tensor, float]:
    A = torch.tensor([[1.0, -2.0, 0.5], [0.3, 0.0, 2.0], [-1.0, 1.0, 1.0]])
    return x @ A.T + torch.tensor([0.1, -0.2, 0.3]), float(torch.linalg.matrix_norm(A, 2))


def test_barycentric_and_texel_centres():
    tri = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    p = torch.tensor([[0.0, 0.0], [0.5, 0.5], [0.25, 0.25], [1.0, 1.0]], dtype=torch.float64)
    want = torch.tensor([[1, 0, 0], [0, 0.5, 0.5], [0.5, 0.25, 0.25], [-1, 1, 1]]).double()
    assert torch.allclose(barycentric(tri, p), want)
    assert torch.allclose(barycentric(tri.flip(0), p), want.flip(1))  # orientation cancels
    c = texel_centres(4)
    assert c.shape == (4, 4, 2)
    assert torch.allclose(c[0, 0], torch.tensor([0.125, 0.875]))  # top-left: u small, v large
    assert torch.allclose(c[3, 1], torch.tensor([0.375, 0.125]))


def test_linear_field_round_trip_on_cube(cube):
    verts, faces, uv, uv_faces, uv_to_vert, chart = cube
    f, lip = linear_field(verts)
    errs = []
    for R in (32, 64, 128):
        r = UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, R)
        back = r.resample(r.splat(f))
        h = 1.0 / (SIDE * R)  # metres per texel: each chart maps a 1 m face to SIDE in UV
        err = (back - f).norm(dim=-1)
        # Bilinear interpolation reproduces a linear function exactly; only the dilated
        # texels, which hold the value of the chart's closest point, can be off, and they
        # are at most sqrt(2) texels away from what a vertex samples.
        assert float(err.max()) <= math.sqrt(2) * lip * h
        # Far from the seams (every UV copy at least 2 texels inside its chart) it is exact.
        lo = torch.stack([uv[chart == c].min(0).values for c in range(6)])[chart]
        hi = torch.stack([uv[chart == c].max(0).values for c in range(6)])[chart]
        inner = ((uv - lo) * R >= 2).all(1) & ((hi - uv) * R >= 2).all(1)
        far = torch.ones(len(verts), dtype=torch.bool)
        far[uv_to_vert[~inner]] = False
        assert far.sum() > 0 and float(err[far].max()) < 1e-5
        errs.append(float(err.max()))
    assert errs[2] < errs[1] < errs[0]  # the seam error shrinks with the texel size


def test_seams_do_not_leak_between_charts(cube):
    verts, faces, uv, uv_faces, uv_to_vert, chart = cube
    R = 64
    r = UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, R)
    V = len(verts)
    charts_of = torch.zeros(V, 6, dtype=torch.bool)
    charts_of[uv_to_vert, chart] = True
    only0 = charts_of[:, 0] & (charts_of.sum(1) == 1)
    back = r.resample(r.splat(only0.float()[:, None]))[:, 0]
    # Vertices off chart 0 read only their own charts' texels, where chart 0's value of 1
    # never arrives: the charts are 5 texels apart, more than dilation + a sampling footprint.
    assert torch.all(back[~charts_of[:, 0]] == 0)
    # Vertices of chart 0 farther than dilation + one grid step from its border read 1.
    u0 = uv[chart == 0]
    lo, hi = u0.min(0).values, u0.max(0).values
    margin = (r.dilation + 2) / R + SIDE / 8
    deep = torch.zeros(V, dtype=torch.bool)
    deep[uv_to_vert[chart == 0][((u0 > lo + margin) & (u0 < hi - margin)).all(1)]] = True
    assert deep.sum() > 0 and torch.allclose(back[deep], torch.ones(int(deep.sum())))


def test_mask_empty_texels_and_coverage(cube):
    verts, faces, uv, uv_faces, uv_to_vert, chart = cube
    R = 64
    r = UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, R)
    x = torch.randn(len(verts), 4, generator=torch.Generator().manual_seed(0)) + 5.0
    m = r.splat(x)
    assert m.shape == (4, R, R) and r.mask.shape == (R, R)
    assert torch.all(m[:, ~r.mask] == 0) and torch.all(m[:, r.mask] != 0)
    assert int(r.mask.sum()) == r.texel.numel()
    # Texels inside a chart are exactly those whose centre lies in its UV square; the
    # dilation adds a ring of up to 1.5 texels around it.
    c = texel_centres(R)
    in_square = torch.zeros(R, R, dtype=torch.bool)
    near_square = torch.zeros(R, R, dtype=torch.bool)
    for k in range(6):
        lo, hi = uv[chart == k].min(0).values, uv[chart == k].max(0).values
        in_square |= ((c >= lo) & (c <= hi)).all(-1)
        gap = (torch.clamp(lo - c, min=0) + torch.clamp(c - hi, min=0)).norm(dim=-1) * R
        near_square |= gap <= r.dilation
    inside = torch.zeros(R * R, dtype=torch.bool)
    inside[r.texel[r.texel_inside]] = True
    assert torch.equal(inside.reshape(R, R), in_square)
    assert torch.equal(r.mask, near_square)
    assert torch.all(r.texel_bary >= 0) and torch.allclose(r.texel_bary.sum(1), torch.ones(1))


def test_v_points_up_in_the_image(cube):
    verts, faces, uv, uv_faces, uv_to_vert, chart = cube
    r = UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, 32)
    # The charts of the top row (3, 4, 5: v in [1/2, 1]) land in the top half of the image.
    top = torch.zeros(len(verts), 1)
    top[uv_to_vert[chart >= 3]] = 1.0
    top[uv_to_vert[chart < 3]] = 0.0
    m = r.splat(top)[0]
    assert m[:16].sum() > 0 and m[16:].sum() == 0


def test_batching_over_frames_and_channels(cube):
    verts, faces, uv, uv_faces, uv_to_vert, chart = cube
    r = UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, 32)
    x = torch.randn(2, 3, len(verts), 5, generator=torch.Generator().manual_seed(1))
    m = r.splat(x)
    assert m.shape == (2, 3, 5, 32, 32)
    assert torch.allclose(m[1, 2], r.splat(x[1, 2]))
    z = r.resample(m)
    assert z.shape == (2, 3, len(verts), 5)
    assert torch.allclose(z[0, 1], r.resample(m[0, 1]), atol=1e-6)
    assert r.splat(x.double()).dtype == torch.float64


def test_bad_inputs_are_explained(cube):
    verts, faces, uv, uv_faces, uv_to_vert, chart = cube
    r = UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, 16)
    with pytest.raises(ValueError, match=rf"feats must have shape \(\.\.\., {len(verts)}, \*\)"):
        r.splat(torch.zeros(len(verts) + 1, 3))
    with pytest.raises(ValueError, match=r"uv_map must have shape \(\.\.\., \*, 16, 16\)"):
        r.resample(torch.zeros(3, 32, 32))
    with pytest.raises(ValueError, match="resolution must be an int >= 2"):
        UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, 0)
    with pytest.raises(ValueError, match=r"uv must lie in \[0, 1\]\^2"):
        UVRasterizer.from_mesh(uv * 2.0, uv_faces, uv_to_vert, 16)
    with pytest.raises(ValueError, match="uv_faces must index uv"):
        UVRasterizer.from_mesh(uv, uv_faces + len(uv), uv_to_vert, 16)
    with pytest.raises(ValueError, match="uv_to_vert"):
        UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert[:-1], 16)
    with pytest.raises(ValueError, match="have no UV copy"):
        UVRasterizer.from_mesh(uv, uv_faces, uv_to_vert, 16, num_verts=len(verts) + 1)


def _inradius(tri: torch.Tensor) -> torch.Tensor:
    e = tri.roll(-1, 1) - tri
    lengths = e.norm(dim=-1)
    area = 0.5 * (e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0]).abs()
    return 2.0 * area / lengths.sum(1)


@pytest.mark.parametrize("R", [128, 256])
def test_template_atlas(template, R):
    t0 = time.perf_counter()
    r = UVRasterizer.from_template(template, R)
    build_s = time.perf_counter() - t0
    # A linear function of the rest position comes back with errors of the order of the
    # local 3D size of a texel, which varies over the atlas: compare with the median.
    f, lip = linear_field(template.verts)
    back = r.resample(r.splat(f))
    err = (back - f).norm(dim=-1) / lip
    tri3 = template.verts[template.faces]
    tri2 = template.uv[template.uv_faces]
    stretch = (tri3.roll(-1, 1) - tri3).norm(dim=-1) / (tri2.roll(-1, 1) - tri2).norm(dim=-1)
    h = float(stretch.median()) / R  # metres per texel, median over the atlas
    assert float(err.median()) < 0.25 * h and float(err.quantile(0.9)) < 1.0 * h
    # Every face that holds a disk of diameter sqrt(2) texels holds a texel centre (the
    # area alone cannot promise it: a sliver of any area can slip between the centres).
    big = _inradius(tri2 * R) >= math.sqrt(2) / 2
    owns = torch.zeros(template.num_faces, dtype=torch.bool)
    owns[r.texel_face[r.texel_inside]] = True
    assert torch.all(owns[big])
    assert torch.all(r.splat(f)[:, ~r.mask] == 0)
    # One splat + resample of 64 channels, the size of Z; printed for `pytest -s`.
    x = torch.randn(template.num_verts, 64, generator=torch.Generator().manual_seed(0))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        r.resample(r.splat(x))
        times.append(time.perf_counter() - t0)
    print(
        f"R={R}: build {build_s * 1e3:.0f} ms, splat + resample of 64 channels "
        f"{min(times) * 1e3:.1f} ms; texel {h * 1e3:.1f} mm (median), round-trip error "
        f"median {float(err.median()) * 1e3:.2f} mm, 90% {float(err.quantile(0.9)) * 1e3:.2f} "
        f"mm, max {float(err.max()) * 1e3:.1f} mm per unit gradient"
    )
