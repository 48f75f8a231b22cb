"""Articulation-aware shape decoding (paper Sec. 3.3): per-vertex features Z -> an SDF f(q).

The SDF is modelled directly in posed space, without a warp to a canonical pose (the paper
finds canonicalisation amplifies small errors of the body fit). A query point q is tied to
the posed body through its k nearest template vertices {v_j}, j in N_k(q) (k = 20, searched
among a uniform subsample of the template, ``Template.knn_idx``; Sec. 3.4). Neural Actor
uses the single closest surface point instead, which is ambiguous where body parts meet
(armpits, crotch): there a query is close to two parts at once, and the closest point
jumps from one to the other. With k neighbours both parts take part, with learned weights.

For each neighbour j the decoder sees [z_j, d_j, c_j]:

* z_j, the dynamic feature of vertex j (Sec. 3.2, ``DynamicFeatureEncoder``);
* d_j = ||q - v_j||, the distance, metres;
* c_j = cos(x_j, n_j), x_j = q - v_j, the cosine between the vertex-to-query vector and the
  vertex normal n_j: +1 straight out of the surface, -1 straight behind it.

d_j and c_j do not change when the body and the query move rigidly together, so the
decoder is rotation- and translation-invariant by construction: the same network serves
every pose. A PointNet-like MLP maps each neighbour to a feature and a weight logit; max
pooling is replaced by a softmax-weighted average over the k neighbours (smoother); a
head maps the pooled feature to f(q). One departure from the paper (`neighbour_fade`): each
weight fades to zero before its neighbour leaves the k nearest, so f(q) has no jumps where
the neighbour set changes. A second one, optional (``template_prior``, used by the tutorial
training config): the network predicts the residual from the posed template's own signed
distance, or from the template displaced by per-vertex prior heights (``prior_heights``:
the last observed heights plus a predicted change, `model.ModelConfig.predict_change`), so
that a few hundred CPU iterations suffice; that prior averages the tangent planes of the
``prior_k`` nearest of *all* template vertices, so it follows the displaced template closely.

From the authors' code (not in the paper): d and c pass a small positional encoding; the
MLP is 82 -> 128 -> 128 (64 feature channels + 2 x 9 encoded scalars) with Softplus(beta
= 100) and weight normalisation, as in IGR's network; the head is 128 -> 128 -> 1.

Shapes: queries (..., N, 3) metres; per-vertex tensors (..., V, *); leading batch
dimensions (e.g. frames) broadcast. Lengths are metres, f(q) is a signed distance in
metres, negative inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
from torch.nn.utils.parametrizations import weight_norm

from geometry3d import check_shape

__all__ = [
    "knn",
    "neighbour_features",
    "positional_encoding",
    "weighted_pooling",
    "neighbour_fade",
    "template_plane_distance",
    "template_prior",
    "DecoderConfig",
    "DECODER_SIZES",
    "DecoderDetails",
    "SDFDecoder",
]


# ------------------------------------------------------------------ k nearest neighbours


def _batch_shape(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> torch.Size:
    try:
        return torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"{name_a} {tuple(a.shape)} and {name_b} {tuple(b.shape)} must have leading batch "
            "dimensions that match or broadcast (e.g. (B, N, 3) and (B, S, 3), or (1, S, 3))."
        ) from None


def _morton_order(x: torch.Tensor, bits: int = 10) -> torch.Tensor:
    """(N,) permutation of points x (N, 3) along a Z-order (Morton) curve: consecutive
    points of the result are close in space, so a block of them fits in a small ball."""
    lo, extent = x.min(0).values, (x.max(0).values - x.min(0).values).max()
    cells = ((x - lo) / extent.clamp_min(1e-12) * (2**bits - 1)).long()  # (N, 3), cubic cells
    code = torch.zeros(len(x), dtype=torch.long, device=x.device)
    for b in range(bits):  # interleave the bits of the three cell coordinates
        for axis in range(3):
            code |= ((cells[:, axis] >> b) & 1) << (3 * b + axis)
    return code.argsort()


def knn(
    queries: torch.Tensor, points: torch.Tensor, k: int, chunk: int = 64, method: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest ``points`` of every query, exact, nearest first.

    queries: (..., N, 3) metres. points: (..., S, 3) metres; the batch dimensions match or
    broadcast. k: 1 <= k <= S. chunk: queries per block; memory stays at about chunk x S
    distances, whatever N is.
    Returns (dist (..., N, k) metres, ascending; idx (..., N, k) long in [0, S)). The
    distances are differentiable with respect to queries and points; the indices are
    piecewise constant.

    Brute force (``torch.cdist`` + ``topk``) on blocks of queries, with exact pruning: the
    queries are ordered along a Morton curve, so that a block of them is compact, with a
    bounding box B, centre m and radius rho (the farthest query from m). If D_k is the
    distance from m to its k-th nearest point, every query q of the block has its k
    nearest within u = D_k + rho (triangle inequality: |q - m| <= rho), and a point farther
    than u from the box B is farther than u from every q in it. Only the points within u
    of B are compared (for near-surface queries on the body, about half of S).

    method: "auto" (the default) uses scipy's cKDTree for CPU tensors, several times faster
    there (benchmarks/knn.py), and the blocked torch search on other devices; "torch" or
    "kdtree" force one. Both are exact; they may order exactly equal distances differently.
    """
    check_shape("queries", queries, (3,), "Pass query points (..., N, 3) in metres.")
    check_shape("points", points, (-1, 3), "Pass candidate points (..., S, 3) in metres.")
    S = points.shape[-2]
    if not 1 <= k <= S:
        raise ValueError(
            f"k must be in [1, S] = [1, {S}] (S = points.shape[-2]), got {k}: use fewer "
            "neighbours or more candidate points."
        )
    if chunk < 1:
        raise ValueError(f"chunk must be a positive number of queries per block, got {chunk}.")
    if queries.dim() < 2:
        raise ValueError(f"queries must have shape (..., N, 3), got {tuple(queries.shape)}.")
    batch = _batch_shape("queries", queries, "points", points)
    N = queries.shape[-2]
    q = queries.expand(*batch, N, 3).reshape(-1, N, 3)
    p = points.expand(*batch, S, 3).reshape(-1, S, 3)
    if method not in ("auto", "torch", "kdtree"):
        raise ValueError(f'method must be "auto", "torch" or "kdtree", got {method!r}.')
    if method == "kdtree" or (method == "auto" and q.device.type == "cpu"):
        idx = _knn_kdtree(q, p, k)
    else:
        idx = _knn_blocks(q, p, k, chunk)
    nearest = torch.gather(p, 1, idx.reshape(idx.shape[0], N * k, 1).expand(-1, -1, 3))
    dist = (q[:, :, None, :] - nearest.reshape(-1, N, k, 3)).norm(dim=-1)  # (B, N, k)
    return dist.reshape(*batch, N, k), idx.reshape(*batch, N, k)


