"""Pose and height features of the dynamic feature encoder (paper Sec. 3.2)."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from data_synth.skeleton import JOINT_INDEX, NUM_JOINTS, PARENTS
from geometry3d import (
    quat_conjugate,
    quat_identity,
    quat_mul,
    quat_normalize,
    quat_rotate,
)
from minimal_autoavatar.encoding import (
    G_BETA,
    HEIGHT_SCALE,
    g_transform,
    height_channels,
    height_derivatives,
    height_features,
    joint_association_matrix,
    localize_pose,
    pose_channels,
    pose_derivatives,
    pose_features,
    root_velocity,
    skin_acceleration_features,
    vertex_input_channels,
    vertex_inputs,
)

J = NUM_JOINTS


def random_quats(*shape: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_normalize(torch.randn(*shape, 4, generator=g, dtype=torch.float64))


def to_scipy(q: torch.Tensor) -> Rotation:
    return Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]].numpy())  # scipy is (x, y, z, w)


def same_rotation(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-9) -> bool:
    return torch.allclose(quat_normalize(a), quat_normalize(b), atol=atol)


def random_weights(V: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(V, J, generator=g, dtype=torch.float64) ** 8  # a few dominant joints
    return w / w.sum(-1, keepdim=True)


def test_pose_derivatives_match_scipy_and_compose_back():
    quats = random_quats(2, 4, J)  # (B, T+1, J, 4), T = 3
    dp = pose_derivatives(quats)
    assert dp.shape == (2, 3, J, 4) and torch.all(dp[..., 0] >= 0)
    for k in range(1, 4):
        want = to_scipy(quats[:, k]) * to_scipy(quats[:, k - 1]).inv()
        got = to_scipy(dp[:, k - 1])
        assert (want.inv() * got).magnitude().max() < 1e-9
        assert same_rotation(quat_mul(dp[:, k - 1], quats[:, k - 1]), quats[:, k])


def test_static_pose_has_identity_derivatives():
    still = random_quats(J, seed=1).expand(4, J, 4)
    ident = quat_identity(3, J, dtype=torch.float64)
    assert torch.allclose(pose_derivatives(still), ident, atol=1e-12)
    assert torch.equal(pose_derivatives(quat_identity(4, J)), quat_identity(3, J))


def test_root_velocity():
    t = torch.tensor([[0.0, 0.9, 0.0], [0.01, 0.9, 0.0], [0.03, 0.92, 0.0]])
    v = root_velocity(t)
    assert torch.allclose(v, torch.tensor([[0.01, 0.0, 0.0], [0.02, 0.02, 0.0]]))


def test_joint_association_matrix():
    W = joint_association_matrix(PARENTS)
    assert W.shape == (J, J) and torch.equal(W, W.T) and torch.all(W.diag() == 1)
    rings = W.sum(0)
    assert rings[JOINT_INDEX["pelvis"]] == 4  # itself + hips + spine1
    assert rings[JOINT_INDEX["left_hand"]] == 2  # itself + wrist
    assert rings[JOINT_INDEX["spine3"]] == 5  # itself + spine2 + neck + collars
    assert rings[JOINT_INDEX["left_knee"]] == 3  # itself + hip + ankle
    # Each bone links two joints both ways: J - 1 bones, J diagonal entries.
    assert W.sum() == J + 2 * (J - 1)


def test_localization_cuts_long_range_joints():
    W = joint_association_matrix(PARENTS)
    weights = torch.zeros(2, J)
    weights[0, JOINT_INDEX["left_hand"]] = 1.0
    weights[1, JOINT_INDEX["left_elbow"]] = 0.5
    weights[1, JOINT_INDEX["left_shoulder"]] = 0.5
    p = random_quats(J, seed=2).float()
    L = localize_pose(p, weights, W)
    assert L.shape == (2, J, 4)
    hand = L[0].abs().sum(-1)
    assert hand[JOINT_INDEX["right_knee"]] == 0
    assert torch.equal(hand > 0, W[:, JOINT_INDEX["left_hand"]] > 0)
    assert torch.equal(L[0, JOINT_INDEX["left_wrist"]], p[JOINT_INDEX["left_wrist"]])
    # Elbow and shoulder are each other's neighbours: both count fully, their other
    # neighbours (wrist, collar) by half.
    coef = (L[1] / p)[:, 0]
    for name, want in [("left_elbow", 1.0), ("left_shoulder", 1.0), ("left_wrist", 0.5)]:
        assert coef[JOINT_INDEX[name]].item() == pytest.approx(want)
    assert coef[JOINT_INDEX["left_collar"]].item() == pytest.approx(0.5)
    assert coef[JOINT_INDEX["right_hip"]] == 0


def test_localization_formula_and_batch():
    W = joint_association_matrix(PARENTS).double()
    weights = random_weights(5)
    feats = random_quats(3, J, seed=3)  # (B, J, 4)
    L = localize_pose(feats, weights, W)
    assert L.shape == (3, 5, J, 4)
    for j in range(5):
        a = W @ weights[j]  # Eq. (2): (W . w_j)
        assert torch.allclose(L[:, j], a[:, None] * feats)


def test_g_transform():
    x = torch.linspace(-0.05, 0.05, 1001, dtype=torch.float64)
    g = g_transform(x)
    assert torch.allclose(g_transform(-x), -g)
    assert torch.all(g[1:] > g[:-1])
    assert g_transform(torch.zeros(1)).item() == 0
    assert g_transform(torch.tensor(1e-3, dtype=torch.float64)).item() == pytest.approx(
        G_BETA * math.log(2), rel=1e-12
    )


def test_height_features():
    H = torch.tensor([[0.0, 0.01], [0.001, 0.01], [0.003, 0.0]])  # (T=3, M=2)
    assert torch.allclose(height_derivatives(H), torch.tensor([[0.001, 0.0], [0.002, -0.01]]))
    f = height_features(H)
    assert f.shape == (2, height_channels(3)) == (2, 3)
    assert torch.allclose(f[:, 0], HEIGHT_SCALE * H[-1])
    assert torch.allclose(f[:, 1:], g_transform(height_derivatives(H)).T)
    assert height_features(H, with_derivatives=False).shape == (2, height_channels(3, False))
    batched = height_features(H.expand(4, 3, 2))
    assert batched.shape == (4, 2, 3) and torch.equal(batched[2], f)


def test_pose_features_layout():
    B, T, V = 2, 3, 6
    quats = random_quats(B, T + 1, J, seed=4)
    trans = torch.randn(B, T + 1, 3, generator=torch.Generator().manual_seed(0)).double()
    weights, W = random_weights(V), joint_association_matrix(PARENTS).double()
    f = pose_features(quats, trans, weights, W)
    assert f.shape == (B, V, pose_channels(J, T))
    assert pose_channels(J, T) == 4 * J + T * (4 * (J - 1) + 7)
    in_root_frame = quats[:, -1].clone()
    in_root_frame[:, 0] = torch.tensor([1.0, 0, 0, 0])  # the root seen from its own frame
    assert torch.allclose(f[..., : 4 * J], localize_pose(in_root_frame, weights, W).flatten(-2))
    per_k = f[..., 4 * J :].unflatten(-1, (T, 4 * (J - 1) + 7))  # (B, V, T, C_k)
    dp = pose_derivatives(quats)
    local = localize_pose(dp, weights, W)[..., 1:, :]  # (B, T, V, J-1, 4)
    assert torch.allclose(per_k[..., : 4 * (J - 1)], local.movedim(1, 2).flatten(-2))
    root = per_k[..., 4 * (J - 1) :]  # the same on every vertex
    assert torch.allclose(root, root[:, :1].expand_as(root))
    R = quats[:, -1:, 0]  # the root's rotation at p_{t+1}, (B, 1, 4)
    Rc = quat_conjugate(R)
    want_dp = quat_normalize(quat_mul(Rc, quat_mul(dp[:, :, 0], R)))
    assert torch.allclose(root[:, 0, :, :4], want_dp)
    assert torch.allclose(root[:, 0, :, 4:], quat_rotate(Rc, root_velocity(trans)))
    pose_only = pose_features(quats[:, -1:], trans[:, -1:], weights, W, with_derivatives=False)
    assert torch.allclose(pose_only, f[..., : 4 * J])


def test_vertex_inputs_configurations():
    T, V = 3, 7
    quats, trans = random_quats(T + 1, J, seed=5).float(), torch.zeros(T + 1, 3)
    weights, W = random_weights(V).float(), joint_association_matrix(PARENTS)
    H = 0.01 * torch.randn(T, V, generator=torch.Generator().manual_seed(1))
    full = vertex_inputs(quats, trans, weights, W, H)
    assert full.shape == (V, vertex_input_channels(J, T))
    assert torch.allclose(full[:, :3], height_features(H))
    pose = vertex_inputs(quats, trans, weights, W, with_pose_derivatives=False)
    assert pose.shape == (V, vertex_input_channels(J, T, False, False)) == (V, 4 * J)
    dpose = vertex_inputs(quats, trans, weights, W)
    assert dpose.shape == (V, vertex_input_channels(J, T, with_heights=False))


def test_pose_history_keeps_the_newest_poses_only():
    T, P, V = 6, 3, 7
    quats, trans = random_quats(T + 1, J, seed=6).float(), 0.01 * torch.randn(T + 1, 3)
    weights, W = random_weights(V).float(), joint_association_matrix(PARENTS)
    H = 0.01 * torch.randn(T, V, generator=torch.Generator().manual_seed(2))
    x = vertex_inputs(quats, trans, weights, W, H, pose_history=P)
    assert x.shape == (V, vertex_input_channels(J, T, pose_history=P))
    assert x.shape[-1] == height_channels(T) + pose_channels(J, P)
    torch.testing.assert_close(x[:, : height_channels(T)], height_features(H))
    newest = pose_features(quats[T - P :], trans[T - P :], weights, W)
    torch.testing.assert_close(x[:, height_channels(T) :], newest)
    # the older poses do not matter; the newest do
    older = quats.clone()
    older[0] = random_quats(J, seed=9).float()
    torch.testing.assert_close(vertex_inputs(older, trans, weights, W, H, pose_history=P), x)
    newer = quats.clone()
    newer[-1] = random_quats(J, seed=9).float()
    assert (vertex_inputs(newer, trans, weights, W, H, pose_history=P) - x).abs().max() > 0.1
    assert torch.equal(vertex_inputs(quats, trans, weights, W, H, pose_history=T),
                       vertex_inputs(quats, trans, weights, W, H))  # fmt: skip


def _circle(K: int, radius: float, step: float, dtype=torch.float64):
    """K frames of V points on a circle about z, turning by ``step`` radians per frame, and
    their outward normals."""
    phase = torch.linspace(0, 2 * math.pi, 9, dtype=dtype)[:-1]
    angle = phase[None, :] + step * torch.arange(K, dtype=dtype)[:, None]  # (K, V)
    n = torch.stack((angle.cos(), angle.sin(), torch.zeros_like(angle)), -1)
    return radius * n + torch.tensor([0.0, 0.0, 1.0], dtype=dtype), n


def test_skin_acceleration_of_analytic_motions():
    g = torch.Generator().manual_seed(3)
    verts = torch.randn(1, 50, 3, generator=g, dtype=torch.float64)
    normals = torch.nn.functional.normalize(
        torch.randn(1, 50, 3, generator=g, dtype=torch.float64), dim=-1
    )
    k = torch.arange(5, dtype=torch.float64)[:, None, None]
    # standing still and gliding at constant velocity: no push
    glide = verts + k * torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64)
    assert skin_acceleration_features(glide, normals.expand_as(glide)).abs().max() < 1e-12
    # a uniform acceleration a d (metres per frame^2): the second difference is a d at every k
    a, d = 0.002, torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    falling = verts + 0.5 * a * k**2 * d
    got = skin_acceleration_features(falling, normals.expand_as(falling))
    assert got.shape == (50, 3)
    want = g_transform(a * (normals[0] @ d))[:, None].expand(50, 3)
    torch.testing.assert_close(got, want)
    # a point turning on a circle of radius r by theta per frame: the second difference
    # points inwards, -4 r sin^2(theta / 2) along the outward normal (the centripetal push)
    r, theta = 0.15, 0.05
    v, n = _circle(4, r, theta)
    want = g_transform(torch.tensor(-4 * r * math.sin(theta / 2) ** 2, dtype=torch.float64))
    torch.testing.assert_close(skin_acceleration_features(v, n), want.expand(8, 2))
    # turning and shifting the whole sequence changes nothing
    R = torch.from_numpy(Rotation.from_rotvec([0.4, -1.2, 2.0]).as_matrix())
    torch.testing.assert_close(
        skin_acceleration_features(falling @ R.T + 3.0, normals.expand_as(falling) @ R.T), got
    )


def test_bad_inputs_give_clear_errors():
    W = joint_association_matrix(PARENTS)
    with pytest.raises(ValueError, match="at least 2 frames"):
        pose_derivatives(quat_identity(1, J))
    with pytest.raises(ValueError, match="unit quaternions"):
        pose_derivatives(2 * quat_identity(3, J))
    with pytest.raises(ValueError, match="quats must have shape"):
        pose_derivatives(torch.zeros(3, J, 3))
    with pytest.raises(ValueError, match=r"weights must have shape \(\.\.\., \*, 24\)"):
        localize_pose(quat_identity(J), torch.ones(5, 23), W)
    with pytest.raises(ValueError, match="W must have shape"):
        localize_pose(quat_identity(J), torch.ones(5, J), torch.eye(J - 1))
    with pytest.raises(ValueError, match="exactly one root"):
        joint_association_matrix([-1, 0, -1])
    with pytest.raises(ValueError, match="indices"):
        joint_association_matrix([-1, 5])
    with pytest.raises(ValueError, match="H must hold at least 2 frames"):
        height_derivatives(torch.zeros(1, 10))
    with pytest.raises(ValueError, match="root_trans must be"):
        pose_features(quat_identity(4, J), torch.zeros(3, 3), torch.ones(5, J) / J, W)
    with pytest.raises(ValueError, match=r"H must be \(\.\.\., T, M\) = \(3, 5\)"):
        vertex_inputs(quat_identity(4, J), torch.zeros(4, 3), torch.ones(5, J) / J, W,
                      torch.zeros(4, 5))  # fmt: skip
    with pytest.raises(
        ValueError,
        match=r"pose_history must be None \(all T frames, the paper\) or lie in \[1, T\] = \[1, 3",
    ):
        vertex_inputs(quat_identity(4, J), torch.zeros(4, 3), torch.ones(5, J) / J, W,
                      pose_history=4)  # fmt: skip
    with pytest.raises(ValueError, match="at least 3 frames"):
        skin_acceleration_features(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3))
    with pytest.raises(ValueError, match="normals must have the shape of verts"):
        skin_acceleration_features(torch.zeros(3, 5, 3), torch.zeros(3, 4, 3))
    with pytest.raises(ValueError, match="skin_acceleration must have shape"):
        vertex_inputs(quat_identity(4, J), torch.zeros(4, 3), torch.ones(5, J) / J, W,
                      skin_acceleration=torch.zeros(4, 2))  # fmt: skip
