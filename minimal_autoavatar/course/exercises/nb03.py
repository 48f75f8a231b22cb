"""Checks for notebook 03, articulation-aware decoding."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io

import torch
import torch.nn as nn

from minimal_autoavatar.decoder import (
    DECODER_SIZES,
    DecoderConfig,
    SDFDecoder,
    neighbour_features,
)

from ._harness import Case, run_cases

__all__ = ["check_neighbour_features", "check_decode"]


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def check_neighbour_features(func) -> None:
    """Exercise 3.1: d_j = ||q - v_j|| and c_j = cos(q - v_j, n_j) for the k neighbours of
    every query, ``func(queries (..., N, 3), verts (..., V, 3), normals (..., V, 3), idx
    (..., N, k)) -> (d (..., N, k), c (..., N, k))``."""
    f64 = dict(dtype=torch.float64)
    verts = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.2, 0.0]], **f64)
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], **f64)
    g = torch.Generator().manual_seed(0)
    rv = torch.randn(40, 3, generator=g, **f64)
    rn = _unit(torch.randn(40, 3, generator=g, **f64))
    rq = torch.randn(25, 3, generator=g, **f64) * 0.5
    ridx = torch.randint(0, 40, (25, 6), generator=g)
    bv = torch.randn(2, 30, 3, generator=g, **f64)
    bn = _unit(torch.randn(2, 30, 3, generator=g, **f64))
    bq = torch.randn(2, 10, 3, generator=g, **f64)
    bidx = torch.randint(0, 30, (2, 10, 4), generator=g)

    def one(*q):
        return torch.tensor([q], **f64)

    cases = [
        Case("a query 2 cm straight out along the normal of vertex 0 (c = 1)",
             (one(0.0, 0.0, 0.02), verts, normals, torch.tensor([[0]]))),
        Case("a query 2 cm behind vertex 0 (c = -1)",
             (one(0.0, 0.0, -0.02), verts, normals, torch.tensor([[0]]))),
        Case("a query beside vertex 0, in its tangent plane (c = 0)",
             (one(0.03, 0.04, 0.0), verts, normals, torch.tensor([[0]]))),
        Case("a query exactly on vertex 1 (d = 0, and c = 0 rather than NaN)",
             (one(0.1, 0.0, 0.0), verts, normals, torch.tensor([[1, 0, 2]]))),
        Case("one query, its 3 neighbours in another order",
             (one(0.05, 0.05, 0.05), verts, normals, torch.tensor([[2, 0, 1]]))),
        Case("25 random queries, 6 neighbours each among 40 vertices", (rq, rv, rn, ridx)),
        Case("a batch of 2 frames, 10 queries, 4 neighbours each", (bq, bv, bn, bidx)),
    ]  # fmt: skip
    run_cases(
        "Exercise 3.1 (neighbour_features)",
        func,
        neighbour_features,
        cases,
        atol=1e-9,
        hint="x_j = q - v_j points from the vertex to the query; d_j = |x_j| (not squared); "
        "c_j = (x_j . n_j) / d_j, with c_j = 0 where d_j = 0 (torch.where on a safe d).",
    )


check_neighbour_features.reference = neighbour_features  # `yours_or_reference`


def _package_decode(net, queries, Z, verts, normals, knn_idx):
    """The package's decoder itself, in the argument order of exercise 3.2:
    ``net(queries, Z, verts, normals, knn_idx)``, f(q) (..., N) metres."""
    return net(queries, Z, verts, normals, knn_idx)


def _decoder(config: DecoderConfig, seed: int) -> SDFDecoder:
    """An SDFDecoder in float64 whose every part matters: the head's last layer, zero at the
    start of training (f = 0), gets random weights, and the logits a spread of a few units."""
    with torch.random.fork_rng():  # leaves the learner's random state alone
        torch.manual_seed(seed)
        net = SDFDecoder(config).double()
        with torch.no_grad():
            nn.init.normal_(net.head[-1].weight, std=0.5)
            nn.init.normal_(net.head[-1].bias, std=0.05)
            net.weight_logit.bias.normal_(std=1.0)
            if config.weight_norm:  # the gain g of g v / |v|
                net.weight_logit.parametrizations.weight.original0.mul_(8.0)
            else:
                net.weight_logit.weight.mul_(8.0)
    return net.eval()


def _blob(V: int, S: int, g: torch.Generator):
    """A random body: V vertices scattered about an ellipsoid, its outward unit normals
    (perturbed), and a random subsample knn_idx of S of them, sorted."""
    f64 = dict(dtype=torch.float64)
    axes = torch.tensor([0.12, 0.3, 0.09], **f64)
    u = _unit(torch.randn(V, 3, generator=g, **f64))
    verts = u * axes * (1 + 0.05 * torch.randn(V, 1, generator=g, **f64))
    normals = _unit(u / axes + 0.3 * torch.randn(V, 3, generator=g, **f64))
    knn_idx = torch.randperm(V, generator=g)[:S].sort().values
    return verts, normals, knn_idx


def _near(verts: torch.Tensor, n: int, g: torch.Generator, sigma: float = 0.03) -> torch.Tensor:
    pick = torch.randint(0, verts.shape[-2], (n,), generator=g)
    return verts[pick] + sigma * torch.randn(n, 3, generator=g, dtype=verts.dtype)


def _rotation(axis_angle: torch.Tensor) -> torch.Tensor:
    x, y, z = axis_angle.tolist()
    skew = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=torch.float64)
    return torch.linalg.matrix_exp(skew)


_NEIGHBOURS = (
    "decoder.knn over verts[..., knn_idx, :] returns indices into the S candidates, and "
    "knn_idx[sub] the template vertices they are, for z_j, d_j and c_j alike (nearest first)"
)
_HINTS = {
    "paper": _NEIGHBOURS + "; the weights are softmax(a) over the k neighbours (the last dim "
    "of the logits (..., N, k)), and net.head maps the pooled sum_j w_j e_j. This case has "
    "net.config.fade = False: the k nearest and no fade.",
    "fade": "with net.config.fade search the k + 1 nearest: the (k+1)-th is no neighbour, its "
    "distance is the fade's radius, phi_j = decoder.neighbour_fade(d_j, d_{k+1}) for the k "
    "nearest, and the weights are softmax(a + ln phi), which sum to 1 over the k.",
    "vertex": "d_j = 0 and c_j = 0 for a query on v_j (neighbour_features); NaN usually comes "
    "from dividing by d_j outside it. " + _NEIGHBOURS + ".",
    "moved": "f may depend on the body only through z_j, d_j and c_j, which a rigid motion of "
    "the body and the queries together leaves unchanged.",
    "large": "exp(1000) overflows (inf / inf = NaN): subtract each query's largest logit "
    "before exp, which changes no weight, or use torch.softmax.",
    "tutorial": _NEIGHBOURS + "; the input of net.point_mlp is [z_j, PE(d_j), PE(c_j)] in this "
    "order, with F = net.config.pos_freqs.",
    "batch": "keep the leading (frame) dimensions: slice the last ones (d[..., :k], "
    "verts[..., knn_idx, :]) and gather z_j from each frame's own Z (torch.gather along "
    "the vertex axis), not from frame 0.",
}


def check_decode(func) -> None:
    """Exercise 3.2: the decoder's forward pass from its parts, ``func(net, queries (..., N,
    3), Z (..., V, C), verts (..., V, 3), normals (..., V, 3), knn_idx (S,)) -> f (..., N)``,
    compared with the package's ``net(queries, Z, verts, normals, knn_idx)`` (`SDFDecoder`)."""
    f64 = dict(dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    small = DecoderConfig(feature_channels=6, k=4, hidden=16, pos_freqs=2)
    paper_net = _decoder(dataclasses.replace(small, fade=False), seed=0)
    net = _decoder(small, seed=0)
    verts, normals, knn_idx = _blob(60, 30, g)
    Z = torch.randn(60, 6, generator=g, **f64)
    q = _near(verts, 12, g)
    outside = torch.ones(60, dtype=torch.bool)
    outside[knn_idx] = False
    on = torch.cat((knn_idx[[0, 7]], torch.nonzero(outside)[:2, 0]))  # 2 in, 2 out of subsample
    q_on = torch.cat((verts[on], q[:3]))
    R, t = _rotation(torch.tensor([0.4, 2.5, -0.8])), torch.tensor([0.7, -0.2, 1.5], **f64)
    loud = copy.deepcopy(net)
    with torch.no_grad():
        loud.weight_logit.bias.add_(1000.0)  # logits about 1000: exp(1000) = inf in float64
    tut_cfg = DECODER_SIZES["tutorial"]
    tut = _decoder(tut_cfg, seed=1)
    tv, tn, tk = _blob(400, 230, g)
    tz = 0.3 * torch.randn(400, tut_cfg.feature_channels, generator=g, **f64)
    bv, bn, bk = _blob(50, 28, g)
    bv = torch.stack((bv, bv @ _rotation(torch.tensor([0.0, 0.3, 0.0])).T + 0.01))  # 2 frames
    bn = torch.stack((bn, bn @ _rotation(torch.tensor([0.0, 0.3, 0.0])).T))
    bz = torch.randn(2, 50, 6, generator=g, **f64)
    bq = torch.stack((_near(bv[0], 9, g), _near(bv[1], 9, g)))
    cases = [
        ("paper", Case("the paper's pooling (config fade = False): 12 queries near a random body "
                       "of 60 vertices, k = 4 of a subsample of 30", (paper_net, q, Z, verts,
                                                                       normals, knn_idx))),
        ("fade", Case("with the fade (config fade = True): the same body and queries",
                      (net, q, Z, verts, normals, knn_idx))),
        ("vertex", Case("4 queries exactly on template vertices (2 in the subsample, 2 not) and "
                        "3 near the body", (net, q_on, Z, verts, normals, knn_idx))),
        ("moved", Case("the body and its queries rotated and translated together (f does not "
                       "change)", (net, q @ R.T + t, Z, verts @ R.T + t, normals @ R.T,
                                   knn_idx))),
        ("large", Case("large weight logits, about 1000 (exp overflows unless the largest is "
                       "subtracted first)", (loud, q, Z, verts, normals, knn_idx))),
        ("tutorial", Case("the tutorial's sizes (C = 64, k = 10, H = 64, F = 4): 100 queries "
                          "near a body of 400 vertices, a subsample of 230",
                          (tut, _near(tv, 100, g), tz, tv, tn, tk))),
        ("batch", Case("a batch of 2 frames: queries (2, 9, 3), Z (2, 50, 6), verts and normals "
                       "(2, 50, 3)", (net, bq, bz, bv, bn, bk))),
    ]  # fmt: skip
    exercise = "Exercise 3.2 (decode)"
    for key, case in cases:
        with contextlib.redirect_stdout(io.StringIO()):
            run_cases(exercise, func, _package_decode, [case], atol=1e-9, rtol=1e-7,
                      hint=_HINTS[key])  # fmt: skip
    print(f"{exercise}: all {len(cases)} cases pass.")


check_decode.reference = _package_decode  # `yours_or_reference`: the package's SDFDecoder
