"""Quaternion algebra and vertex normals against scipy and trimesh."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

import geometry3d as G
from data_synth.skeleton import NUM_JOINTS, PARENTS, forward_kinematics


@pytest.fixture
def rotations():
    rng = np.random.default_rng(0)
    r = Rotation.random(64, random_state=rng)
    xyzw = r.as_quat()
    q = torch.tensor(np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1))  # scipy is (x, y, z, w)
    return r, q


def test_matrix_and_rotation_match_scipy(rotations):
    r, q = rotations
    assert torch.allclose(G.quat_to_matrix(q), torch.tensor(r.as_matrix()), atol=1e-12)
    v = torch.randn(64, 3, dtype=torch.float64)
    assert torch.allclose(G.quat_rotate(q, v), torch.tensor(r.apply(v.numpy())), atol=1e-12)


def test_product_composes_like_matrices(rotations):
    r, q = rotations
    a, b = q[:32], q[32:]
    want = (r[:32] * r[32:]).as_matrix()  # scipy: r1 * r2 applies r2 first
    assert torch.allclose(G.quat_to_matrix(G.quat_mul(a, b)), torch.tensor(want), atol=1e-12)
    ident = G.quat_mul(q, G.quat_conjugate(q))
    assert torch.allclose(ident, G.quat_identity(64, dtype=torch.float64), atol=1e-12)


def test_axis_angle_round_trips(rotations):
    r, q = rotations
    aa = G.quat_to_axis_angle(q)
    assert torch.allclose(aa, torch.tensor(r.as_rotvec()), atol=1e-10)
    assert torch.allclose(G.quat_normalize(G.quat_from_axis_angle(aa)), G.quat_normalize(q))
    tiny = torch.tensor([[1e-9, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    G.quat_from_axis_angle(tiny).sum().backward()
    assert torch.isfinite(tiny.grad).all()


def test_matrix_to_quaternion_including_half_turns(rotations):
    r, q = rotations
    half = torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    q = torch.cat([q, half])
    back = G.quat_from_matrix(G.quat_to_matrix(q))
    assert torch.allclose(back, G.quat_normalize(q), atol=1e-12)


def test_vertex_normals_match_trimesh():
    mesh = trimesh.creation.capsule(height=0.5, radius=0.2, count=[16, 16])
    n = G.vertex_normals(torch.tensor(mesh.vertices), torch.tensor(mesh.faces))
    # area-weighted: trimesh's face normals times face areas, summed per vertex
    ref = np.zeros_like(mesh.vertices)
    for i in range(3):
        np.add.at(ref, mesh.faces[:, i], mesh.face_normals * mesh.area_faces[:, None])
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    assert torch.allclose(n, torch.tensor(ref), atol=1e-6)
    outward = ((n.numpy() * (mesh.vertices - mesh.centroid)).sum(1) > 0).mean()
    assert outward == 1.0


def test_forward_kinematics_chain():
    rest = torch.zeros(NUM_JOINTS, 3, dtype=torch.float64)
    for j in range(1, NUM_JOINTS):
        rest[j] = rest[PARENTS[j]] + torch.tensor([0.0, 0.1, 0.0], dtype=torch.float64)
    quats = G.quat_identity(NUM_JOINTS, dtype=torch.float64)
    quats[0] = G.quat_from_axis_angle(torch.tensor([0.0, 0.0, torch.pi / 2], dtype=torch.float64))
    glob, joints = forward_kinematics(quats, torch.tensor([1.0, 0, 0], dtype=torch.float64), rest)
    # a quarter turn about z at the root maps every +y bone to -x
    assert torch.allclose(joints[1], torch.tensor([0.9, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(glob, quats[0].expand(NUM_JOINTS, 4))


@pytest.mark.parametrize(
    ("fn", "args", "match"),
    [
        (G.quat_mul, (torch.zeros(3, 3), torch.zeros(3, 4)), r"a must have shape \(\.\.\., 4\)"),
        (G.quat_rotate, (torch.zeros(3, 4), torch.zeros(3, 2)), r"v must have shape"),
        (G.quat_normalize, (torch.zeros(2, 4),), "zero quaternions"),
        (G.vertex_normals, (torch.zeros(5, 3), torch.zeros(4, 2, dtype=torch.long)), "faces"),
    ],
)
def test_errors_name_the_argument(fn, args, match):
    with pytest.raises(ValueError, match=match):
        fn(*args)
