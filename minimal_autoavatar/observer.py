"""Articulated observer points: the signed heights H_t (paper Sec. 3.1).

The state of the implicit surface at frame t is encoded as one scalar per template vertex:
the signed height h_j, the distance from the posed template vertex v_j along its unit
normal n_j to the zero crossing of the SDF, searched in [h_min, h_max] = [-2 cm, +8 cm].

Which crossing counts. Along an outward normal the body's own surface is crossed from
inside (SDF < 0) to outside (SDF >= 0). We take the first sign change of the SDF as h
grows from h_min, and accept it only if it is such an exit; equivalently, the ray must start
inside (sdf(v + h_min n) < 0) and the answer is its first exit. The paper takes "the minimum
signed height within the range"; the two agree whenever the ray starts inside. When it
starts outside, the vertex's own surface lies below h_min, and the first crossing ahead is an
*entry* into another part of the body (the ray of a flank vertex reaching the arm, of an
inner-thigh vertex reaching the other leg): reporting it would claim a surface several
centimetres out, so we report h_min, as for a ray that never leaves the body in range.

Search (the paper uses "the iterative secant method as in [31]", DVR). `n_samples` equally
spaced samples bracket the first sign change; `n_iters` refinement steps follow, each one
SDF call for all vertices at once, keeping a bracket [h_lo, h_hi] with sdf(h_lo) < 0 <=
sdf(h_hi); a last linear interpolation in the bracket gives the height.

* ``method="secant"``: each step evaluates the secant point of the bracket, as DVR's
  secant routine does (it keeps the bracket, i.e. regula falsi). A true SDF is nearly linear
  along a normal close to the surface, so this converges in very few steps.
* ``method="bisection"``: each step evaluates the bracket's midpoint. With
  ``n_samples=5, n_iters=2`` this is the search of the authors' released code
  (5 samples, 2 bisection steps, one linear interpolation), 7 SDF calls per vertex; on the
  wavy test shapes of tests/test_observer.py its error reaches about 0.09 mm, far below a
  scan's noise.

The defaults (6 samples, one every 2 cm, and 3 secant steps: 9 SDF calls per vertex) stay
below 0.01 mm on the same shapes, including non-distance implicit functions. Two crossings
closer together than the sample spacing can fall into one interval and be missed: parts
thinner than 2 cm along a normal are invisible to the default coarse search; raise
`n_samples` if that matters.

Heights are computed under ``torch.no_grad()`` and returned detached: the heights fed back
in the autoregression carry no gradient (no backpropagation through time), as in the
authors' code.

The ground-truth heights of stage-1 training come from the raw scan mesh instead, by ray
casting (`signed_heights_from_mesh`), with the same rule for which crossing counts; they
are computed once per dataset and cached (`targets`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch

from geometry3d import check_shape, raycast

__all__ = [
    "H_MIN",
    "H_MAX",
    "Bracket",
    "height_samples",
    "points_along_normals",
    "bracket_first_crossing",
    "secant_step",
    "signed_heights",
    "signed_heights_from_mesh",
]

H_MIN = -0.02  # metres; the paper's search range [-2 cm, +8 cm]
H_MAX = 0.08

SDF = Callable[[torch.Tensor], torch.Tensor]


class Bracket(NamedTuple):
    """An interval [h_lo, h_hi] along each normal holding one exit of the surface.

    All fields have shape (..., M). Where ``found`` is True, f_lo = sdf(h_lo) < 0 and
    f_hi = sdf(h_hi) >= 0. Where it is False there is no valid crossing in range: h_lo = h_hi
    = h_min, f_lo = -1, f_hi = 1, so that a secant step stays at h_min.
    """

    h_lo: torch.Tensor
    h_hi: torch.Tensor
    f_lo: torch.Tensor
    f_hi: torch.Tensor
    found: torch.Tensor


def _check_range(h_min: float, h_max: float) -> None:
    if not h_min < h_max:
        raise ValueError(
            f"h_min must be smaller than h_max, got h_min={h_min}, h_max={h_max} (metres). "
            f"The paper uses h_min={H_MIN}, h_max={H_MAX}."
        )


def _check_verts_normals(verts: torch.Tensor, normals: torch.Tensor) -> None:
    check_shape("verts", verts, (-1, 3), "Pass observer points as (..., M, 3) metres.")
    check_shape("normals", normals, (-1, 3), "Pass unit vertex normals as (..., M, 3).")
    if verts.shape != normals.shape:
        raise ValueError(
            f"verts and normals must have the same shape, got {tuple(verts.shape)} and "
            f"{tuple(normals.shape)}: one unit normal per observer point."
        )


def height_samples(
    n_samples: int, h_min: float = H_MIN, h_max: float = H_MAX, dtype=torch.float32, device=None
) -> torch.Tensor:
    """The coarse search heights: (S,) equally spaced in [h_min, h_max], metres."""
    _check_range(h_min, h_max)
    if n_samples < 2:
        raise ValueError(f"n_samples must be at least 2 to bracket a crossing, got {n_samples}.")
    return torch.linspace(h_min, h_max, n_samples, dtype=dtype, device=device)


def points_along_normals(
    verts: torch.Tensor, normals: torch.Tensor, hs: torch.Tensor
) -> torch.Tensor:
    """Points v + h n for every observer point and height.

    verts, normals: (..., M, 3), metres and unit vectors. hs: (S,) or (..., M, S), metres.
    Returns (..., M, S, 3), metres.
    """
    _check_verts_normals(verts, normals)
    return verts[..., None, :] + hs[..., None] * normals[..., None, :]


def bracket_first_crossing(values: torch.Tensor, hs: torch.Tensor) -> Bracket:
    """Bracket the first sign change of sampled SDF values, if it is an exit.

    values: (..., M, S), the SDF at v + hs[s] n (negative inside). hs: (S,) increasing
    heights, metres. A crossing is found where values[..., 0] < 0 and some later sample is
    >= 0; the bracket is the pair of samples around the first such one (see the module
    docstring for why a ray starting outside reports none). Returns a `Bracket`.
    """
    check_shape("hs", hs, (-1,))
    check_shape("values", values, (-1, hs.shape[0]), "The last axis must match hs.")
    outside = values >= 0
    # argmax returns the first True; on an all-False row it returns 0, caught by `found`.
    first = outside.to(torch.uint8).argmax(dim=-1)
    found = (~outside[..., 0]) & outside.any(dim=-1)
    lo = (first - 1).clamp(min=0)
    h_lo = torch.where(found, hs[lo], hs[0])
    h_hi = torch.where(found, hs[first], hs[0])
    f_lo = torch.where(found, values.gather(-1, lo[..., None])[..., 0], -1.0)
    f_hi = torch.where(found, values.gather(-1, first[..., None])[..., 0], 1.0)
    return Bracket(h_lo, h_hi, f_lo, f_hi, found)


def secant_step(
    h0: torch.Tensor, f0: torch.Tensor, h1: torch.Tensor, f1: torch.Tensor
) -> torch.Tensor:
    """Zero of the line through (h0, f0) and (h1, f1): h0 - f0 (h1 - h0) / (f1 - f0).

    All inputs broadcastable, heights in metres. Needs f0 != f1; inside a `Bracket`
    f_lo < 0 <= f_hi, so the result lies in [h_lo, h_hi].
    """
    return h0 - f0 * (h1 - h0) / (f1 - f0)


def _evaluate(sdf: SDF, points: torch.Tensor, max_points: int) -> torch.Tensor:
    """sdf on points (..., N, 3) -> (..., N), in chunks of about max_points points."""
    batch = points.shape[:-2]
    n = points.shape[-2]
    per_row = max(1, max_points // max(1, int(np.prod(batch, dtype=np.int64))))
    out = []
    for start in range(0, n, per_row):
        chunk = points[..., start : start + per_row, :]
        f = sdf(chunk)
        if not isinstance(f, torch.Tensor) or f.shape != chunk.shape[:-1]:
            got = tuple(f.shape) if isinstance(f, torch.Tensor) else type(f).__name__
            raise ValueError(
                f"sdf must map points {tuple(chunk.shape)} to values {tuple(chunk.shape[:-1])}, "
                f"got {got}. If it returns (..., N, 1), wrap it: lambda x: net(x).squeeze(-1)."
            )
        out.append(f.to(points.dtype))
    f = torch.cat(out, dim=-1)
    if not bool(torch.isfinite(f).all()):
        raise ValueError("sdf returned NaN or infinite values; check the network or its inputs.")
    return f


def signed_heights(
    sdf: SDF,
    verts: torch.Tensor,
    normals: torch.Tensor,
    h_min: float = H_MIN,
    h_max: float = H_MAX,
    n_samples: int = 6,
    n_iters: int = 3,
    method: str = "secant",
    max_points: int = 2**18,
) -> torch.Tensor:
    """Signed heights of observer points against an implicit surface (Sec. 3.1).

    sdf: callable mapping points (..., N, 3), metres, to values (..., N), negative inside,
        where ``...`` are the batch dimensions of ``verts``. For one shape, any function of
        the last axis works (points (N, 3) -> (N,)); for a batch of frames it receives each
        frame's points in its own batch entry, so a per-frame decoder can answer.
    verts: (..., M, 3) observer points (posed template vertices), metres.
    normals: (..., M, 3) unit vertex normals, pointing out of the body.
    h_min, h_max: search range along the normal, metres.
    n_samples: coarse samples in [h_min, h_max] (spacing (h_max - h_min) / (n_samples - 1)).
    n_iters: refinement steps after the coarse search; each is one SDF call on M points.
    method: "secant" (DVR's bracketed secant, default) or "bisection" (the released code's
        choice with n_samples=5, n_iters=2).
    max_points: the SDF is called on at most about this many points at once.

    Returns heights (..., M), metres, detached: the first exit of the surface along each
    normal in [h_min, h_max], or h_min where there is none. The SDF is called
    M * (n_samples + n_iters) times per batch entry.
    """
    _check_verts_normals(verts, normals)
    _check_range(h_min, h_max)
    if method not in ("secant", "bisection"):
        raise ValueError(f'method must be "secant" or "bisection", got {method!r}.')
    if n_iters < 0:
        raise ValueError(f"n_iters must be >= 0, got {n_iters}.")
    if not callable(sdf):
        raise TypeError(f"sdf must be a callable points -> values, got {type(sdf).__name__}.")
    with torch.no_grad():
        hs = height_samples(n_samples, h_min, h_max, dtype=verts.dtype, device=verts.device)
        pts = points_along_normals(verts, normals, hs)  # (..., M, S, 3)
        shape = pts.shape
        values = _evaluate(sdf, pts.reshape(*shape[:-3], -1, 3), max_points).reshape(shape[:-1])
        b = bracket_first_crossing(values, hs)
        h_lo, h_hi, f_lo, f_hi = b.h_lo, b.h_hi, b.f_lo, b.f_hi
        for _ in range(n_iters):
            if method == "secant":
                h = secant_step(h_lo, f_lo, h_hi, f_hi)
            else:
                h = 0.5 * (h_lo + h_hi)
            f = _evaluate(sdf, verts + h[..., None] * normals, max_points)
            inside = f < 0
            # Keep the bracket: the new point replaces the end with the same sign.
            h_lo, f_lo = torch.where(inside, h, h_lo), torch.where(inside, f, f_lo)
            h_hi, f_hi = torch.where(inside, h_hi, h), torch.where(inside, f_hi, f)
        h = secant_step(h_lo, f_lo, h_hi, f_hi)
        return torch.where(b.found, h, torch.full_like(h, h_min))


def _as_numpy(name: str, x, last: int) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if a.ndim < 2 or a.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {a.shape}.")
    return a


def _mean_exit_of_sheets(
    num_rays: int,
    ray: np.ndarray,
    t: np.ndarray,
    leaves: np.ndarray,
    h_min: float,
    h_max: float,
    window: float,
) -> np.ndarray:
    """Heights (num_rays,) from every hit of every ray: ray (K,) ray index, t (K,) distance
    from the ray's origin v + h_min n, leaves (K,) n . face normal (> 0: an exit).

    A ray whose first hit is an exit within h_max - h_min gets h_min + the mean distance of
    its exits in [t_first, t_first + window] that come before its first entry; every other
    ray gets h_min. The result is clipped to h_max.
    """
    order = np.lexsort((t, ray))  # by ray, then along the ray; a stable, deterministic order
    ray, t, leaves = ray[order], t[order], leaves[order]
    first = np.ones(len(ray), dtype=bool)
    first[1:] = ray[1:] != ray[:-1]
    t_first = np.full(num_rays, np.nan)  # NaN: no valid first exit
    valid = first & (leaves > 0) & (t <= h_max - h_min)
    t_first[ray[valid]] = t[valid]
    near = t <= t_first[ray] + window  # False for the rays with NaN
    entry = near & (leaves < 0)
    t_entry = np.full(num_rays, np.inf)
    np.minimum.at(t_entry, ray[entry], t[entry])
    counted = near & (leaves > 0) & (t < t_entry[ray])
    total = np.bincount(ray[counted], weights=t[counted], minlength=num_rays)
    count = np.bincount(ray[counted], minlength=num_rays)
    heights = np.full(num_rays, h_min)
    found = count > 0
    heights[found] = np.minimum(h_min + total[found] / count[found], h_max)
    return heights


def signed_heights_from_mesh(
    mesh_verts,
    mesh_faces,
    verts,
    normals,
    h_min: float = H_MIN,
    h_max: float = H_MAX,
    window: float = 0.01,
) -> torch.Tensor:
    """Ground-truth signed heights measured on a raw scan mesh by ray casting.

    mesh_verts: (P, 3) scan vertices, metres. mesh_faces: (F, 3) integer indices, wound
        counter-clockwise seen from outside (face normals point out of the body, the
        convention of `geometry3d.vertex_normals`). numpy arrays or torch tensors.
    verts: (..., M, 3) observer points, metres. normals: (..., M, 3) unit normals, outwards.
    h_min, h_max: search range, metres.
    window: metres, how far beyond the first exit the exits of overlapping sheets are
        averaged; 0 keeps the first exit alone.

    One ray per observer point starts at v + h_min n and runs along +n
    (`geometry3d.raycast.all_hits`: trimesh's ray casting, with embree when embreex is
    installed), and every triangle it crosses up to h_max - h_min + window along it is
    recorded.
    Which crossing counts is the rule of `signed_heights`: the ray's first hit must lie within
    h_max - h_min and leave the scan there (n . face normal > 0); otherwise, or with no hit,
    the height is h_min. A ray that passes through a hole of the scan finds no crossing and
    gets h_min too, so holes show up as h_min "dents" in H.

    Overlapping sheets. A raw scan is the union of several cameras' depth maps: near most
    surface points two or three sheets overlap, each displaced by its own depth noise and
    cutting its own chords through the surface, so a ray leaves the surface once per sheet,
    a few millimetres apart. The first of these exits is their minimum, which lies inside
    the surface on average (by about 0.56 sigma for two sheets, 0.85 sigma for three, sigma
    the noise along the ray, up to about 2 mm at 2.5 m). The height is therefore the mean of
    the exits at distances [t_first, t_first + window] along the ray, t_first the first
    exit, stopping at the first entry: an entry means the ray goes into another part of the
    body, and the exits behind it are that part's. The default window, 1 cm, spans several
    noise sigmas and keeps out the exits of surfaces farther away whose entry the ray missed
    (another part of the body seen through a hole, a flying pixel's triangle). The mean
    removes the bias of taking the innermost sheet, not that of the sheets' own chords,
    which lie inside a convex surface. On a closed mesh exits and entries alternate, so the
    height is the first exit, as with `signed_heights`. Heights are clipped to h_max;
    distances along the ray are computed in float64 from the hit triangles' planes (embree
    works in float32). Same inputs give the same heights.

    Returns heights (..., M), a torch tensor with the dtype and device of ``verts`` when it is
    one, float32 on the CPU otherwise.
    """
    _check_range(h_min, h_max)
    if not (np.isfinite(window) and window >= 0):
        raise ValueError(f"window must be a finite distance >= 0 metres, got {window!r}.")
    mv = _as_numpy("mesh_verts", mesh_verts, 3).astype(np.float64)
    mf = _as_numpy("mesh_faces", mesh_faces, 3)
    if mv.ndim != 2 or mf.ndim != 2:
        raise ValueError(
            f"mesh_verts and mesh_faces must be (P, 3) and (F, 3), got {mv.shape} and "
            f"{mf.shape}: pass one scan at a time."
        )
    if not np.issubdtype(mf.dtype, np.integer) or (
        mf.size and (mf.min() < 0 or mf.max() >= len(mv))
    ):
        raise ValueError(f"mesh_faces must hold integer indices in [0, {len(mv)}).")
    v = _as_numpy("verts", verts, 3).astype(np.float64)
    n = _as_numpy("normals", normals, 3).astype(np.float64)
    if v.shape != n.shape:
        raise ValueError(
            f"verts and normals must have the same shape, got {v.shape} and {n.shape}."
        )
    batch = v.shape[:-1]
    v, n = v.reshape(-1, 3), n.reshape(-1, 3)
    origins = v + h_min * n
    # Only crossings up to this far along a ray can count (see _mean_exit_of_sheets).
    reach = (h_max - h_min) + window
    face_normals = raycast.face_normals(mv, mf)
    tri, ray = raycast.all_hits(mv, mf, origins, n, max_distance=reach, normals=face_normals)
    fn = face_normals[tri]
    leaves = np.einsum("ij,ij->i", n[ray], fn)
    sharp = leaves != 0  # a ray in its triangle's plane crosses nothing
    tri, ray, fn, leaves = tri[sharp], ray[sharp], fn[sharp], leaves[sharp]
    # Distance along the ray to the hit triangle's plane, in float64.
    t = np.einsum("ij,ij->i", mv[mf[tri, 0]] - origins[ray], fn) / leaves
    heights = _mean_exit_of_sheets(len(v), ray, t, leaves, h_min, h_max, window)
    out = torch.from_numpy(heights.reshape(batch))
    if isinstance(verts, torch.Tensor):
        return out.to(dtype=verts.dtype, device=verts.device)
    return out.float()
