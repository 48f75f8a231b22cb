"""Checks for notebook 02, dynamic feature encoding."""

from __future__ import annotations

import torch

from data_synth.skeleton import PARENTS
from geometry3d import quat_from_axis_angle
from minimal_autoavatar.encoding import joint_association_matrix, pose_derivatives
from minimal_autoavatar.uv import barycentric

from ._harness import Case, ExerciseFailed, run_cases

__all__ = ["check_pose_derivative", "check_joint_association_matrix", "check_splat_face"]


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


def _random_tree(n: int, seed: int) -> list[int]:
    """The parents of a random tree of n joints whose labels are shuffled, so that the root
    is not joint 0 and a parent may come after its child."""
    g = torch.Generator().manual_seed(seed)
    order = torch.randperm(n, generator=g).tolist()  # order[k]: the label of the k-th joint
    parents = [-1] * n
    for k in range(1, n):
        parents[order[k]] = order[int(torch.randint(k, (1,), generator=g))]
    return parents


def check_joint_association_matrix(func) -> None:
    """Exercise 2.2: the J x J association matrix W of Eq. (2) from the parents of the
    kinematic tree, W[n, m] = 1 where joint n is in the 1-ring of joint m, float32."""
    exercise = "Exercise 2.2 (joint_association_matrix)"
    hint = (
        "start from torch.eye(J) (every joint is in its own 1-ring, float32), then for each "
        "joint j with a parent p = parents[j] != -1 set W[j, p] and W[p, j] to 1: a child is "
        "in its parent's 1-ring and the parent in its child's. The root's -1 is not a joint."
    )
    cases = [
        Case("the real skeleton, 24 joints (PARENTS)", (list(PARENTS),)),
        Case("a chain of 5 joints, 0 - 1 - 2 - 3 - 4", ([-1, 0, 1, 2, 3],)),
        Case("a star: joint 0 with 4 children", ([-1, 0, 0, 0, 0],)),
        Case("a root that is not joint 0 (joint 1), and joint 0 a child of joint 3",
             ([3, -1, 1, 1, 0, 4],)),
        Case("a single joint", ([-1],)),
        Case("two joints, the root last", ([1, -1],)),
        Case("a random tree of 12 joints, shuffled labels", (_random_tree(12, seed=7),)),
    ]  # fmt: skip
    # the harness compares values only; notebook 02 multiplies W with the float32 skinning
    # weights (template.weights @ W.T), so the type is checked first
    got = None
    try:
        got = func(*cases[0].args)
    except NotImplementedError:
        raise
    except Exception:  # run_cases reports it, with its case
        pass
    if got is not None and not (isinstance(got, torch.Tensor) and got.dtype == torch.float32):
        kind = f"a {got.dtype} tensor" if isinstance(got, torch.Tensor) else type(got).__name__
        raise ExerciseFailed(
            f"{exercise}: wrong answer on the case '{cases[0].name}': expected a float32 "
            f"tensor (the dtype of the skinning weights W multiplies), got {kind}.\n"
            f"  hint: {hint}"
        )
    run_cases(exercise, func, joint_association_matrix, cases, atol=0.0, rtol=0.0, hint=hint)


check_joint_association_matrix.reference = joint_association_matrix  # `yours_or_reference`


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
