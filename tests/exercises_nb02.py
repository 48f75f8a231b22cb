"""Reference solutions and plausible mistakes for the checks of notebook 02 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import math

import torch

from data_synth.skeleton import PARENTS
from geometry3d import quat_conjugate, quat_mul, quat_normalize
from minimal_autoavatar.encoding import joint_association_matrix, pose_derivatives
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


def _w_from_edges(parents, pairs, dtype=torch.float32, diagonal=True):
    J = len(parents)
    W = torch.eye(J, dtype=dtype) if diagonal else torch.zeros(J, J, dtype=dtype)
    for n, m in pairs:
        W[n, m] = 1
    return W


def _bones(parents):  # (child, parent) of every bone
    return [(j, p) for j, p in enumerate(parents) if p >= 0]


def _w_parent_only(parents):  # W[j, p] only: not symmetric, a parent misses its children
    return _w_from_edges(parents, _bones(parents))


def _w_children_only(parents):  # W[p, j] only: the parents indexed the other way
    return _w_from_edges(parents, [(p, j) for j, p in _bones(parents)])


def _w_no_diagonal(parents):  # the adjacency of the tree, a joint not in its own 1-ring
    bones = _bones(parents)
    return _w_from_edges(parents, bones + [(p, j) for j, p in bones], diagonal=False)


def _w_two_ring(parents):  # grandparents and grandchildren too
    bones = _bones(parents)
    up = [(j, parents[p]) for j, p in bones if parents[p] >= 0]
    pairs = bones + up
    return _w_from_edges(parents, pairs + [(m, n) for n, m in pairs])


def _w_root_wraps(parents):  # -1 taken as an index: the root joined to the last joint
    return _w_from_edges(parents, [(j, p) for j, p in enumerate(parents)] +
                         [(p, j) for j, p in enumerate(parents)])  # fmt: skip


def _w_root_is_joint_0(parents):  # loops from joint 1, as if joint 0 were always the root
    pairs = [(j, parents[j]) for j in range(1, len(parents))]
    return _w_from_edges(parents, pairs + [(m, n) for n, m in pairs])


def _w_real_skeleton(parents):  # ignores its argument: the notebook's PARENTS
    return joint_association_matrix(PARENTS)


def _w_float64(parents):  # right values, but float64 (torch.eye(J, dtype=torch.float64))
    return joint_association_matrix(parents).double()


def _w_int(parents):  # right values, but integers
    return joint_association_matrix(parents).long()


def _w_bool(parents):  # right values, but a mask
    return joint_association_matrix(parents).bool()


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
    "check_joint_association_matrix": (
        joint_association_matrix,
        [_w_parent_only, _w_children_only, _w_no_diagonal, _w_two_ring, _w_root_wraps,
         _w_root_is_joint_0, _w_real_skeleton, _w_float64, _w_int, _w_bool],
    ),
    "check_splat_face": (
        _splat_reference,
        [_splat_rolled, _splat_unnormalised, _splat_clamped, _splat_extrapolated,
         _splat_strict, _splat_abs_area],
    ),
}  # fmt: skip
