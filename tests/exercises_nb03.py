"""Reference solutions and plausible mistakes for the checks of notebook 03 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import torch

from minimal_autoavatar.decoder import neighbour_features, weighted_pooling


def _gather(x, idx):  # x (..., V, D) at idx (..., N, k), by plain indexing
    batch = torch.broadcast_shapes(x.shape[:-2], idx.shape[:-2])
    x, idx = x.expand(*batch, *x.shape[-2:]), idx.expand(*batch, *idx.shape[-2:])
    return torch.stack([xb[ib] for xb, ib in zip(x.reshape(-1, *x.shape[-2:]),
                                                 idx.reshape(-1, *idx.shape[-2:]), strict=True)]
                       ).reshape(*batch, *idx.shape[-2:], x.shape[-1])  # fmt: skip


def _nf_unnormalised(q, verts, normals, idx):  # c = x . n, the cosine never divided by d
    x = q[..., :, None, :] - _gather(verts, idx)
    return x.norm(dim=-1), (x * _gather(normals, idx)).sum(-1)


def _nf_wrong_sign(q, verts, normals, idx):  # v - q: the query-to-vertex vector
    x = _gather(verts, idx) - q[..., :, None, :]
    d = x.norm(dim=-1)
    return d, torch.nan_to_num((x * _gather(normals, idx)).sum(-1) / d)


def _nf_squared(q, verts, normals, idx):  # d^2 instead of d
    d, c = neighbour_features(q, verts, normals, idx)
    return d**2, c


def _nf_nan_on_vertex(q, verts, normals, idx):  # 0 / 0 at a query on a vertex
    x = q[..., :, None, :] - _gather(verts, idx)
    d = x.norm(dim=-1)
    return d, (x * _gather(normals, idx)).sum(-1) / d


def _nf_vertex_index_mixup(q, verts, normals, idx):  # the normal of the nearest, for all j
    d, _ = neighbour_features(q, verts, normals, idx)
    x = q[..., :, None, :] - _gather(verts, idx)
    n0 = _gather(normals, idx[..., :1])
    return d, torch.nan_to_num((x * n0).sum(-1) / d)


def _pool_wrong_axis(features, logits):  # softmax over the queries, not the neighbours
    return (torch.softmax(logits, dim=-2)[..., None] * features).sum(-2)


def _pool_max(features, logits):  # PointNet's max pooling
    return features.max(dim=-2).values


def _pool_unnormalised(features, logits):  # exp(a) without dividing by the sum
    return (logits.exp()[..., None] * features).sum(-2)


def _pool_naive_exp(features, logits):  # exp(a) / sum exp(a): overflows at a ~ 1000
    w = logits.exp() / logits.exp().sum(-1, keepdim=True)
    return (w[..., None] * features).sum(-2)


def _pool_sigmoid(features, logits):  # independent sigmoid weights, averaged
    w = torch.sigmoid(logits)
    return (w[..., None] * features).sum(-2) / logits.shape[-1]


CASES = {
    "check_neighbour_features": (
        neighbour_features,
        [_nf_unnormalised, _nf_wrong_sign, _nf_squared, _nf_nan_on_vertex,
         _nf_vertex_index_mixup],
    ),
    "check_weighted_pooling": (
        weighted_pooling,
        [_pool_wrong_axis, _pool_max, _pool_unnormalised, _pool_naive_exp, _pool_sigmoid],
    ),
}  # fmt: skip
