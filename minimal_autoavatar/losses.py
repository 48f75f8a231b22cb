"""The training objectives: the paper's IGR losses (Eq. 3) and the tutorial's heights losses.

A raw scan has holes, noise and outliers, and it is a union of per-camera patches, not a
watertight mesh: it has no inside and no outside, so no ground-truth occupancy or signed
distance can be computed from it. IGR (Gropp et al. 2020) needs only points on the surface
and their normals, plus a regulariser that makes the network a distance function everywhere
else. The paper's objective, Eq. (3) (Sec. 3.3):

    L = L_s + L_n + lambda_igr L_igr + lambda_o L_o,   lambda_igr = 1.0, lambda_o = 0.1

    L_s   = sum_{q in Q_s} |f(q)|                  the SDF vanishes on the scan surface
    L_n   = sum_{q in Q_s} ||grad f(q) - n(q)||_2  its normals agree with the scan's normals
    L_igr = E_q (||grad f(q)||_2 - 1)^2            Eikonal: |grad f| = 1, a distance function
    L_o   = E_q exp(-gamma |f(q)|), gamma = 50     no spurious zero crossings off the surface

The paper writes L_s and L_n as sums over Q_s; here every term is a mean. A sum scales with
the number of sampled points, which would tie the balance between the terms (and the
learning rate) to the sample counts of each stage (10000 points in stage 1, 1000 in stage 2);
the authors' released code averages too.

Point sets (Sec. 3.4): Q_s, points sampled on the raw scan's surface with their normals, for
L_s and L_n; near-surface points, surface points moved by Gaussian noise of 10 cm, and
points uniform in the bounding box, both for L_igr; the box points also for L_o. As in the
authors' code, the box is the fitted body's bounding box grown by 10 cm, and near-surface
points are clamped to it.

Shapes: points are (..., N, 3) in metres, SDF values (..., N) in metres; the leading
dimensions are frames of a batch.

The heights objectives (not in the paper; the shipped model is trained with them, see
benchmarks/RESULTS.md, "Departures from the paper"): the quantity the autoregression feeds
back is the signed heights along the observer rays (`observer`), so the model can be trained
on them directly against the heights measured on the raw scan (`targets.scan_heights`):

    L_hp = mean_j |h_j - h*_j|                          the prior heights (`prior_heights_loss`)
    L_hs = mean_{j, s} |f(v_j + (h*_j + s) n_j) - s|    the SDF along each ray (`heights_loss`)

over the vertices j whose scan height was found, s in HEIGHT_OFFSETS. `history_noise`
corrupts a ground-truth history as a rollout's own errors would (training noise).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from geometry3d import check_shape
from minimal_autoavatar.encoding import missing_heights

__all__ = [
    "SamplingConfig",
    "STAGE1",
    "STAGE2",
    "TUTORIAL_STAGE1",
    "TUTORIAL_STAGE2",
    "Samples",
    "sample_points",
    "sdf_and_gradient",
    "surface_loss",
    "normal_loss",
    "eikonal_loss",
    "offsurface_loss",
    "igr_losses",
    "LAMBDA_IGR",
    "LAMBDA_O",
    "GAMMA",
    "HEIGHT_OFFSETS",
    "prior_heights_loss",
    "heights_loss",
    "NOISE_SMOOTHING",
    "history_noise",
]

LAMBDA_IGR = 1.0  # Eq. (3)
LAMBDA_O = 0.1  # Eq. (3)
GAMMA = 50.0  # 1/m, the sharpness of L_o: exp(-50 |f|) is 0.61 at 1 cm, 0.007 at 10 cm


@dataclass(frozen=True)
class SamplingConfig:
    """How many points of each kind one training step samples per frame (Sec. 3.4).

    n_surface: points on the scan surface, Q_s (L_s and L_n).
    n_near: near-surface points, surface points + Gaussian noise (L_igr).
    n_box: points uniform in the bounding box (L_igr and L_o).
    near_sigma: standard deviation of the near-surface noise, metres (paper: 10 cm).
    box_margin: how far the box reaches beyond the fitted body, metres (authors' code: 10 cm).
    """

    n_surface: int
    n_near: int
    n_box: int
    near_sigma: float = 0.1
    box_margin: float = 0.1

    def __post_init__(self) -> None:
        for name in ("n_surface", "n_near", "n_box"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"SamplingConfig.{name} must be an integer >= 1, got {value!r}.")
        for name in ("near_sigma", "box_margin"):
            if not getattr(self, name) >= 0:
                raise ValueError(
                    f"SamplingConfig.{name} is a length in metres and must be >= 0, "
                    f"got {getattr(self, name)!r}."
                )


STAGE1 = SamplingConfig(10000, 10000, 2000)  # the paper's counts, stage 1 (teacher forcing)
STAGE2 = SamplingConfig(1000, 1000, 500)  # the paper's counts, stage 2 (rollout)
# Laptop-sized counterparts, in the same proportions as the paper's.
TUTORIAL_STAGE1 = SamplingConfig(2000, 2000, 400)
TUTORIAL_STAGE2 = SamplingConfig(500, 500, 250)


@dataclass
class Samples:
    """The points of one training step, (...,) = the frames of a batch.

    surface: (..., n_surface, 3) metres, on the scan surface (Q_s).
    normals: (..., n_surface, 3) unit, the scan normals n(q) there.
    near: (..., n_near, 3) metres, near the surface.
    box: (..., n_box, 3) metres, uniform in the bounding box.
    """

    surface: torch.Tensor
    normals: torch.Tensor
    near: torch.Tensor
    box: torch.Tensor


def _pick(n: int, count: int, batch: tuple[int, ...], generator, device) -> torch.Tensor:
    """(*batch, count) indices into n samples: without repetition when count <= n."""
    if count <= n:
        keys = torch.rand(*batch, n, generator=generator, device=device)
        return keys.argsort(dim=-1)[..., :count]
    return torch.randint(n, (*batch, count), generator=generator, device=device)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return torch.gather(x, -2, idx[..., None].expand(*idx.shape, x.shape[-1]))


def sample_points(
    scan_points: torch.Tensor,
    scan_normals: torch.Tensor,
    body_verts: torch.Tensor,
    config: SamplingConfig,
    generator: torch.Generator,
) -> Samples:
    """Draw the point sets of Eq. (3) for one step (Sec. 3.4).

    scan_points, scan_normals: (..., P, 3) surface samples of the raw scans and their unit
        normals (``Dataset.sequence(...).scan_points[t]``); metres.
    body_verts: (..., V, 3) the fitted body of the same frames, metres: its bounding box,
        grown by ``config.box_margin``, is where box points live.
    config: the counts and lengths (:data:`STAGE1`, :data:`STAGE2`, ...).
    generator: a ``torch.Generator``, the only randomness.

    Surface points are drawn from the P scan samples (without repetition when
    ``n_surface <= P``); near-surface points are other draws moved by N(0, near_sigma^2) per
    axis, clamped to the box; box points are uniform in the box. Returns :class:`Samples`.
    """
    check_shape("scan_points", scan_points, (-1, 3), "pass the (..., P, 3) scan samples.")
    check_shape("scan_normals", scan_normals, (-1, 3))
    check_shape("body_verts", body_verts, (-1, 3), "pass the fitted body's (..., V, 3) verts.")
    if scan_normals.shape != scan_points.shape:
        raise ValueError(
            f"scan_normals must have the shape of scan_points {tuple(scan_points.shape)}, "
            f"got {tuple(scan_normals.shape)}: one normal per scan sample."
        )
    if body_verts.shape[:-2] != scan_points.shape[:-2]:
        raise ValueError(
            f"body_verts has batch dimensions {tuple(body_verts.shape[:-2])} but scan_points "
            f"has {tuple(scan_points.shape[:-2])}: pass the body and the scan of the same frames."
        )
    if scan_points.shape[-2] == 0:
        raise ValueError("scan_points holds no points; pass the samples of a non-empty scan.")
    if not isinstance(config, SamplingConfig):
        raise TypeError(f"config must be a SamplingConfig, got {type(config).__name__}.")
    if not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator (torch.Generator().manual_seed(0)), "
            f"got {type(generator).__name__}."
        )
    batch, n_scan = tuple(scan_points.shape[:-2]), scan_points.shape[-2]
    device, dtype = scan_points.device, scan_points.dtype

    idx = _pick(n_scan, config.n_surface, batch, generator, device)
    surface, normals = _gather(scan_points, idx), _gather(scan_normals, idx)

    lo = body_verts.amin(dim=-2, keepdim=True) - config.box_margin  # (..., 1, 3)
    hi = body_verts.amax(dim=-2, keepdim=True) + config.box_margin
    lo, hi = lo.to(dtype), hi.to(dtype)

    idx = _pick(n_scan, config.n_near, batch, generator, device)
    noise = torch.randn(*batch, config.n_near, 3, generator=generator, device=device, dtype=dtype)
    near = torch.clamp(_gather(scan_points, idx) + config.near_sigma * noise, lo, hi)

    u = torch.rand(*batch, config.n_box, 3, generator=generator, device=device, dtype=dtype)
    box = lo + u * (hi - lo)
    return Samples(surface=surface, normals=normals, near=near, box=box)


def sdf_and_gradient(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    points: torch.Tensor,
    create_graph: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """f(q) and grad_q f(q) by autograd.

    sdf_fn: maps (..., N, 3) points (metres) to (..., N) SDF values (metres).
    points: (..., N, 3).
    create_graph: keep the graph of the gradient, so that a loss on it (L_n, L_igr) trains
        the network's parameters. Without it the gradient is a constant to the optimiser,
        and those terms would have no effect; use False only to evaluate.
    Returns (values (..., N) metres, grad (..., N, 3) dimensionless, metres per metre).
    """
    check_shape("points", points, (-1, 3))
    with torch.enable_grad():
        q = points.detach().requires_grad_(True)
        values = sdf_fn(q)
        if not isinstance(values, torch.Tensor) or values.shape != q.shape[:-1]:
            got = tuple(values.shape) if isinstance(values, torch.Tensor) else type(values)
            raise ValueError(
                f"sdf_fn must map points {tuple(q.shape)} to values {tuple(q.shape[:-1])}, "
                f"got {got}: return one SDF value per point, without a trailing 1."
            )
        (grad,) = torch.autograd.grad(
            values, q, grad_outputs=torch.ones_like(values), create_graph=create_graph
        )
    return values, grad


def surface_loss(values: torch.Tensor) -> torch.Tensor:
    """L_s = mean |f(q)| over the surface points; values: (..., N) metres. Scalar, metres."""
    return values.abs().mean()


def normal_loss(grad: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """L_n = mean ||grad f(q) - n(q)||_2 over the surface points.

    grad, normals: (..., N, 3); normals unit. Scalar (no unit); 0 when the SDF's normals are
    the scan's, 2 when they point the opposite way.
    """
    if grad.shape != normals.shape:
        raise ValueError(
            f"grad {tuple(grad.shape)} and normals {tuple(normals.shape)} must have the same "
            "shape: one scan normal per surface point."
        )
    return (grad - normals).norm(dim=-1).mean()


def eikonal_loss(grad: torch.Tensor) -> torch.Tensor:
    """L_igr = mean (||grad f(q)||_2 - 1)^2; grad: (..., N, 3). Scalar (no unit)."""
    return ((grad.norm(dim=-1) - 1.0) ** 2).mean()


def offsurface_loss(values: torch.Tensor, gamma: float = GAMMA) -> torch.Tensor:
    """L_o = mean exp(-gamma |f(q)|); values: (..., N) metres, gamma in 1/m. Scalar in (0, 1]:
    1 where f = 0, small where |f| >> 1 / gamma (2 cm for gamma = 50)."""
    return torch.exp(-gamma * values.abs()).mean()


def igr_losses(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    samples: Samples,
    weights: tuple[float, float, float, float] = (1.0, 1.0, LAMBDA_IGR, LAMBDA_O),
    gamma: float = GAMMA,
) -> dict[str, torch.Tensor]:
    """Eq. (3) on one step's samples.

    sdf_fn: maps (..., N, 3) points to (..., N) SDF values, metres (e.g. a decoder with its
        features bound). It is called once, on all points together.
    samples: from :func:`sample_points`.
    weights: (lambda_s, lambda_n, lambda_igr, lambda_o), the paper's (1, 1, 1.0, 0.1); an
        ablation sets one to 0 (e.g. ``(1, 1, 0, 0.1)`` drops the Eikonal term).
    gamma: the sharpness of L_o, 1/m.
    Returns a dict of scalars: ``L_s``, ``L_n``, ``L_igr``, ``L_o`` and ``total``, the
    weighted sum to backpropagate.
    """
    if not isinstance(samples, Samples):
        raise TypeError(f"samples must be a Samples (from sample_points), got {type(samples)}.")
    if len(weights) != 4:
        raise ValueError(
            f"weights must be (lambda_s, lambda_n, lambda_igr, lambda_o), got {weights!r}."
        )
    n_s, n_n = samples.surface.shape[-2], samples.near.shape[-2]
    points = torch.cat((samples.surface, samples.near, samples.box), dim=-2)
    values, grad = sdf_and_gradient(sdf_fn, points, create_graph=True)
    terms = {
        "L_s": surface_loss(values[..., :n_s]),
        "L_n": normal_loss(grad[..., :n_s, :], samples.normals),
        "L_igr": eikonal_loss(grad[..., n_s:, :]),  # near-surface and box points
        "L_o": offsurface_loss(values[..., n_s + n_n :], gamma),  # box points
    }
    terms["total"] = sum(w * t for w, t in zip(weights, terms.values(), strict=True))
    return terms


# ------------------------------------------------- the tutorial's heights objectives


HEIGHT_OFFSETS = (-0.005, 0.0, 0.005)  # metres along each observer ray, for heights_loss


def _found(target: torch.Tensor, h_min: float, h_max: float) -> torch.Tensor:
    """(V,) bool: the target heights that were found on the scan (not h_min, not h_max)."""
    return ~missing_heights(target, h_min) & (target < h_max - 1e-6)


def _one_frame_target(pred, target: torch.Tensor) -> torch.Tensor:
    check_shape("target", target, (pred.verts.shape[-2],), "Pass the (V,) heights of one frame.")
    if target.dim() != 1:
        raise ValueError(
            f"target must be the (V,) heights of one frame, got {tuple(target.shape)}."
        )
    return target.to(pred.verts)


def prior_heights_loss(pred, target: torch.Tensor, h_min: float, h_max: float) -> torch.Tensor:
    """L_hp = mean |h_j - h*_j| of the prior heights over the vertices whose target was found.

    pred: a one-frame `model.Prediction` with prior heights (``ModelConfig.predict_change``).
    target: (V,) the heights measured on the frame's raw scan (`targets.scan_heights`),
    metres; those at h_min (no crossing: holes, silhouettes) or h_max are left out.
    Returns a scalar, metres. Trains the encoder's change dH directly; the decoder is not
    evaluated, so an iteration costs the encoder alone. Not in the paper.
    """
    if pred.prior_heights is None:
        raise ValueError(
            "prior_heights_loss needs prior heights: build the model with predict_change=True, "
            'or leave "prior" out of the stage\'s losses.'
        )
    target = _one_frame_target(pred, target)
    return (pred.prior_heights - target).abs()[_found(target, h_min, h_max)].mean()


def heights_loss(
    pred, target: torch.Tensor, h_min: float, h_max: float, offsets=HEIGHT_OFFSETS
) -> torch.Tensor:
    """L_hs: along every observer ray, the SDF is the signed distance to the scan's crossing.

    pred: a one-frame `model.Prediction` (verts, normals (V, 3)). target: (V,) as in
    `prior_heights_loss`. offsets: s, metres.
    Returns mean over the found targets j and the offsets s of |f(v_j + (h*_j + s) n_j) - s|,
    a scalar in metres: zero when the observer-point search on the predicted SDF reads back
    the scan's heights, with a unit slope across them. Not in the paper: it trains the model
    on the very quantity that the autoregression feeds back, at about 3 V points, without
    the second derivatives of the Eikonal term (several times cheaper than Eq. (3)).
    """
    target = _one_frame_target(pred, target)
    valid = _found(target, h_min, h_max)
    s = torch.as_tensor(offsets, dtype=target.dtype, device=target.device)
    h = target[valid][:, None] + s  # (M, S)
    q = pred.verts[valid][:, None, :] + h[..., None] * pred.normals[valid][:, None, :]
    f = pred(q.reshape(-1, 3)).reshape(h.shape)
    return (f - s).abs().mean()


NOISE_SMOOTHING = 8  # neighbour-averaging sweeps that make `history_noise` smooth


def history_noise(
    H: torch.Tensor, faces: torch.Tensor, sigma: float, h_min: float, generator: torch.Generator
) -> torch.Tensor:
    """H plus a random walk over its frames, smooth over the body (training noise).

    H: (T, M) history heights, metres. faces: (F, 3) the template's triangles. sigma: the
    standard deviation of the noise on the last frame, metres. Each frame adds an
    independent increment of std sigma / sqrt(T) to the walk, so the derivatives are noisy
    too, not only the levels; each increment is white noise averaged NOISE_SMOOTHING times
    over the mesh neighbours (a blob a few edges wide, like a drift of the read-back
    heights, not a per-vertex speckle the encoder's UV grid would blur away) and rescaled.
    The missing heights (h_min) stay missing. Returns (T, M).
    """
    T, M = H.shape
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).to(H.device)
    src, dst = torch.cat((e[:, 0], e[:, 1])), torch.cat((e[:, 1], e[:, 0]))
    deg = torch.zeros(M, dtype=H.dtype, device=H.device).index_add_(
        0, dst, torch.ones_like(dst, dtype=H.dtype)
    )
    x = torch.randn(T, M, generator=generator).to(H)
    for _ in range(NOISE_SMOOTHING):
        x = 0.5 * x + 0.5 * torch.zeros_like(x).index_add_(1, dst, x[:, src]) / deg.clamp_min(1)
    x = x / x.std(dim=1, keepdim=True).clamp_min(1e-12) * (sigma / math.sqrt(T))
    noisy = H + x.cumsum(dim=0)
    return torch.where(missing_heights(H, h_min), H, noisy)
