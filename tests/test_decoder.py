"""The articulation-aware decoder of Sec. 3.3: exact k-NN, rotation-invariant neighbour
features, softmax pooling, and an SDF that does not change when the body moves rigidly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from data_synth.body import build_template, pose_template
from geometry3d import quat_from_axis_angle, quat_rotate
from minimal_autoavatar.decoder import (
    DECODER_SIZES,
    DecoderConfig,
    SDFDecoder,
    knn,
    neighbour_fade,
    neighbour_features,
    template_plane_distance,
    weighted_pooling,
)

SMALL = DecoderConfig(feature_channels=8, k=6, hidden=16, pos_freqs=2)


@pytest.fixture(scope="module")
def body():
    """The tiny template in a random pose, float64, with random features."""
    t = build_template("A", "tiny")
    g = torch.Generator().manual_seed(0)
    quats = quat_from_axis_angle(0.3 * torch.randn(24, 3, generator=g, dtype=torch.float64))
    verts, normals = pose_template(t, quats, torch.tensor([0.1, 0.0, -0.2], dtype=torch.float64))
    Z = torch.randn(t.num_verts, SMALL.feature_channels, generator=g, dtype=torch.float64)
    return t, verts, normals, Z


def _decoder(config=SMALL, seed=0):
    torch.manual_seed(seed)
    dec = SDFDecoder(config).double()
    # the head's last layer starts at zero (f = 0); make it non-trivial for the tests
    torch.nn.init.normal_(dec.head[-1].weight, std=0.3, generator=torch.Generator().manual_seed(1))
    torch.nn.init.constant_(dec.head[-1].bias, 0.01)
    return dec


def _queries(verts, n, seed):
    g = torch.Generator().manual_seed(seed)
    pick = torch.randint(0, verts.shape[-2], (n,), generator=g)
    return verts[pick] + 0.03 * torch.randn(n, 3, generator=g, dtype=verts.dtype)


# ---------------------------------------------------------------------------------- knn


@pytest.mark.parametrize("chunk", [3, 64, 10_000])
@pytest.mark.parametrize("k", [1, 5, 20])
def test_knn_matches_ckdtree(chunk, k):
    """The blocked torch search (used on GPUs) against scipy."""
    g = torch.Generator().manual_seed(k + chunk)
    points = torch.rand(300, 3, generator=g, dtype=torch.float64)
    queries = torch.rand(250, 3, generator=g, dtype=torch.float64) * 1.2 - 0.1
    dist, idx = knn(queries, points, k, chunk=chunk, method="torch")
    want_d, want_i = cKDTree(points.numpy()).query(queries.numpy(), k)
    want_d, want_i = want_d.reshape(250, k), want_i.reshape(250, k)
    assert idx.dtype == torch.long and idx.shape == (250, k)
    np.testing.assert_allclose(dist.numpy(), want_d, atol=1e-12)
    np.testing.assert_array_equal(idx.numpy(), want_i)  # random data: no ties, same order


@pytest.mark.parametrize("method", ["torch", "kdtree"])
def test_knn_on_the_body_float32(method):
    t = build_template("A", "tiny")
    points = t.verts[t.knn_idx]
    queries = _queries(t.verts, 1000, seed=2).float()
    dist, idx = knn(queries, points, 20, method=method)
    assert dist.dtype == torch.float32
    want_d, want_i = cKDTree(points.double().numpy()).query(queries.double().numpy(), 20)
    np.testing.assert_allclose(dist.numpy(), want_d, atol=1e-6)
    same = [set(a) == set(b) for a, b in zip(idx.numpy(), want_i, strict=True)]
    assert np.mean(same) > 0.999  # float32 rounding may swap a near-tie at the k-th place


@pytest.mark.parametrize("method", ["torch", "kdtree"])
def test_knn_batches_broadcast(method):
    g = torch.Generator().manual_seed(3)
    points = torch.rand(2, 1, 80, 3, generator=g, dtype=torch.float64)
    queries = torch.rand(3, 40, 3, generator=g, dtype=torch.float64)
    dist, idx = knn(queries, points, 4, method=method)
    assert dist.shape == idx.shape == (2, 3, 40, 4)
    for a in range(2):
        for b in range(3):
            d, i = cKDTree(points[a, 0].numpy()).query(queries[b].numpy(), 4)
            np.testing.assert_array_equal(idx[a, b].numpy(), i)
            np.testing.assert_allclose(dist[a, b].numpy(), d, atol=1e-12)


@pytest.mark.parametrize("method", ["torch", "kdtree"])
def test_knn_distances_are_differentiable(method):
    g = torch.Generator().manual_seed(4)
    points = torch.rand(50, 3, generator=g, dtype=torch.float64)
    queries = torch.rand(10, 3, generator=g, dtype=torch.float64, requires_grad=True)
    dist, idx = knn(queries, points, 3, method=method)
    (grad,) = torch.autograd.grad(dist[:, 0].sum(), queries)
    want = (queries - points[idx[:, 0]]) / dist[:, :1]  # d|q - p|/dq, unit vectors
    torch.testing.assert_close(grad, want.detach())


def test_knn_errors():
    p, q = torch.rand(10, 3), torch.rand(5, 3)
    with pytest.raises(ValueError, match=r"k must be in \[1, S\] = \[1, 10\]"):
        knn(q, p, 11)
    with pytest.raises(ValueError, match="queries must have shape"):
        knn(torch.rand(5, 2), p, 3)
    with pytest.raises(ValueError, match="batch dimensions"):
        knn(torch.rand(2, 5, 3), torch.rand(3, 10, 3), 3)
    with pytest.raises(ValueError, match="method must be"):
        knn(q, p, 3, method="ball")


# ------------------------------------------------------------------- neighbour features


def test_neighbour_features_against_numpy(body):
    t, verts, normals, _ = body
    q = _queries(verts, 200, seed=5)
    _, sub = knn(q, verts[t.knn_idx], 7)
    idx = t.knn_idx[sub]
    d, c = neighbour_features(q, verts, normals, idx)
    qn, vn, nn = q.numpy(), verts.numpy(), normals.numpy()
    x = qn[:, None, :] - vn[idx.numpy()]
    want_d = np.linalg.norm(x, axis=-1)
    want_c = np.einsum("nkd,nkd->nk", x, nn[idx.numpy()]) / want_d
    np.testing.assert_allclose(d.numpy(), want_d, atol=1e-12)
    np.testing.assert_allclose(c.numpy(), want_c, atol=1e-12)


def test_neighbour_features_on_a_vertex_and_along_the_normal():
    verts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    q = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.02], [0.0, 0.0, -0.02]], dtype=torch.float64)
    q.requires_grad_(True)
    idx = torch.zeros(3, 1, dtype=torch.long)
    d, c = neighbour_features(q, verts, normals, idx)
    torch.testing.assert_close(d[:, 0], torch.tensor([0.0, 0.02, 0.02]).double())
    torch.testing.assert_close(c[:, 0], torch.tensor([0.0, 1.0, -1.0]).double())
    (grad,) = torch.autograd.grad((d + c).sum(), q, create_graph=True)
    (hess,) = torch.autograd.grad(grad.sum(), q)
    assert torch.isfinite(grad).all() and torch.isfinite(hess).all()


def test_neighbour_features_errors(body):
    _, verts, normals, _ = body
    q = torch.zeros(4, 3, dtype=torch.float64)
    V = verts.shape[0]
    with pytest.raises(ValueError, match=rf"outside \[0, {V}\)"):
        neighbour_features(q, verts, normals, torch.full((4, 2), V))
    with pytest.raises(ValueError, match="one row per query"):
        neighbour_features(q, verts, normals, torch.zeros(3, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="normals must have shape"):
        neighbour_features(q, verts, normals[:-1], torch.zeros(4, 2, dtype=torch.long))


# ---------------------------------------------------------------------------- pooling


def test_weighted_pooling():
    g = torch.Generator().manual_seed(6)
    feats = torch.randn(2, 5, 4, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(weighted_pooling(feats, torch.zeros(2, 5, 4).double()),
                               feats.mean(-2))  # fmt: skip
    big = torch.full((2, 5, 4), -1e4, dtype=torch.float64)
    big[..., 2] = 1e4  # a naive exp would overflow
    torch.testing.assert_close(weighted_pooling(feats, big), feats[..., 2, :])
    with pytest.raises(ValueError, match="logits must have shape"):
        weighted_pooling(feats, torch.zeros(2, 5, 3))


# ---------------------------------------------------------------------------- decoder


def test_parameter_counts_and_sizes():
    assert DecoderConfig().in_channels == 82  # the authors' first layer, 64 + 2 x 9
    assert DECODER_SIZES["paper"] == DecoderConfig()
    counts = {n: sum(p.numel() for p in SDFDecoder(c).parameters())
              for n, c in DECODER_SIZES.items()}  # fmt: skip
    assert counts["tutorial"] < counts["paper"] / 2


def test_sdf_starts_at_zero(body):
    t, verts, normals, Z = body
    dec = SDFDecoder(SMALL).double()
    f = dec(_queries(verts, 50, seed=7), Z, verts, normals, t.knn_idx)
    assert f.shape == (50,) and torch.equal(f, torch.zeros_like(f))


def test_rigid_motion_changes_nothing(body):
    t, verts, normals, Z = body
    dec = _decoder()
    q = _queries(verts, 300, seed=8)
    f = dec(q, Z, verts, normals, t.knn_idx)
    rot = quat_from_axis_angle(torch.tensor([0.7, -1.9, 0.4], dtype=torch.float64))
    shift = torch.tensor([1.5, -0.3, 2.0], dtype=torch.float64)

    def move(x):
        return quat_rotate(rot, x) + shift

    f_moved = dec(move(q), Z, move(verts), quat_rotate(rot, normals), t.knn_idx)
    assert float(f.detach().abs().max()) > 1e-3  # a non-trivial function
    torch.testing.assert_close(f_moved, f, atol=1e-10, rtol=0)


def test_order_of_knn_idx_changes_nothing(body):
    t, verts, normals, Z = body
    dec = _decoder()
    q = _queries(verts, 200, seed=9)
    perm = torch.randperm(len(t.knn_idx), generator=torch.Generator().manual_seed(0))
    f_perm = dec(q, Z, verts, normals, t.knn_idx[perm])
    torch.testing.assert_close(f_perm, dec(q, Z, verts, normals, t.knn_idx), atol=1e-12, rtol=0)


def test_details(body):
    t, verts, normals, Z = body
    dec = _decoder()
    q = _queries(verts, 100, seed=10)
    out = dec.forward_with_details(q, Z, verts, normals, t.knn_idx)
    assert out.idx.shape == out.weights.shape == out.d.shape == out.c.shape == (100, SMALL.k)
    torch.testing.assert_close(out.weights.sum(-1), torch.ones(100).double())
    assert bool(torch.isin(out.idx, t.knn_idx).all())  # neighbours come from the subsample
    assert bool((out.d[:, 1:] >= out.d[:, :-1]).all())  # nearest first
    torch.testing.assert_close(out.sdf, dec(q, Z, verts, normals, t.knn_idx))


def test_second_derivatives_wrt_queries(body):
    t, verts, normals, Z = body
    dec = _decoder()
    q = _queries(verts, 64, seed=11).requires_grad_(True)
    f = dec(q, Z, verts, normals, t.knn_idx)
    (grad,) = torch.autograd.grad(f.sum(), q, create_graph=True)
    eikonal = ((grad.norm(dim=-1) - 1.0) ** 2).mean()  # the IGR term needs d grad / d theta
    (hess,) = torch.autograd.grad(grad[:, 0].sum(), q, retain_graph=True)
    eikonal.backward()
    assert torch.isfinite(grad).all() and torch.isfinite(hess).all()
    assert float(hess.abs().max()) > 0
    for name, p in dec.named_parameters():  # grad f does not depend on the output's bias
        assert name == "head.2.bias" or (p.grad is not None and torch.isfinite(p.grad).all())
    # finite differences agree with autograd (away from a change of neighbours)
    eps = 1e-6
    e = torch.zeros(3, dtype=torch.float64)
    e[1] = eps
    with torch.no_grad():
        fd = dec(q + e, Z, verts, normals, t.knn_idx) - dec(q - e, Z, verts, normals, t.knn_idx)
    close = (fd / (2 * eps) - grad[:, 1].detach()).abs() < 1e-5
    assert close.float().mean() > 0.95


def test_batched_frames_equal_per_frame():
    t = build_template("A", "tiny")
    g = torch.Generator().manual_seed(12)
    quats = quat_from_axis_angle(0.3 * torch.randn(3, 24, 3, generator=g, dtype=torch.float64))
    verts, normals = pose_template(t, quats, torch.zeros(3, 3, dtype=torch.float64))
    Z = torch.randn(3, t.num_verts, SMALL.feature_channels, generator=g, dtype=torch.float64)
    q = torch.stack([_queries(verts[i], 40, seed=13 + i) for i in range(3)])
    dec = _decoder()
    f = dec(q, Z, verts, normals, t.knn_idx)
    assert f.shape == (3, 40)
    for i in range(3):
        torch.testing.assert_close(f[i], dec(q[i], Z[i], verts[i], normals[i], t.knn_idx))
    # one set of queries and features shared by every frame broadcasts
    f_shared = dec(q[0], Z[0], verts, normals, t.knn_idx)
    assert f_shared.shape == (3, 40)
    torch.testing.assert_close(f_shared[1], dec(q[0], Z[0], verts[1], normals[1], t.knn_idx))


def test_decoder_errors(body):
    t, verts, normals, Z = body
    dec = _decoder()
    q = _queries(verts, 10, seed=14)
    V = t.num_verts
    with pytest.raises(ValueError, match=rf"Z must have shape \(\.\.\., {V}, 8\)"):
        dec(q, Z[:-1], verts, normals, t.knn_idx)
    with pytest.raises(ValueError, match=r"Z must have shape.*config.feature_channels"):
        dec(q, Z[:, :-1], verts, normals, t.knn_idx)
    with pytest.raises(ValueError, match=r"knn_idx must hold vertex indices in \[0, V\)"):
        dec(q, Z, verts, normals, torch.tensor([0, 1, V + 3, 4, 5, 6, 7]))
    with pytest.raises(ValueError, match="fewer than config.k = 6"):
        dec(q, Z, verts, normals, t.knn_idx[:5])
    with pytest.raises(TypeError, match="knn_idx must be a long tensor"):
        dec(q, Z, verts, normals, t.knn_idx.float())
    with pytest.raises(ValueError, match="queries must have shape"):
        dec(q[:, :2], Z, verts, normals, t.knn_idx)


def _max_step(dec, t, verts, normals, Z, a, b, n):
    s = torch.linspace(0, 1, n + 1, dtype=torch.float64)[:, None]
    with torch.no_grad():
        return float(dec(a + s * (b - a), Z, verts, normals, t.knn_idx).diff().abs().max())


@pytest.mark.parametrize("fade", [False, True])
def test_fade_makes_the_sdf_continuous(body, fade):
    """Along a 25 cm segment the k-NN set changes many times. Without the fade f(q) jumps
    there: the largest step between neighbouring samples stays the same when the samples
    get 4 x closer. With it, f is continuous: the largest step shrinks with the spacing."""
    t, verts, normals, Z = body
    dec = _decoder(dataclasses.replace(SMALL, fade=fade))
    a, b = verts[100], verts[900]
    coarse, fine = (_max_step(dec, t, verts, normals, Z, a, b, n) for n in (5000, 20000))
    if fade:
        assert fine < 0.4 * coarse, (coarse, fine)
    else:
        assert fine > 0.8 * coarse > 1e-3, (coarse, fine)  # a jump of millimetres


def test_neighbour_fade():
    d = torch.tensor([[0.0, 0.01, 0.02, 0.04]], dtype=torch.float64)
    w = neighbour_fade(d, torch.tensor([0.04], dtype=torch.float64))
    torch.testing.assert_close(w, torch.tensor([[1.0, (1 - 1 / 16) ** 2, 0.5625, 0.0]]).double())
    feats = torch.randn(1, 4, 3, dtype=torch.float64)
    pooled = weighted_pooling(feats, torch.zeros(1, 4).double(), w)
    torch.testing.assert_close(pooled, (w[..., None] * feats).sum(-2) / w.sum())
    with pytest.raises(ValueError, match="fade must have the shape"):
        weighted_pooling(feats, torch.zeros(1, 4).double(), w[:, :3])


def test_template_prior_starts_from_the_posed_template():
    """With the prior, an untrained decoder is about the signed distance to the body: its
    zero level set lies within a few millimetres of the posed template, on both sides."""
    t = build_template("A", "tutorial")
    g = torch.Generator().manual_seed(14)
    quats = quat_from_axis_angle(0.2 * torch.randn(24, 3, generator=g, dtype=torch.float64))
    verts, normals = pose_template(t, quats, torch.zeros(3, dtype=torch.float64))
    dec = SDFDecoder(dataclasses.replace(SMALL, k=10, template_prior=True)).double()
    Z = torch.zeros(t.num_verts, SMALL.feature_channels, dtype=torch.float64)
    for h in (-0.01, 0.0, 0.02):
        f = dec(verts + h * normals, Z, verts, normals, t.knn_idx).detach()
        assert (f - h).median().abs() < 2.5e-3 and (f - h).abs().median() < 3e-3, h
    q = _queries(verts, 200, seed=15).requires_grad_(True)
    f = dec(q, Z, verts, normals, t.knn_idx)
    (grad,) = torch.autograd.grad(f.sum(), q)
    assert torch.isfinite(grad).all()
    d = torch.tensor([[0.01, 0.02]], dtype=torch.float64)
    c = torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    w = torch.tensor([1 / 2e-4, 1 / 5e-4], dtype=torch.float64)  # fade / (d^2 + eps^2)
    want = (w * c[0] * d[0]).sum() / w.sum()
    got = template_plane_distance(d, c, torch.tensor([[1.0, 1.0]]).double())
    torch.testing.assert_close(got, want[None])


def test_template_prior_follows_a_sphere_between_the_subsample():
    """On a sphere (radius 15 cm, vertices about 7.5 mm apart) displaced by 1 cm, the prior
    alone (a zero head) is the exact signed distance to within 0.3 mm at random points of the
    displaced surface; it averages the planes of the prior_k nearest of *all* vertices, so a
    coarse k-NN subsample for the network does not change it, and more neighbours bias it
    inwards (their tangent planes tilt away on a curved surface)."""
    import trimesh

    sphere = trimesh.creation.icosphere(4, radius=0.15)
    verts = torch.tensor(sphere.vertices)
    normals = verts / verts.norm(dim=-1, keepdim=True)
    g = torch.Generator().manual_seed(3)
    dirs = torch.randn(500, 3, generator=g, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    Z = torch.zeros(len(verts), SMALL.feature_channels, dtype=torch.float64)
    errors = {}
    for prior_k in (6, 20):
        dec = SDFDecoder(dataclasses.replace(SMALL, template_prior=True, prior_k=prior_k)).double()
        for h in (0.0, 0.01):
            heights = torch.full((len(verts),), h, dtype=torch.float64)
            for delta in (-0.004, 0.0, 0.004):  # inside, on and outside the displaced sphere
                f = dec(
                    dirs * (0.15 + h + delta), Z, verts, normals, torch.arange(len(verts)), heights
                )
                coarse = dec(
                    dirs * (0.15 + h + delta),
                    Z,
                    verts,
                    normals,
                    torch.arange(0, len(verts), 7),
                    heights,
                )
                torch.testing.assert_close(coarse, f)
                errors[prior_k, h, delta] = float((f.detach() - delta).abs().max())
    assert max(e for (k, _, _), e in errors.items() if k == 6) < 3e-4, errors
    assert all(errors[20, h, d] > errors[6, h, d] for (_, h, d) in errors), errors
    with pytest.raises(ValueError, match="prior_k"):
        DecoderConfig(prior_k=0)
    dec = SDFDecoder(dataclasses.replace(SMALL, template_prior=True, prior_k=len(verts) + 1))
    with pytest.raises(ValueError, match="prior_k"):
        dec(dirs.float(), Z.float(), verts.float(), normals.float(), torch.arange(len(verts)))
