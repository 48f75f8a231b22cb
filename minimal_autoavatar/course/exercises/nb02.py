"""Checks for notebook 02, dynamic feature encoding."""

from __future__ import annotations

import torch

from geometry3d import quat_from_axis_angle
from minimal_autoavatar.encoding import G_ALPHA, G_BETA, g_transform, pose_derivatives
from minimal_autoavatar.uv import barycentric

from ._harness import Case, run_cases

__all__ = ["check_pose_derivative", "check_g_transform", "check_splat_face"]


def _rotations(*shape: int, seed: int, scale: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_from_axis_angle(scale * torch.randn(*shape, 3, generator=g, dtype=torch.float64))


def _half_turn_sign(q: torch.Tensor) -> torch.Tensor:
    """q and -q are one rotation; w >= 0 picks one, except for half turns (w = 0), where
    either is right: there the larger vector component is made positive on both sides."""
    if not isinstance(q, torch.Tensor) or q.shape[-1:] != (4,):
        return q
    v = q[..., 1:]
    lead = torch.gather(v, -1, v.abs().argmax(-1, keepdim=True))
    flip = (q[..., :1].abs() < 1e-9) & (lead < 0)
    return torch.where(flip, -q, q)


def check_pose_derivative(func) -> None:
    """Exercise 2.1: Eq. (1), dp_k = p_k p_{k-1}^-1 for every joint, from quaternions
    (..., T+1, J, 4) to (..., T, J, 4), w >= 0."""
    ident = torch.zeros(4, 24, 4, dtype=torch.float64)
    ident[..., 0] = 1.0
    still = _rotations(1, 24, seed=1).expand(4, 24, 4).clone()
    half = ident[:2].clone()
    half[1, :, :] = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)  # 180 deg about x
    flipped = _rotations(3, 5, seed=2)
    flipped[1] = -flipped[1]  # the same rotations written with w < 0
    cases = [
        Case("identity rotations at every frame (no motion)", (ident,)),
        Case("a joint held still in a random pose", (still,)),
        Case("a half turn about x between two frames (w = 0)", (half,)),
        Case("an input written with w < 0 (q and -q are the same rotation)", (flipped,)),
        Case("random rotations, T + 1 = 4 frames, 24 joints", (_rotations(4, 24, seed=3),)),
        Case("a batch of 2 histories of small motions", (_rotations(2, 4, 24, seed=4, scale=0.1),)),
    ]  # fmt: skip
    run_cases(
        "Exercise 2.1 (pose_derivative)",
        lambda q: _half_turn_sign(func(q)),
        lambda q: _half_turn_sign(pose_derivatives(q)),
        cases,
        atol=1e-9,
        hint="dp_k = quat_mul(p_k, quat_conjugate(p_{k-1})) for k = 1 .. T along dim -3 (the "
        "product is 'first p_{k-1}^-1, then p_k'), then quat_normalize for w >= 0.",
    )


def check_g_transform(func) -> None:
    """Exercise 2.2: g(x) = sign(x) ln(alpha |x| + 1) beta, elementwise (Sec. 3.2)."""
    mm = torch.tensor([-5e-3, -1e-3, -1e-4, 1e-4, 1e-3, 5e-3], dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    cases = [
        Case("x = 0 (no height change)", (torch.zeros(3, dtype=torch.float64),)),
        Case("millimetre changes, both signs", (mm,)),
        Case("tiny changes, 1 micrometre", (torch.tensor([1e-6, -1e-6], dtype=torch.float64),)),
        Case("centimetre changes of a (T-1, M) = (2, 50) map",
             (0.02 * torch.randn(2, 50, generator=g, dtype=torch.float64),)),
        Case("all negative", (-torch.rand(7, generator=g, dtype=torch.float64) * 0.03,)),
        Case("other constants alpha = 10, beta = 2", (mm,), dict(alpha=10.0, beta=2.0)),
    ]  # fmt: skip
    run_cases(
        "Exercise 2.2 (g_transform)",
        func,
        lambda x, alpha=G_ALPHA, beta=G_BETA: g_transform(x, alpha, beta),
        cases,
        atol=1e-12,
        rtol=1e-9,
        hint="g is odd: take ln(alpha |x| + 1) (torch.log1p(alpha * x.abs()), natural "
        "log) times beta, then give it the sign of x.",
    )


def _splat_face(uv_tri: torch.Tensor, feats: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    b = barycentric(uv_tri, points)  # (P, 3)
    inside = (b >= -1e-9).all(-1, keepdim=True)
    return torch.where(inside, b @ feats, torch.zeros(()).to(feats))


def check_splat_face(func) -> None:
    """Exercise 2.3: barycentric interpolation of a face's 3 vertex features at texel
    centres, ``splat_face(uv_tri (3, 2), feats (3, C), points (P, 2)) -> (P, C)``, 0 outside."""
    tri = torch.tensor([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75]], dtype=torch.float64)
    g = torch.Generator().manual_seed(6)
    feats = torch.randn(3, 4, generator=g, dtype=torch.float64)
    corners_edges = torch.tensor(
        [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.5, 0.25], [0.5, 0.5], [0.25, 0.5]],
        dtype=torch.float64,
    )
    w = torch.rand(20, 3, generator=g, dtype=torch.float64)
    w = w / w.sum(1, keepdim=True)
    rnd_tri = torch.rand(3, 2, generator=g, dtype=torch.float64)
    outside = torch.tensor([[0.1, 0.1], [0.8, 0.8], [0.5, 0.1], [0.6, 0.6]], dtype=torch.float64)
    cases = [
        Case("texel centres at the three corners and on the three edges",
             (tri, feats, corners_edges)),
        Case("points inside a right triangle", (tri, feats, w @ tri)),
        Case("a clockwise triangle (same points)", (tri.flip(0), feats.flip(0), w @ tri)),
        Case("points inside a random triangle, one channel",
             (rnd_tri, feats[:, :1], w @ rnd_tri)),
        Case("texel centres outside the triangle get 0", (tri, feats, outside)),
        Case("a sliver triangle", (torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.5, 0.01]]).double(),
                                   feats, torch.tensor([[0.5, 0.005], [0.2, 0.002]]).double())),
    ]  # fmt: skip
    run_cases(
        "Exercise 2.3 (splat_face)",
        func,
        _splat_face,
        cases,
        atol=1e-9,
        hint="b_0 is the signed area of (p, c1, c2) over that of (c0, c1, c2), and so on "
        "around the triangle; the value is sum_k b_k feats[k] where all b_k >= -1e-9, else 0.",
    )
