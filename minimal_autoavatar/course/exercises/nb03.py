"""Checks for notebook 03, articulation-aware decoding."""

from __future__ import annotations

import torch

from minimal_autoavatar.decoder import neighbour_features, weighted_pooling

from ._harness import Case, run_cases

__all__ = ["check_neighbour_features", "check_weighted_pooling"]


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


def check_weighted_pooling(func) -> None:
    """Exercise 3.2: softmax over the k neighbours of the logits, then the weighted average
    of the features, ``func(features (..., N, k, F), logits (..., N, k)) -> (..., N, F)``."""
    f64 = dict(dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(5, 4, 3, generator=g, **f64)
    huge = torch.zeros(5, 4, **f64)
    huge[:, 2] = 50.0
    big = torch.randn(5, 4, generator=g, **f64) * 10.0 + 1000.0  # exp(1000) overflows
    cases = [
        Case("equal logits: the plain mean over the k neighbours",
             (feats, torch.zeros(5, 4, **f64))),
        Case("one logit far above the others: that neighbour's feature", (feats, huge)),
        Case("random logits for 5 queries, 4 neighbours, 3 channels",
             (feats, torch.randn(5, 4, generator=g, **f64))),
        Case("large logits around 1000 (exp overflows unless the maximum is subtracted)",
             (feats, big)),
        Case("large negative logits around -1000 (exp underflows to 0 / 0)",
             (feats, -big)),
        Case("a batch of 2 frames, 6 queries, 5 neighbours, 7 channels",
             (torch.randn(2, 6, 5, 7, generator=g, **f64),
              torch.randn(2, 6, 5, generator=g, **f64))),
        Case("k = 1: the only neighbour's feature",
             (feats[:, :1], torch.randn(5, 1, generator=g, **f64))),
    ]  # fmt: skip
    run_cases(
        "Exercise 3.2 (weighted_pooling)",
        func,
        weighted_pooling,
        cases,
        atol=1e-9,
        hint="w = torch.softmax(logits, dim=-1) (over the k neighbours, the last dim of the "
        "logits), then (w[..., None] * features).sum(-2): a weighted average, not a maximum.",
    )


check_weighted_pooling.reference = weighted_pooling  # `yours_or_reference`
