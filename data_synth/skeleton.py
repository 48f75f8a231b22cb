"""The 24-joint kinematic tree of the body model (SMPL's names and parents) and its
forward kinematics.

Frame: metres, +y up, +z forward (the way the body faces), +x to the body's left.
A pose is one local rotation per joint, quaternion (w, x, y, z), relative to the
parent's frame in the rest pose, plus a root translation. Joint 0 (pelvis) is the
root: its rotation is the global orientation of the body.
"""

from __future__ import annotations

import numpy as np
import torch

from geometry3d import check_shape, quat_mul

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip
PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)  # fmt: skip
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}


def forward_kinematics(
    local_quats: torch.Tensor, root_trans: torch.Tensor, rest_joints: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Global joint rotations and positions of a posed skeleton.

    local_quats: (..., 24, 4) unit quaternions, each joint relative to its parent.
    root_trans: (..., 3) metres, added to every joint (the pelvis moves by it).
    rest_joints: (24, 3) metres, joint positions in the rest pose.
    Returns (global_quats (..., 24, 4), joints (..., 24, 3)): joint j rotates rest-pose
    points around rest_joints[j] by global_quats[j] and lands them at joints[j].
    """
    check_shape("local_quats", local_quats, (NUM_JOINTS, 4))
    check_shape("root_trans", root_trans, (3,))
    check_shape("rest_joints", rest_joints, (NUM_JOINTS, 3))
    rest_joints = rest_joints.to(local_quats)
    glob = global_rotations(local_quats)
    pos = [rest_joints[0] + root_trans]
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        pos.append(pos[p] + _rotate(glob[..., p, :], rest_joints[j] - rest_joints[p]))
    return glob, torch.stack(pos, dim=-2)


def _rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """`geometry3d.quat_rotate`: the same operations in the same order, so
    the same bits, but broadcasting with numpy's shape rule instead of
    ``torch.broadcast_shapes``, whose first call imports sympy (half a second per process)."""
    shape = np.broadcast_shapes(tuple(q.shape[:-1]), tuple(v.shape[:-1]))
    q, v = q.expand(*shape, 4), v.expand(*shape, 3)
    w, u = q[..., :1], q[..., 1:]
    # v' = v + 2 w (u x v) + 2 u x (u x v), the expanded form of q v q^-1.
    uv = torch.cross(u, v, dim=-1)
    return v + 2.0 * (w * uv + torch.cross(u, uv, dim=-1))


def global_rotations(local_quats: torch.Tensor) -> torch.Tensor:
    """Rotation of every joint's frame to the world: the product of the local rotations
    from the root down to the joint. local_quats: (..., 24, 4). Returns (..., 24, 4)."""
    check_shape("local_quats", local_quats, (NUM_JOINTS, 4))
    glob = [local_quats[..., 0, :]]
    for j in range(1, NUM_JOINTS):
        glob.append(quat_mul(glob[PARENTS[j]], local_quats[..., j, :]))
    return torch.stack(glob, dim=-2)
