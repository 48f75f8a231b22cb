"""Reference solutions and plausible mistakes for the checks of notebook 02 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import math

import torch

from geometry3d import quat_conjugate, quat_mul, quat_normalize
from minimal_autoavatar.encoding import G_ALPHA, G_BETA, g_transform, pose_derivatives
from minimal_autoavatar.uv import barycentric


def _dp_swapped(q):  # p_{k-1}^-1 p_k: the inverse applied on the other side
    return quat_normalize(quat_mul(quat_conjugate(q[..., :-1, :, :]), q[..., 1:, :, :]))


def _dp_no_conjugate(q):  # p_k p_{k-1}: forgets the inverse
    return quat_normalize(quat_mul(q[..., 1:, :, :], q[..., :-1, :, :]))


def _dp_backwards(q):  # p_{k-1} p_k^-1: frames off by one the other way (the inverse)
    return quat_normalize(quat_mul(q[..., :-1, :, :], quat_conjugate(q[..., 1:, :, :])))


def _dp_unnormalised(q):  # right product, but w < 0 is left as it comes
    return quat_mul(q[..., 1:, :, :], quat_conjugate(q[..., :-1, :, :]))


def _dp_wrong_axis(q):  # differences along the joints (dim -2) instead of the frames
    return quat_normalize(quat_mul(q[..., 1:, :], quat_conjugate(q[..., :-1, :])))


def _g_reference(x, alpha=G_ALPHA, beta=G_BETA):
    return g_transform(x, alpha, beta)


def _g_no_plus_one(x, alpha=G_ALPHA, beta=G_BETA):  # ln(alpha |x|): -inf at 0
    return torch.sign(x) * torch.log(alpha * x.abs()) * beta


def _g_log10(x, alpha=G_ALPHA, beta=G_BETA):
    return torch.sign(x) * torch.log10(alpha * x.abs() + 1) * beta


def _g_no_sign(x, alpha=G_ALPHA, beta=G_BETA):  # loses the direction of the change
    return torch.log1p(alpha * x.abs()) * beta


def _g_alpha_outside(x, alpha=G_ALPHA, beta=G_BETA):  # ln(|x| + 1) alpha beta
    return torch.sign(x) * torch.log1p(x.abs()) * alpha * beta


def _g_fixed_constants(x, alpha=G_ALPHA, beta=G_BETA):  # ignores the arguments
    return torch.sign(x) * torch.log1p(1000.0 * x.abs()) * 0.25


def _splat_reference(uv_tri, feats, points):
    b = barycentric(uv_tri, points)
    return torch.where((b >= -1e-9).all(-1, keepdim=True), b @ feats, torch.zeros(()).to(feats))


def _splat_rolled(uv_tri, feats, points):  # coordinates paired with the wrong vertices
    b = barycentric(uv_tri, points).roll(1, -1)
    return torch.where((b >= -1e-9).all(-1, keepdim=True), b @ feats, torch.zeros(()).to(feats))


def _splat_unnormalised(uv_tri, feats, points):  # sub-areas not divided by the face's
    a, b_, c = uv_tri

    def cross(o, p, q):
        return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (
            q[..., 0] - o[..., 0]
        )

    area = cross(a, b_, c)
    w = torch.stack((cross(points, b_, c), cross(a, points, c), cross(a, b_, points)), -1)
    inside = (w / area >= -1e-9).all(-1, keepdim=True)
    return torch.where(inside, 0.5 * w.abs() @ feats, torch.zeros(()).to(feats))


def _splat_clamped(uv_tri, feats, points):  # no inside test: clamped and renormalised
    b = barycentric(uv_tri, points).clamp(0, 1)
    return (b / b.sum(-1, keepdim=True)) @ feats


def _splat_extrapolated(uv_tri, feats, points):  # no inside test: the plane goes on
    return barycentric(uv_tri, points) @ feats


def _splat_strict(uv_tri, feats, points):  # strict inequality: edges and corners dropped
    b = barycentric(uv_tri, points)
    return torch.where((b > 0).all(-1, keepdim=True), b @ feats, torch.zeros(()).to(feats))


def _splat_abs_area(uv_tri, feats, points):  # unsigned face area: clockwise faces flip sign
    b = barycentric(uv_tri, points)
    a, b_, c = uv_tri
    e1, e2 = b_ - a, c - a
    s = math.copysign(1.0, float(e1[0] * e2[1] - e1[1] * e2[0]))
    b = b * s
    return torch.where((b >= -1e-9).all(-1, keepdim=True), b @ feats, torch.zeros(()).to(feats))


CASES = {
    "check_pose_derivative": (
        pose_derivatives,
        [_dp_swapped, _dp_no_conjugate, _dp_backwards, _dp_unnormalised, _dp_wrong_axis],
    ),
    "check_g_transform": (
        _g_reference,
        [_g_no_plus_one, _g_log10, _g_no_sign, _g_alpha_outside, _g_fixed_constants],
    ),
    "check_splat_face": (
        _splat_reference,
        [_splat_rolled, _splat_unnormalised, _splat_clamped, _splat_extrapolated,
         _splat_strict, _splat_abs_area],
    ),
}  # fmt: skip
