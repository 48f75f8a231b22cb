"""Reference solutions and plausible mistakes for the checks of notebook 03 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import torch

from minimal_autoavatar.course.exercises import check_decode
from minimal_autoavatar.decoder import (
    knn,
    neighbour_fade,
    neighbour_features,
    positional_encoding,
)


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


def _decode(net, q, Z, verts, normals, knn_idx, *, vertex_idx=True, all_vertices=False,
            fade="ln", radius_of=None, axis=-1, stable=True, z_mixed=False, z_frame0=False,
            head_first=False):  # fmt: skip
    """The decoder written out (a correct answer with the defaults), and one mistake each."""
    k, F = net.config.k, net.config.pos_freqs
    fading = net.config.fade if fade != "always" else True
    fading = fading and fade != "none"
    m = k + 1 if fading and radius_of is None else k
    if all_vertices:  # the k nearest of every vertex, not of the subsample
        _, idx = knn(q, verts, m)
    else:
        _, sub = knn(q, verts[..., knn_idx, :], m)
        idx = knn_idx[sub] if vertex_idx else sub
    d, c = neighbour_features(q, verts, normals, idx)
    if fading:
        radius = d[..., k] if radius_of is None else d[..., radius_of]
        phi = neighbour_fade(d[..., :k], radius)
    idx, d, c = idx[..., :k], d[..., :k], c[..., :k]
    z_idx = idx
    if z_mixed:  # the (N, k) indices flattened, then read back as (k, N) and transposed
        z_idx = idx.reshape(*idx.shape[:-2], k, -1).transpose(-1, -2)
    if z_frame0:  # vertex indices of every frame looked up in the first frame's features
        z = Z.reshape(-1, Z.shape[-1])[z_idx]
    else:
        z = torch.take_along_dim(Z[..., None, :, :], z_idx[..., None], dim=-2)
    pe = torch.cat((positional_encoding(d, F), positional_encoding(c, F)), -1)
    e = net.point_mlp(torch.cat((z, pe), -1))
    a = net.weight_logit(e)[..., 0]
    if fading and fade in ("ln", "always"):
        a = a + phi.log()
    if stable:
        w = torch.softmax(a, dim=axis)
    else:
        w = a.exp() / a.exp().sum(axis, keepdim=True)
    if fading and fade == "unnormalised":
        w = w * phi
    if head_first:  # the head on every neighbour, the outputs averaged
        return (w * net.head(e)[..., 0]).sum(-1)
    return net.head((w[..., None] * e).sum(-2))[..., 0]


def _decode_subsample_as_vertex(*a):  # the subsample's indices used as vertex indices
    return _decode(*a, vertex_idx=False)


def _decode_all_vertices(*a):  # the k nearest of all vertices, not of knn_idx
    return _decode(*a, all_vertices=True)


def _decode_no_fade(*a):  # plain softmax(a) even with config.fade
    return _decode(*a, fade="none")


def _decode_always_fade(*a):  # the fade even where config.fade is False
    return _decode(*a, fade="always")


def _decode_fade_radius_kth(*a):  # k neighbours, the k-th as the fade's radius
    return _decode(*a, radius_of=-1)


def _decode_fade_not_renormalised(*a):  # softmax(a) phi, which no longer sums to 1
    return _decode(*a, fade="unnormalised")


def _decode_softmax_over_queries(*a):  # softmax over the N queries, not the k neighbours
    return _decode(*a, axis=-2)


def _decode_naive_softmax(*a):  # exp(a) / sum exp(a): NaN for logits around 1000
    return _decode(*a, stable=False)


def _decode_z_of_wrong_neighbour(*a):  # z gathered by indices reshaped in the wrong order
    return _decode(*a, z_mixed=True)


def _decode_z_of_frame_0(*a):  # Z flattened over frames: every frame reads frame 0's z
    return _decode(*a, z_frame0=True)


def _decode_head_per_neighbour(*a):  # the head before the pooling
    return _decode(*a, head_first=True)


def _decode_right(*a):  # the written-out decoder; must pass (tests its own mistakes' base)
    return _decode(*a)


CASES = {
    "check_neighbour_features": (
        neighbour_features,
        [_nf_unnormalised, _nf_wrong_sign, _nf_squared, _nf_nan_on_vertex,
         _nf_vertex_index_mixup],
    ),
    "check_decode": (
        check_decode.reference,  # the package's SDFDecoder
        [_decode_subsample_as_vertex, _decode_no_fade, _decode_fade_radius_kth,
         _decode_softmax_over_queries, _decode_naive_softmax, _decode_z_of_wrong_neighbour,
         _decode_z_of_frame_0, _decode_all_vertices, _decode_always_fade,
         _decode_fade_not_renormalised, _decode_head_per_neighbour],
    ),
}  # fmt: skip
