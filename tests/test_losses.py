"""The IGR losses of Eq. (3) on analytic SDFs, and the point sampling of Sec. 3.4."""

from __future__ import annotations

import math

import pytest
import torch

from minimal_autoavatar import losses as L


def sphere(q, radius=0.5):
    return q.norm(dim=-1) - radius


def unit_sphere_points(n, seed=0, radius=0.5):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    return radius * d, d


def mlp_sdf(seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 32), torch.nn.Softplus(beta=100), torch.nn.Linear(32, 1)
    )
    return net, lambda q: net(q).squeeze(-1)


def sphere_samples(n=500, seed=0):
    """Samples of a sphere of radius 0.5 m: exact surface points and normals."""
    surface, normals = unit_sphere_points(n, seed)
    g = torch.Generator().manual_seed(seed + 1)
    near = surface + 0.1 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    box = torch.rand(n, 3, generator=g, dtype=torch.float64) * 1.4 - 0.7
    return L.Samples(surface=surface, normals=normals, near=near, box=box)


def test_true_sphere_sdf_has_zero_losses_but_offsurface():
    s = sphere_samples()
    terms = L.igr_losses(sphere, s)
    assert terms["L_s"] < 1e-12
    assert terms["L_n"] < 1e-12
    assert terms["L_igr"] < 1e-12
    want_o = torch.exp(-L.GAMMA * sphere(s.box).abs()).mean()
    assert torch.isclose(terms["L_o"], want_o)
    assert torch.isclose(terms["total"], 0.1 * want_o)


def test_scaled_sdf_breaks_the_eikonal_equation():
    s = sphere_samples()
    terms = L.igr_losses(lambda q: 2.0 * sphere(q), s)
    assert torch.isclose(terms["L_igr"], torch.tensor(1.0, dtype=torch.float64))  # (2 - 1)^2
    assert torch.isclose(terms["L_n"], torch.tensor(1.0, dtype=torch.float64))  # |2n - n|
    assert terms["L_s"] < 1e-12


def test_flipped_normals_cost_two():
    s = sphere_samples()
    assert torch.isclose(L.igr_losses(lambda q: -sphere(q), s)["L_n"], torch.tensor(2.0).double())


def test_offsurface_loss_of_a_constant():
    for f, gamma in ((0.0, 50.0), (0.02, 50.0), (-0.02, 50.0), (0.01, 10.0)):
        values = torch.full((3, 100), f)
        want = math.exp(-gamma * abs(f))
        assert abs(float(L.offsurface_loss(values, gamma)) - want) < 1e-6


def test_surface_loss_is_mean_abs():
    values = torch.tensor([[0.01, -0.03], [0.0, 0.02]])
    assert torch.isclose(L.surface_loss(values), torch.tensor(0.015))


def test_eikonal_loss_batched():
    grad = torch.zeros(2, 4, 3)
    grad[0, :, 0] = 1.0  # unit: 0
    grad[1, :, 1] = 3.0  # norm 3: (3 - 1)^2 = 4
    assert torch.isclose(L.eikonal_loss(grad), torch.tensor(2.0))


def test_weights_combine_the_terms():
    s = sphere_samples()
    net, f = mlp_sdf()
    net.double()
    t = L.igr_losses(f, s, weights=(0.5, 2.0, 3.0, 4.0))
    want = 0.5 * t["L_s"] + 2.0 * t["L_n"] + 3.0 * t["L_igr"] + 4.0 * t["L_o"]
    assert torch.isclose(t["total"], want)
    default = L.igr_losses(f, s)
    want = default["L_s"] + default["L_n"] + 1.0 * default["L_igr"] + 0.1 * default["L_o"]
    assert torch.isclose(default["total"], want)


@pytest.mark.parametrize("term", ["L_n", "L_igr"])
def test_gradient_terms_train_the_network(term):
    net, f = mlp_sdf()
    s = sphere_samples(200)
    s = L.Samples(*(x.float() for x in (s.surface, s.normals, s.near, s.box)))
    loss = L.igr_losses(f, s)[term]
    loss.backward()
    # These terms see the weights only through grad_q f: without create_graph=True in
    # sdf_and_gradient the weights would get no gradient from them.
    for weight in (net[0].weight, net[2].weight):
        assert weight.grad is not None and weight.grad.abs().sum() > 0


def test_without_create_graph_the_gradient_is_a_constant():
    _, f = mlp_sdf()
    q = torch.randn(10, 3)
    values, grad = L.sdf_and_gradient(f, q, create_graph=False)
    assert not grad.requires_grad and values.shape == (10,) and grad.shape == (10, 3)


def test_sdf_and_gradient_works_under_no_grad():
    with torch.no_grad():
        values, grad = L.sdf_and_gradient(sphere, torch.tensor([[0.0, 0.0, 2.0]]), False)
    assert torch.allclose(grad, torch.tensor([[0.0, 0.0, 1.0]]))
    assert torch.allclose(values, torch.tensor([1.5]))


def test_fitting_a_sphere_with_the_four_losses():
    """A hundred Adam steps on exact sphere samples give a near-distance function."""
    net, f = mlp_sdf(1)
    s = sphere_samples(200, seed=3)
    s = L.Samples(*(x.float() for x in (s.surface, s.normals, s.near, s.box)))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(100):
        opt.zero_grad()
        terms = L.igr_losses(f, s)
        terms["total"].backward()
        opt.step()
    assert terms["L_s"] < 0.02 and terms["L_n"] < 0.2 and terms["L_igr"] < 0.05
    with torch.no_grad():
        assert f(torch.zeros(1, 3)) < 0 < f(torch.tensor([[0.0, 0.9, 0.0]]))