def _knn_kdtree(q: torch.Tensor, p: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) indices by scipy's cKDTree, one tree per batch entry (CPU tensors)."""
    from scipy.spatial import cKDTree

    out = []
    qs, ps = q.detach().cpu().double().numpy(), p.detach().cpu().double().numpy()
    for qb, pb in zip(qs, ps, strict=True):
        _, i = cKDTree(pb).query(qb, k)
        out.append(torch.from_numpy(i.reshape(len(qb), k)))
    return torch.stack(out).to(device=q.device, dtype=torch.long)


def _knn_blocks(q: torch.Tensor, p: torch.Tensor, k: int, chunk: int) -> torch.Tensor:
    """(B, N, k) indices by the blocked, pruned brute force of `knn` (any device)."""
    N = q.shape[1]
    idx = torch.empty(q.shape[0], N, k, dtype=torch.long, device=q.device)
    with torch.no_grad():
        for b in range(q.shape[0]):
            qb, pb = q[b].detach(), p[b].detach()
            order = _morton_order(qb)
            for start in range(0, N, chunk):
                sel = order[start : start + chunk]
                block = qb[sel]  # (n, 3)
                lo, hi = block.min(0).values, block.max(0).values
                m = 0.5 * (lo + hi)
                u = (pb - m).norm(dim=-1).kthvalue(k).values + (block - m).norm(dim=-1).max()
                to_box = torch.maximum(lo - pb, pb - hi).clamp_min(0.0).norm(dim=-1)  # (S,)
                # the relative slack of 1e-5 keeps points on the boundary despite rounding
                near = torch.nonzero(to_box <= u * (1 + 1e-5)).squeeze(1)
                dist = torch.cdist(block, pb[near], compute_mode="donot_use_mm_for_euclid_dist")
                idx[b, sel] = near[dist.topk(k, dim=-1, largest=False).indices]
    return idx


def _gather_vertices(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (..., V, D) at idx (..., N, k) -> (..., N, k, D); batch dimensions broadcast."""
    batch = torch.broadcast_shapes(x.shape[:-2], idx.shape[:-2])
    V, D = x.shape[-2:]
    N, k = idx.shape[-2:]
    xb = x.expand(*batch, V, D).reshape(-1, V, D)
    ib = idx.expand(*batch, N, k).reshape(-1, N * k, 1).expand(-1, -1, D)
    return torch.gather(xb, 1, ib).reshape(*batch, N, k, D)


# ------------------------------------------------------- rotation-invariant features


def neighbour_features(
    queries: torch.Tensor, verts: torch.Tensor, normals: torch.Tensor, idx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sec. 3.3: d_j = ||q - v_j|| and c_j = cos(q - v_j, n_j) for the neighbours j of q.

    queries: (..., N, 3) metres. verts, normals: (..., V, 3) posed vertices (metres) and
    their unit normals. idx: (..., N, k) long, indices into the V vertices (e.g. from
    `knn`). Batch dimensions broadcast.
    Returns (d (..., N, k) metres, c (..., N, k) in [-1, 1]). A query on a vertex has d = 0
    and c = 0 there, with finite derivatives of every order.
    """
    check_shape("queries", queries, (3,), "Pass query points (..., N, 3) in metres.")
    check_shape("verts", verts, (-1, 3), "Pass posed vertices (..., V, 3) in metres.")
    check_shape("normals", normals, verts.shape[-2:], "Pass one unit normal per vertex.")
    if idx.dtype != torch.long or idx.dim() < 2:
        raise ValueError(
            f"idx must be a long tensor (..., N, k) of vertex indices, got {idx.dtype} of "
            f"shape {tuple(idx.shape)}."
        )
    if idx.shape[-2] != queries.shape[-2]:
        raise ValueError(
            f"idx must have shape (..., N, k) with N = {queries.shape[-2]} (one row per "
            f"query), got {tuple(idx.shape)}."
        )
    V = verts.shape[-2]
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= V):
        raise ValueError(f"idx must index the V = {V} vertices, got values outside [0, {V}).")
    v = _gather_vertices(verts, idx)  # (..., N, k, 3)
    n = _gather_vertices(normals, idx)
    x = queries[..., :, None, :] - v  # x_j = q - v_j, the vertex-to-query vector
    sq = (x * x).sum(-1)
    # sqrt and 1/d are not differentiable at 0: evaluate them on a safe value there.
    on_vertex = sq == 0
    safe = torch.where(on_vertex, torch.ones_like(sq), sq)
    d = torch.where(on_vertex, torch.zeros_like(sq), safe.sqrt())
    c = torch.where(on_vertex, torch.zeros_like(sq), (x * n).sum(-1) / safe.sqrt())
    return d, c


def positional_encoding(x: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """PE(x) = [x, sin(2^l pi x), cos(2^l pi x) for l = 0 .. num_freqs-1], last dim appended.

    x: any shape (..., ) of scalars. Returns (..., 1 + 2 num_freqs). num_freqs = 0 gives x
    alone. For d in metres the highest of 4 frequencies has a period of 25 cm, so nearby
    neighbours stay on the smooth side of every sine; c in [-1, 1] spans a few periods.
    """
    if num_freqs < 0:
        raise ValueError(f"num_freqs must be >= 0, got {num_freqs}.")
    out = [x[..., None]]
    if num_freqs:
        freqs = math.pi * 2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)
        angles = x[..., None] * freqs
        out += [angles.sin(), angles.cos()]
    return torch.cat(out, dim=-1)