# ---------------------------------------------------------------- sampling


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.fixture
def scan():
    g = torch.Generator().manual_seed(0)
    points, normals = unit_sphere_points(300)
    body = torch.rand(50, 3, generator=g, dtype=torch.float64) - 0.5  # box [-0.5, 0.5]^3
    return points.float(), normals.float(), body.float()


def test_sample_counts_and_shapes(scan):
    points, normals, body = scan
    cfg = L.SamplingConfig(200, 150, 100)
    s = L.sample_points(points, normals, body, cfg, torch.Generator().manual_seed(0))
    assert s.surface.shape == (200, 3) and s.normals.shape == (200, 3)
    assert s.near.shape == (150, 3) and s.box.shape == (100, 3)
    # Surface points and normals are scan samples, drawn without repetition, kept in pairs.
    i = torch.cdist(s.surface, points).argmin(dim=-1)
    assert torch.equal(points[i], s.surface) and torch.equal(normals[i], s.normals)
    assert len(torch.unique(i)) == 200
    more = L.sample_points(points, normals, body, L.SamplingConfig(1000, 10, 10), _gen())
    assert more.surface.shape == (1000, 3)  # more than the 300 scan samples: with repetition


def test_batched_over_frames(scan):
    points, normals, body = scan
    pts = torch.stack((points, points + 1.0))  # frame 1 is frame 0 moved by 1 m
    nrm = torch.stack((normals, normals))
    bod = torch.stack((body, body + 1.0))
    s = L.sample_points(pts, nrm, bod, L.SamplingConfig(100, 100, 2000), _gen())
    assert s.surface.shape == (2, 100, 3) and s.box.shape == (2, 2000, 3)
    assert (s.box[1] > 0.4).all() and (s.box[0] < 0.6).all()
    assert not torch.equal(s.surface[0] + 1.0, s.surface[1])  # frames drawn independently


def test_near_points_stay_in_the_box(scan):
    points, normals, body = scan
    cfg = L.SamplingConfig(10, 5000, 10, near_sigma=0.5, box_margin=0.1)
    s = L.sample_points(points, normals, body, cfg, _gen())
    lo, hi = body.amin(0) - 0.1, body.amax(0) + 0.1
    assert (s.near >= lo).all() and (s.near <= hi).all()
    # Near the surface for a small sigma: within a few sigmas of a scan sample.
    cfg = L.SamplingConfig(10, 2000, 10, near_sigma=0.01)
    s = L.sample_points(points, normals, body, cfg, _gen())
    offset = torch.cdist(s.near, points).amin(dim=-1)
    assert offset.max() < 0.06 and 0.005 < offset.mean() < 0.02


def test_box_points_are_uniform(scan):
    points, normals, body = scan
    cfg = L.SamplingConfig(10, 10, 20000, box_margin=0.1)
    s = L.sample_points(points, normals, body, cfg, _gen())
    lo, hi = body.amin(0) - 0.1, body.amax(0) + 0.1
    assert (s.box >= lo).all() and (s.box <= hi).all()
    u = (s.box - lo) / (hi - lo)  # uniform in [0, 1]^3: mean 1/2, variance 1/12
    assert torch.allclose(u.mean(0), torch.full((3,), 0.5), atol=0.01)
    assert torch.allclose(u.var(0), torch.full((3,), 1 / 12), atol=0.003)
    assert (u.amin(0) < 0.001).all() and (u.amax(0) > 0.999).all()


def test_paper_counts():
    assert (L.STAGE1.n_surface, L.STAGE1.n_near, L.STAGE1.n_box) == (10000, 10000, 2000)
    assert (L.STAGE2.n_surface, L.STAGE2.n_near, L.STAGE2.n_box) == (1000, 1000, 500)
    assert L.STAGE1.near_sigma == 0.1 and L.STAGE1.box_margin == 0.1


def test_determinism(scan):
    points, normals, body = scan
    a = L.sample_points(points, normals, body, L.TUTORIAL_STAGE2, _gen(7))
    b = L.sample_points(points, normals, body, L.TUTORIAL_STAGE2, _gen(7))
    c = L.sample_points(points, normals, body, L.TUTORIAL_STAGE2, _gen(8))
    for x, y in ((a.surface, b.surface), (a.near, b.near), (a.box, b.box)):
        assert torch.equal(x, y)
    assert not torch.equal(a.box, c.box)


def test_bad_inputs(scan):
    points, normals, body = scan
    cfg = L.TUTORIAL_STAGE2
    with pytest.raises(ValueError, match="scan_points must have shape"):
        L.sample_points(points[:, :2], normals, body, cfg, _gen())
    with pytest.raises(ValueError, match="scan_normals must have the shape"):
        L.sample_points(points, normals[:10], body, cfg, _gen())
    with pytest.raises(ValueError, match="body_verts has batch dimensions"):
        L.sample_points(points, normals, body[None], cfg, _gen())
    with pytest.raises(TypeError, match="generator must be a torch.Generator"):
        L.sample_points(points, normals, body, cfg, 0)
    with pytest.raises(ValueError, match="n_near must be an integer"):
        L.SamplingConfig(10, 0, 10)
    with pytest.raises(ValueError, match="near_sigma"):
        L.SamplingConfig(10, 10, 10, near_sigma=-0.1)
    with pytest.raises(ValueError, match="sdf_fn must map points"):
        L.sdf_and_gradient(lambda q: q.norm(dim=-1, keepdim=True), points)
    with pytest.raises(ValueError, match="same shape"):
        L.normal_loss(torch.zeros(5, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="weights must be"):
        L.igr_losses(sphere, sphere_samples(10), weights=(1, 1, 1))