def weighted_pooling(
    features: torch.Tensor, logits: torch.Tensor, fade: torch.Tensor | None = None
) -> torch.Tensor:
    """The weighted average pooling of Sec. 3.3 (max pooling of PointNet, made smooth).

    features: (..., N, k, F), one feature per neighbour. logits: (..., N, k), one weight
    logit per neighbour. Returns (..., N, F) = sum_j w_j features_j with w = softmax of the
    logits over the k neighbours (w_j > 0, sum_j w_j = 1). ``torch.softmax`` subtracts the
    largest logit before exponentiating, so large logits do not overflow.

    fade: optional (..., N, k) factors in [0, 1] that multiply the weights before they are
    renormalised (`neighbour_fade`), so that a neighbour about to leave the k nearest counts
    for nothing; None is the paper's plain softmax.
    """
    check_shape("features", features, (-1, -1, -1), "Pass per-neighbour features (..., N, k, F).")
    if logits.shape != features.shape[:-1]:
        raise ValueError(
            f"logits must have shape (..., N, k) = {tuple(features.shape[:-1])}, one per "
            f"neighbour of features {tuple(features.shape)}, got {tuple(logits.shape)}."
        )
    return _pool(features, _pooling_weights(logits, fade))


def _pool(features: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (w[..., None] * features).sum(-2)


def _pooling_weights(logits: torch.Tensor, fade: torch.Tensor | None) -> torch.Tensor:
    w = torch.softmax(logits, dim=-1)
    if fade is None:
        return w
    if fade.shape != logits.shape:
        raise ValueError(
            f"fade must have the shape of logits {tuple(logits.shape)}, got {tuple(fade.shape)}."
        )
    w = w * fade
    return w / w.sum(-1, keepdim=True).clamp_min(1e-12)


def neighbour_fade(d: torch.Tensor, d_next: torch.Tensor) -> torch.Tensor:
    """How much each of the k nearest neighbours may count: (1 - (d_j / d_{k+1})^2)^2.

    d: (..., N, k) distances of the k nearest, metres. d_next: (..., N) the distance of the
    (k+1)-th nearest. Returns (..., N, k) in [0, 1]: 1 for a neighbour much closer than the
    (k+1)-th, falling to 0 (with zero slope) as it gets as far as the (k+1)-th.

    Why: the k-NN set changes where a query is as far from its k-th neighbour as from the
    (k+1)-th; there one neighbour is swapped for another, and with plain softmax pooling
    f(q) jumps (by millimetres on an untrained decoder; marching cubes shows the jumps as
    ridges). Where the swap happens both the leaving and the entering neighbour have
    d = d_{k+1}, i.e. weight 0, so the pooled feature and f(q) are continuous. This is not
    in the paper nor in the authors' code; ``DecoderConfig(fade=False)`` removes it.
    """
    r = (d / d_next[..., None].clamp_min(1e-12)).clamp(max=1.0)
    return (1.0 - r * r) ** 2


def template_plane_distance(
    d: torch.Tensor,
    c: torch.Tensor,
    fade: torch.Tensor,
    eps: float = 0.01,
    heights: torch.Tensor | None = None,
) -> torch.Tensor:
    """sum_j w_j ((q - v_j) . n_j - h_j): the signed distance from q to its neighbours'
    tangent planes, each moved out by h_j along its normal (h = 0 when ``heights`` is None),
    averaged with weights w_j proportional to fade_j / (d_j^2 + eps^2).

    d, c, fade: (..., N, k) from `neighbour_features` and `neighbour_fade` (which makes the
    average continuous in q); c_j d_j is the signed distance of q to the plane through v_j
    normal to n_j. eps: metres, keeps the weights finite on a vertex. Returns (..., N) metres,
    about the signed distance to the posed template (negative inside; on the tutorial
    template within 1-2 mm of it in the median, 0-2 cm from the surface): the starting point
    of a decoder with ``DecoderConfig(template_prior=True)``. Nearer planes weigh more,
    because far neighbours' planes tilt away on a curved body and bias the average inwards.
    heights: optional (..., N, k) metres, the prior heights of the neighbours: the zero level
    then sits about h out along the normals, a smoothed copy of the displaced template
    (`model.ModelConfig.predict_change`: the last heights plus a predicted change).
    """
    w = fade / (d * d + eps * eps)
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    plane = c * d if heights is None else c * d - heights
    return (w * plane).sum(-1)


def template_prior(
    queries: torch.Tensor,
    verts: torch.Tensor,
    normals: torch.Tensor,
    k: int,
    heights: torch.Tensor | None = None,
) -> torch.Tensor:
    """The decoder's template prior: `template_plane_distance` over the k nearest of the
    given vertices (every one a candidate), faded out before the (k+1)-th.

    queries: (..., N, 3) metres. verts, normals: (..., V, 3) the posed template and its unit
    normals. k: 1 <= k <= V. heights: optional (..., V) metres, each vertex's plane moved out
    by its height (the prior heights). Returns (..., N) metres, negative inside: about the
    signed distance to the template displaced by ``heights``.
    """
    V = verts.shape[-2]
    if not 1 <= k <= V:
        raise ValueError(
            f"prior_k must be in [1, V] = [1, {V}] (the template's vertices), got {k}: use "
            "a smaller DecoderConfig.prior_k."
        )
    extra = k < V
    _, idx = knn(queries, verts, k + 1 if extra else k)
    d, c = neighbour_features(queries, verts, normals, idx)
    fade = neighbour_fade(d[..., :k], d[..., k]) if extra else torch.ones_like(d)
    h = None
    if heights is not None:
        h = _gather_vertices(heights[..., None], idx[..., :k])[..., 0]  # (..., N, k)
    return template_plane_distance(d[..., :k], c[..., :k], fade, heights=h)


# ------------------------------------------------------------------------- the decoder


@dataclass(frozen=True)
class DecoderConfig:
    """Sizes of `SDFDecoder`; the defaults are the paper's (with the authors' code).

    feature_channels: C, channels of the per-vertex features Z (= the encoder's).
    k: neighbours per query (paper: 20).
    hidden: width of the per-neighbour MLP and of the head (paper: 128).
    pos_freqs: frequencies of the positional encoding of d and c (0 = raw d and c); the
        paper's first layer takes 82 = 64 + 2 (1 + 2 x 4) inputs, i.e. 4 frequencies.
    softplus_beta: sharpness of Softplus(beta), a smooth ReLU whose second derivative
        exists (the Eikonal loss differentiates f twice); 100 as in IGR.
    weight_norm: reparametrise every linear layer as g v / ||v|| (IGR's network).
    fade: fade each neighbour's pooling weight out before it leaves the k nearest
        (`neighbour_fade`), so that f(q) is continuous; False is the paper's pooling.
    template_prior: add `template_prior` (`template_plane_distance` over the nearest
        vertices), about the signed distance to the posed template, to the head's output, so
        the network learns only the residual (personal shape and dynamics) and starts from
        the body instead of f = 0. Not in the paper; the ``tutorial`` training config
        (`train.CONFIGS`) uses it because it trains for hundreds of iterations, not 90 000.
    prior_k: the neighbours whose tangent planes the template prior averages, searched among
        *all* template vertices (not the k-NN subsample of the network's neighbours): the
        prior is then close to the displaced template itself, not a copy smoothed over the
        subsample's spacing (`benchmarks/template_prior.py`).
    """

    feature_channels: int = 64
    k: int = 20
    hidden: int = 128
    pos_freqs: int = 4
    softplus_beta: float = 100.0
    weight_norm: bool = True
    fade: bool = True
    template_prior: bool = False
    prior_k: int = 6

    def __post_init__(self):
        for name in ("feature_channels", "k", "hidden", "prior_k"):
            if getattr(self, name) < 1:
                raise ValueError(f"DecoderConfig.{name} must be >= 1, got {getattr(self, name)}.")
        if self.pos_freqs < 0:
            raise ValueError(f"DecoderConfig.pos_freqs must be >= 0, got {self.pos_freqs}.")

    @property
    def in_channels(self) -> int:
        """Inputs per neighbour: C + 2 (1 + 2 pos_freqs), 82 at the paper's size."""
        return self.feature_channels + 2 * (1 + 2 * self.pos_freqs)


# The paper's size, and one for a laptop CPU. The tutorial template's k-NN subsample is
# coarser than SMPL's (about 3.2 cm between candidates instead of 2.1 cm), so 10 neighbours
# cover about the same patch of skin (radius ~6 cm) as the paper's 20; hidden 64 makes the
# per-neighbour MLP, where almost all the time goes (N k rows), 3-4 times cheaper. C stays
# at 64, the channels of the tutorial encoder (ENCODER_SIZES keeps the paper's 64).
DECODER_SIZES: dict[str, DecoderConfig] = {
    "paper": DecoderConfig(feature_channels=64, k=20, hidden=128, pos_freqs=4),
    "tutorial": DecoderConfig(feature_channels=64, k=10, hidden=64, pos_freqs=4),
}


@dataclass
class DecoderDetails:
    """What `SDFDecoder.forward_with_details` computed on the way to f(q).

    sdf: (..., N) metres. idx: (..., N, k) long, the neighbours N_k(q) as indices into the
    V template vertices (not into knn_idx), nearest first. weights: (..., N, k), the
    pooling weights (softmax, times the fade when config.fade; sum to 1 over k). d, c:
    (..., N, k), the neighbour features.
    """

    sdf: torch.Tensor
    idx: torch.Tensor
    weights: torch.Tensor
    d: torch.Tensor
    c: torch.Tensor


class SDFDecoder(nn.Module):
    """Sec. 3.3: f(q) from the k nearest posed template vertices and their features.

    per neighbour j:  e_j = MLP([z_j, PE(d_j), PE(c_j)])     (C + 2(1 + 2F) -> H -> H)
                      a_j = linear(e_j)                       (H -> 1, a weight logit)
    pooling:          e = sum_j softmax(a)_j e_j              (`weighted_pooling`)
    head:             f(q) = head(e)                          (H -> H -> 1)

    The head's last layer starts at zero, so f(q) = 0 everywhere before training (the
    zero level set is undecided, every gradient comes from the data); the other layers
    keep PyTorch's default initialisation. With ``config.template_prior`` the decoder starts
    from the posed template instead: f(q) = head(e) + `template_plane_distance`.
    """

    def __init__(self, config: DecoderConfig = DecoderConfig()):
        super().__init__()
        self.config = config
        H = config.hidden

        def linear(n_in: int, n_out: int, zero: bool = False) -> nn.Module:
            layer = nn.Linear(n_in, n_out)
            if zero:
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
            # weight_norm of a zero matrix would divide by 0; the zero layer stays plain.
            return weight_norm(layer) if config.weight_norm and not zero else layer

        def act() -> nn.Module:
            return nn.Softplus(beta=config.softplus_beta)

        self.point_mlp = nn.Sequential(
            linear(config.in_channels, H), act(), linear(H, H), act()
        )  # PointNet's shared per-point MLP
        self.weight_logit = linear(H, 1)
        self.head = nn.Sequential(linear(H, H), act(), linear(H, 1, zero=True))

    def _check(self, queries, Z, verts, normals, knn_idx) -> None:
        C = self.config.feature_channels
        check_shape("queries", queries, (-1, 3), "Pass query points (..., N, 3) in metres.")
        check_shape("verts", verts, (-1, 3), "Pass the posed template vertices (..., V, 3).")
        V = verts.shape[-2]
        check_shape("normals", normals, (V, 3), f"Pass one unit normal per vertex, (..., {V}, 3).")
        check_shape(
            "Z",
            Z,
            (V, C),
            f"Pass one feature of C = {C} channels (config.feature_channels) per vertex, "
            f"(..., {V}, {C}), e.g. the output of DynamicFeatureEncoder.",
        )
        if not isinstance(knn_idx, torch.Tensor) or knn_idx.dtype != torch.long:
            raise TypeError("knn_idx must be a long tensor (S,), e.g. Template.knn_idx.")
        if knn_idx.dim() != 1:
            raise ValueError(f"knn_idx must have shape (S,), got {tuple(knn_idx.shape)}.")
        S = knn_idx.shape[0]
        if S and (int(knn_idx.min()) < 0 or int(knn_idx.max()) >= V):
            raise ValueError(
                f"knn_idx must hold vertex indices in [0, V) = [0, {V}), got values in "
                f"[{int(knn_idx.min())}, {int(knn_idx.max())}]: it belongs to another template?"
            )
        if self.config.k > S:
            raise ValueError(
                f"knn_idx holds S = {S} candidates, fewer than config.k = {self.config.k} "
                "neighbours: use a smaller k or a larger subsample."
            )

    def forward_with_details(
        self,
        queries: torch.Tensor,
        Z: torch.Tensor,
        verts: torch.Tensor,
        normals: torch.Tensor,
        knn_idx: torch.Tensor,
        prior_heights: torch.Tensor | None = None,
    ) -> DecoderDetails:
        """`forward`, returning the neighbours, pooling weights and d, c as well."""
        self._check(queries, Z, verts, normals, knn_idx)
        if prior_heights is not None:
            if not self.config.template_prior:
                raise ValueError(
                    "prior_heights moves the template prior, but this decoder has none: build "
                    "it with DecoderConfig(template_prior=True), or pass prior_heights=None."
                )
            check_shape("prior_heights", prior_heights, (verts.shape[-2],))
        knn_idx = knn_idx.to(verts.device)
        # N_k(q): the k nearest among the subsample, mapped back to template vertex indices;
        # with fade, one more, whose distance sets where the others fade out.
        k, cfg = self.config.k, self.config
        extra = cfg.fade and k < knn_idx.shape[0]
        _, sub = knn(queries, verts[..., knn_idx, :], k + 1 if extra else k)
        d, c = neighbour_features(queries, verts, normals, knn_idx[sub])
        idx = knn_idx[sub[..., :k]]  # (..., N, k)
        w_fade = neighbour_fade(d[..., :k], d[..., k]) if extra else None
        d, c = d[..., :k], c[..., :k]
        z = _gather_vertices(Z, idx)  # (..., N, k, C)
        batch = torch.broadcast_shapes(z.shape[:-1], d.shape)
        F = self.config.pos_freqs
        pe = torch.cat((positional_encoding(d, F), positional_encoding(c, F)), -1)
        x = torch.cat((z.expand(*batch, -1), pe.expand(*batch, -1)), -1)
        e = self.point_mlp(x)  # (..., N, k, H)
        logits = self.weight_logit(e)[..., 0]  # (..., N, k)
        w = _pooling_weights(logits, w_fade)  # (..., N, k): the weighted pooling of Sec. 3.3
        sdf = self.head(_pool(e, w))[..., 0]  # (..., N)
        if cfg.template_prior:
            sdf = sdf + template_prior(queries, verts, normals, cfg.prior_k, prior_heights)
        return DecoderDetails(sdf, idx, w, d, c)

    def forward(
        self,
        queries: torch.Tensor,
        Z: torch.Tensor,
        verts: torch.Tensor,
        normals: torch.Tensor,
        knn_idx: torch.Tensor,
        prior_heights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """f(q), the signed distance at every query.

        queries: (..., N, 3) metres, posed space. Z: (..., V, C) per-vertex features.
        verts, normals: (..., V, 3) the posed template (metres) and its unit normals, e.g.
        from `data_synth.body.pose_template`. knn_idx: (S,) long, the vertices that may be
        neighbours (`Template.knn_idx`), S >= config.k. Batch dimensions broadcast.
        prior_heights: optional (..., V) metres, with ``config.template_prior`` only: the
        template prior's planes move out by these heights (`template_plane_distance`).
        Returns sdf (..., N), metres, negative inside. Differentiable with respect to the
        queries (to any order: Softplus is smooth), Z, verts and normals.
        """
        return self.forward_with_details(queries, Z, verts, normals, knn_idx, prior_heights).sdf
