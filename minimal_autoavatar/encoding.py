"""Per-vertex inputs of the dynamic feature encoder (paper Sec. 3.2), before the UV map.

At frame t the encoder sees T + 1 poses p_{t-T+1} ... p_{t+1} and T height vectors
H_{t-T+1} ... H_t (T = 3 in the paper). From them:

* pose derivatives dp_k = p_k p_{k-1}^-1, k = t-T+2 ... t+1 (T of them), Eq. (1);
* height derivatives dH_k = H_k - H_{k-1}, k = t-T+2 ... t (T - 1 of them), Eq. (1),
  passed through g(x) = sign(x) ln(alpha |x| + 1) beta to emphasise small values;
* pose localization L(p) = (W . w_j) o p, Eq. (2), which zeroes, for each vertex j, the
  joints outside the 1-ring of the joints that skin it (no long-range spurious
  correlations); the root's derivative (rotation and translation) is not localized.

The root's frame. Everything about the root is expressed in the frame of the root joint at
p_{t+1} (`to_root_frame`), as the authors' released code does before anything else: its
orientation becomes the identity, its rotation derivatives are conjugated into that frame
and its velocity is rotated into it. The other joints' rotations are local already. So the
inputs, and every prediction, are unchanged when the whole sequence is turned and moved
rigidly (any rotation, not only about the vertical). This fits the jiggling-body world,
whose soft tissue is driven by the skinned acceleration alone; on a world with gravity
acting on the tissue, a body lying down and one standing up would look the same to the
encoder, and a heading frame (removing only the turn about the vertical) would be needed
to keep the direction of gravity.

Everything is per frame: derivatives are differences between consecutive frames (at 60 fps),
not divided by the frame time. Quaternions are (w, x, y, z) with w >= 0 (q and -q are the
same rotation; fixing the hemisphere keeps the features continuous). The channels computed
here are splatted into the UV map and fed to the UNet by another module.

The pieces can be switched off, so that the baselines of Table 1 are configurations:
Pose (p_{t+1} only), Pose+dPose (p_{t+1} and {dp_k}), and the full model (heights too).

Two inputs that are not in the paper (`EncoderConfig`, off by default, on in the tutorial
model): ``pose_history`` feeds the pose derivatives of the newest frames only, so that the
heights can reach further back than the poses (on raw scans whose heights are noisier from
frame to frame than the tissue moves, three frames cannot tell where the tissue is going;
many frames can, while the pose channels, 99 per frame, would swamp the UV map); and
``with_skin_acceleration`` feeds g(n_k . a_k), the acceleration of the posed template along
its normal (`skin_acceleration_features`), the push that makes soft tissue jiggle, which the
localized pose derivatives give only implicitly (benchmarks/RESULTS.md, "Departures from
the paper").

`DynamicFeatureEncoder` puts it together: these channels are splatted into the UV map
(`minimal_autoavatar.uv`), a UNet (`minimal_autoavatar.unet`) turns them into the feature
map Z_uv, and Z_uv resampled at the vertices gives Z_{t+1} (M x C).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
import torch.nn as nn

from data_synth.body import pose_template
from geometry3d import (
    check_shape,
    quat_conjugate,
    quat_mul,
    quat_normalize,
    quat_rotate,
)
from minimal_autoavatar.observer import H_MIN
from minimal_autoavatar.unet import UNet, UNetConfig
from minimal_autoavatar.uv import UVRasterizer

__all__ = [
    "G_ALPHA",
    "G_BETA",
    "HEIGHT_SCALE",
    "pose_derivatives",
    "root_velocity",
    "to_root_frame",
    "joint_association_matrix",
    "localize_pose",
    "missing_heights",
    "fill_missing_heights",
    "height_derivatives",
    "g_transform",
    "scale_heights",
    "pose_features",
    "pose_channels",
    "height_features",
    "height_channels",
    "skin_acceleration_features",
    "vertex_inputs",
    "vertex_input_channels",
    "EncoderConfig",
    "ENCODER_VARIANTS",
    "ENCODER_SIZES",
    "encoder_config",
    "DynamicFeatureEncoder",
]

G_ALPHA = 1000.0  # g(x) of Sec. 3.2: 1 mm maps to beta ln 2, 1 cm to beta ln 11
G_BETA = 0.25
HEIGHT_SCALE = 20.0  # H_t enters as 20 H_t (authors' code): the 10 cm search range spans 2


def _check_unit(name: str, q: torch.Tensor) -> None:
    if q.numel() and float((q.norm(dim=-1) - 1.0).abs().max()) > 1e-3:
        raise ValueError(
            f"{name} must hold unit quaternions (w, x, y, z); normalise them first "
            "(geometry3d.quat_normalize)."
        )


def pose_derivatives(quats: torch.Tensor) -> torch.Tensor:
    """Eq. (1): dp_k = p_k p_{k-1}^-1 for every joint.

    quats: (..., T+1, J, 4) unit quaternions (w, x, y, z) of T+1 consecutive frames, T >= 1.
    Returns (..., T, J, 4), unit, w >= 0: entry k-1 rotates frame k-1's rotation into frame
    k's (dp_k p_{k-1} = p_k, "first p_{k-1}, then dp_k"), the identity for a joint at rest.
    """
    check_shape("quats", quats, (-1, -1, 4), "Pass poses as (..., T+1, J, 4) quaternions.")
    if quats.shape[-3] < 2:
        raise ValueError(
            f"quats must hold at least 2 frames along dim -3 to take derivatives, got "
            f"{quats.shape[-3]}: pass (..., T+1, J, 4) with T >= 1."
        )
    _check_unit("quats", quats)
    return quat_normalize(quat_mul(quats[..., 1:, :, :], quat_conjugate(quats[..., :-1, :, :])))


def root_velocity(root_trans: torch.Tensor) -> torch.Tensor:
    """Root translation derivatives t_k - t_{k-1}, the translation part of the root's dp_k.

    root_trans: (..., T+1, 3) metres, T >= 1. Returns (..., T, 3), metres per frame, in the
    world frame (like the root's rotation derivative of Eq. (1)); `to_root_frame` turns both
    into the root's frame.
    """
    check_shape("root_trans", root_trans, (-1, 3), "Pass (..., T+1, 3) metres.")
    if root_trans.shape[-2] < 2:
        raise ValueError(
            f"root_trans must hold at least 2 frames along dim -2, got {root_trans.shape[-2]}."
        )
    return root_trans[..., 1:, :] - root_trans[..., :-1, :]


def to_root_frame(
    root_quats: torch.Tensor, root_dp: torch.Tensor, root_vel: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The root's derivatives seen from the root joint at the last frame, p_{t+1}.

    root_quats: (..., T+1, 4) unit rotations of the root (the body's global orientation).
    root_dp: (..., T, 4) its derivatives dp_k (`pose_derivatives`), world frame.
    root_vel: (..., T, 3) metres per frame (`root_velocity`), world frame.
    Returns (R^-1 dp_k R (..., T, 4) unit with w >= 0, R^-1 v_k (..., T, 3)), R the root's
    rotation at p_{t+1}. Turning the whole sequence by G (R_k -> G R_k, v_k -> G v_k) and
    shifting it leaves both unchanged: the G's cancel.
    """
    R = root_quats[..., -1:, :]  # (..., 1, 4)
    R_inv = quat_conjugate(R)
    dp = quat_normalize(quat_mul(R_inv, quat_mul(root_dp, R)))
    return dp, quat_rotate(R_inv, root_vel)


def joint_association_matrix(parents: Sequence[int]) -> torch.Tensor:
    """The J x J association matrix W of Eq. (2).

    parents: length J, parents[j] the parent of joint j, -1 for the root (e.g.
    data_synth.skeleton.PARENTS). Returns W (J, J) float32 with W[n, m] = 1 if joint n is in
    the 1-ring of joint m in the kinematic tree (m itself, its parent, its children), else
    0. The 1-ring relation is mutual, so W is symmetric with ones on the diagonal.
    """
    parents = [int(p) for p in parents]
    J = len(parents)
    if J == 0 or sum(p == -1 for p in parents) != 1:
        raise ValueError(
            f"parents must list one parent per joint with exactly one root (-1), got {parents}."
        )
    if any(p < -1 or p >= J or p == j for j, p in enumerate(parents)):
        raise ValueError(f"parents must hold joint indices in [-1, {J}) other than self.")
    W = torch.eye(J)
    for j, p in enumerate(parents):
        if p >= 0:
            W[j, p] = W[p, j] = 1.0
    return W


def localize_pose(features: torch.Tensor, weights: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """Eq. (2): L(p) = (W . w_j) o p, for every vertex j.

    features: (..., J, C), one C-vector per joint (a quaternion, C = 4).
    weights: (V, J) skinning weights w_j of the V vertices (rows usually sum to 1).
    W: (J, J) association matrix (`joint_association_matrix`).
    Returns (..., V, J, C): vertex j sees joint n's feature times a_j[n] = (W @ w_j)[n] =
    sum_m W[n, m] w_j[m], the skinning weight the vertex gives to the joints whose 1-ring
    holds n. As in the paper the result is a plain product, neither clamped nor normalised:
    a_j[n] lies in [0, 1] for weights that sum to 1, since each w_j[m] counts at most once.
    """
    check_shape("features", features, (-1, -1), "Pass per-joint features (..., J, C).")
    J = features.shape[-2]
    check_shape("weights", weights, (-1, J), f"Pass skinning weights (V, {J}).")
    check_shape("W", W, (J, J), "Build it with joint_association_matrix(parents).")
    if weights.dim() != 2:
        raise ValueError(f"weights must be (V, J), got {tuple(weights.shape)}.")
    a = weights.to(features) @ W.to(features).T  # (V, J): row j is W @ w_j
    return a[:, :, None] * features[..., None, :, :]


def missing_heights(H: torch.Tensor, h_min: float = H_MIN) -> torch.Tensor:
    """(..., M) bool: the heights at h_min, where no crossing was found (a hole of the scan,
    the silhouette, or a part whose ray starts outside the body)."""
    return H <= h_min + 1e-6


def fill_missing_heights(
    H: torch.Tensor, faces: torch.Tensor, h_min: float = H_MIN, iters: int = 32
) -> torch.Tensor:
    """The missing heights replaced by the mean of their neighbours' (harmonic inpainting).

    H: (..., M) signed heights of the M template vertices, metres. faces: (F, 3) long, the
    template's triangles (the neighbours of a vertex are those it shares an edge with).
    iters: Jacobi sweeps; the missing values start at 0 (the template) and each sweep sets
    them to the mean of their neighbours, so a hole n edges across fills in about n^2
    sweeps, and the middle of a very large one stays near the template.
    Returns (..., M), equal to H wherever it was not missing. Not in the paper: 10-20 % of
    the heights measured on a raw scan are missing (h_min), scattered in dents that the
    heights of a predicted surface, which has no holes, never show; filled, the history a
    model is trained on looks like the history it is rolled out on.
    """
    check_shape("faces", faces, (3,), "Pass the template's (F, 3) triangles.")
    M = H.shape[-1]
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).to(H.device)
    src, dst = torch.cat((e[:, 0], e[:, 1])), torch.cat((e[:, 1], e[:, 0]))  # both directions
    if int(faces.max()) >= M:
        raise ValueError(f"faces index vertices beyond the M = {M} heights of H.")
    # an edge shared by two faces appears twice in each direction: count every copy, once
    # in the sum and once in the degree, so the mean is unchanged
    deg = torch.zeros(M, dtype=H.dtype, device=H.device).index_add_(
        0, dst, torch.ones_like(dst, dtype=H.dtype)
    )
    flat = H.reshape(-1, M)
    missing = missing_heights(flat, h_min)
    x = torch.where(missing, torch.zeros_like(flat), flat)
    for _ in range(iters):
        mean = torch.zeros_like(x).index_add_(1, dst, x[:, src]) / deg.clamp_min(1)
        x = torch.where(missing, mean, flat)
    return x.reshape(H.shape)


def height_derivatives(H: torch.Tensor) -> torch.Tensor:
    """Eq. (1): dH_k = H_k - H_{k-1}.

    H: (..., T, M) signed heights of T consecutive frames, metres, T >= 2.
    Returns (..., T-1, M), metres per frame.
    """
    check_shape("H", H, (-1, -1), "Pass heights as (..., T, M) metres.")
    if H.shape[-2] < 2:
        raise ValueError(f"H must hold at least 2 frames along dim -2, got {H.shape[-2]}.")
    return H[..., 1:, :] - H[..., :-1, :]


def g_transform(x: torch.Tensor, alpha: float = G_ALPHA, beta: float = G_BETA) -> torch.Tensor:
    """g(x) = sign(x) ln(alpha |x| + 1) beta (Sec. 3.2), elementwise.

    x: any shape, metres (height differences). Odd, increasing, g(0) = 0, slope alpha beta
    at 0: with the defaults 1 mm -> 0.17, 1 cm -> 0.60, 5 cm -> 0.98.
    """
    return torch.sign(x) * torch.log1p(alpha * x.abs()) * beta


def scale_heights(H: torch.Tensor) -> torch.Tensor:
    """The current heights as fed to the encoder: HEIGHT_SCALE * H (authors' code).

    H: any shape, metres. Only the differences go through g; H_t itself is scaled linearly.
    """
    return HEIGHT_SCALE * H


def pose_channels(num_joints: int, history: int, with_derivatives: bool = True) -> int:
    """Number of channels returned by `pose_features`.

    4 J for L(p_{t+1}), plus, with derivatives, T (4 (J - 1) + 4 + 3): the localized
    derivatives of the J - 1 non-root joints and the root's rotation and translation.
    """
    if not with_derivatives:
        return 4 * num_joints
    return 4 * num_joints + history * (4 * (num_joints - 1) + 7)


def pose_features(
    quats: torch.Tensor,
    root_trans: torch.Tensor,
    weights: torch.Tensor,
    W: torch.Tensor,
    with_derivatives: bool = True,
) -> torch.Tensor:
    """Per-vertex pose inputs: L(p_{t+1}) and {L(dp_k)}, the root's derivative un-localized,
    everything in the root's frame at p_{t+1} (module docstring).

    quats: (..., T+1, J, 4) unit local joint rotations p_{t-T+1} ... p_{t+1}, joint 0 the
        root (its rotation is the body's global orientation; seen from its own frame at
        p_{t+1} it is the identity, so L(p_{t+1})'s root column holds the identity).
    root_trans: (..., T+1, 3) root translations, metres.
    weights: (V, J) skinning weights. W: (J, J) association matrix.
    with_derivatives: False gives the Pose baseline (only L(p_{t+1}); needs T >= 0),
        True adds the derivatives (needs T >= 1).

    Returns (..., V, C) with C = pose_channels(J, T, with_derivatives), channels in order:
    L(p_{t+1}) as (J, 4) quaternion components; then for k = t-T+2 ... t+1, oldest first,
    L(dp_k) of joints 1 ... J-1 as (J-1, 4), the root's dp_k (4) and the root velocity (3)
    in the root's frame, the last 7 the same for every vertex (the paper keeps the root's
    derivative un-localized).
    """
    check_shape("quats", quats, (-1, -1, 4), "Pass poses as (..., T+1, J, 4) quaternions.")
    check_shape("root_trans", root_trans, (-1, 3), "Pass (..., T+1, 3) metres.")
    if root_trans.shape[:-1] != quats.shape[:-2]:
        raise ValueError(
            f"root_trans must be (..., T+1, 3) with the batch and frames of quats "
            f"{tuple(quats.shape[:-2])}, got {tuple(root_trans.shape)}."
        )
    _check_unit("quats", quats)
    p_next = quat_normalize(quats[..., -1, :, :])
    identity = torch.zeros_like(p_next[..., :1, :])
    identity[..., 0] = 1.0
    p_next = torch.cat((identity, p_next[..., 1:, :]), dim=-2)  # the root in its own frame
    feats = [localize_pose(p_next, weights, W).flatten(-2)]  # (..., V, 4J); checks weights, W
    V = weights.shape[0]
    if with_derivatives:
        dp = pose_derivatives(quats)  # (..., T, J, 4)
        # The root's localized column is replaced by its global derivative (below); the
        # other joints keep the coefficients of Eq. (2), root weight included.
        local = localize_pose(dp, weights, W)[..., 1:, :]  # (..., T, V, J-1, 4)
        local = local.movedim(-4, -3).flatten(-2)  # (..., V, T, (J-1) 4)
        root_dp, root_vel = to_root_frame(
            quats[..., 0, :], dp[..., 0, :], root_velocity(root_trans)
        )
        root = torch.cat((root_dp, root_vel), dim=-1)  # (..., T, 7)
        root = root[..., None, :, :].expand(*root.shape[:-2], V, *root.shape[-2:])
        feats.append(torch.cat((local, root), dim=-1).flatten(-2))  # (..., V, T C_k)
    return torch.cat(feats, dim=-1)


def height_channels(history: int, with_derivatives: bool = True) -> int:
    """Number of channels returned by `height_features`: 1 + (T - 1) with derivatives."""
    return 1 + (history - 1 if with_derivatives else 0)


def height_features(H: torch.Tensor, with_derivatives: bool = True) -> torch.Tensor:
    """Per-vertex height inputs: [20 H_t, g(dH_k) for k = t-T+2 ... t, oldest first].

    H: (..., T, M) signed heights H_{t-T+1} ... H_t, metres, T >= 1 (T >= 2 with
    derivatives). Returns (..., M, height_channels(T, with_derivatives)).
    """
    check_shape("H", H, (-1, -1), "Pass heights as (..., T, M) metres.")
    feats = [scale_heights(H[..., -1, :])[..., None]]
    if with_derivatives:
        feats.append(g_transform(height_derivatives(H)).movedim(-2, -1))
    return torch.cat(feats, dim=-1)


def skin_acceleration_features(verts: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """The acceleration of the posed template along its normals, g(n_k . a_k). Not in the paper.

    verts, normals: (..., K, V, 3) the template posed at K >= 3 consecutive (fitted) poses,
    metres and unit outward normals (`data_synth.body.pose_template`).
    Returns (..., V, K - 2): for the middle frames k = 2 .. K-1, oldest first,
    g(n_k . (x_{k+1} - 2 x_k + x_{k-1})), the second difference in metres per frame^2
    through `g_transform` (1 mm per frame^2 is 3.6 m/s^2 at 60 fps). A dot product of two
    vectors turned alike, and a second difference, which a constant velocity leaves at 0: the
    same whatever rigid motion, or uniform glide, the whole sequence is given. The soft
    tissue of the jiggling-body world obeys s'' = ... - gain (n . a) (`data_synth.softtissue`):
    this is its drive, seen through the fit.
    """
    check_shape("verts", verts, (-1, -1, 3), "Pass the posed template (..., K, V, 3), metres.")
    if normals.shape != verts.shape:
        raise ValueError(
            f"normals must have the shape of verts {tuple(verts.shape)}, got "
            f"{tuple(normals.shape)}."
        )
    if verts.shape[-3] < 3:
        raise ValueError(
            f"verts must hold at least 3 frames along dim -3 for a second difference, got "
            f"{verts.shape[-3]}."
        )
    acc = verts[..., 2:, :, :] - 2.0 * verts[..., 1:-1, :, :] + verts[..., :-2, :, :]
    along = (acc * normals[..., 1:-1, :, :]).sum(-1)  # (..., K-2, V)
    return g_transform(along).movedim(-2, -1)


def resolve_pose_history(history: int, pose_history: int | None) -> int:
    """P, the pose derivatives the encoder takes: ``pose_history``, or all T = ``history``
    when it is None (the paper). Raises ValueError outside [1, T]."""
    if pose_history is None:
        return history
    if not 1 <= pose_history <= history:
        raise ValueError(
            f"pose_history must be None (all T frames, the paper) or lie in [1, T] = "
            f"[1, {history}], got {pose_history}."
        )
    return pose_history


def vertex_input_channels(
    num_joints: int,
    history: int,
    with_heights: bool = True,
    with_pose_derivatives: bool = True,
    with_height_derivatives: bool = True,
    pose_history: int | None = None,
    with_skin_acceleration: bool = False,
) -> int:
    """Number of channels returned by `vertex_inputs` with the same switches (and, with
    ``with_skin_acceleration``, the `skin_acceleration_features` of the pose window)."""
    P = resolve_pose_history(history, pose_history)
    c = pose_channels(num_joints, P, with_pose_derivatives)
    if with_heights:
        c += height_channels(history, with_height_derivatives)
    if with_skin_acceleration:
        c += P - 1
    return c


def vertex_inputs(
    quats: torch.Tensor,
    root_trans: torch.Tensor,
    weights: torch.Tensor,
    W: torch.Tensor,
    H: torch.Tensor | None = None,
    with_pose_derivatives: bool = True,
    with_height_derivatives: bool = True,
    pose_history: int | None = None,
    skin_acceleration: torch.Tensor | None = None,
) -> torch.Tensor:
    """All per-vertex encoder inputs of Sec. 3.2, ready to be splatted into the UV map.

    quats: (..., T+1, J, 4), root_trans: (..., T+1, 3), weights: (V, J), W: (J, J), as in
    `pose_features`. H: (..., T, M) heights with M = V, or None for the pose-only
    baselines. pose_history: P, the pose channels take only the newest P + 1 poses
    p_{t-P+1} .. p_{t+1} (None: all T + 1, the paper; not in the paper). skin_acceleration:
    optional (..., V, K) channels appended last (`skin_acceleration_features`).
    Returns (..., V, C), C = vertex_input_channels(J, T, H is not None, ...):
    [20 H_t, g(dH_k)...] when H is given, then the pose channels of `pose_features`, then
    the skin acceleration. Table 1 configurations: Pose = (H=None,
    with_pose_derivatives=False); Pose+dPose = (H=None); the full model = defaults.
    """
    T = quats.shape[-3] - 1
    P = resolve_pose_history(T, pose_history)
    pose = pose_features(
        quats[..., T - P :, :, :], root_trans[..., T - P :, :], weights, W, with_pose_derivatives
    )
    feats = [pose]
    if H is not None:
        check_shape("H", H, (-1, -1), "Pass heights as (..., T, M) metres, or None.")
        want = (*quats.shape[:-3], T, weights.shape[0])
        if tuple(H.shape) != want:
            raise ValueError(
                f"H must be (..., T, M) = {want}: the frames before the T+1 poses, one "
                f"height per vertex; got {tuple(H.shape)}."
            )
        feats.insert(0, height_features(H, with_height_derivatives))
    if skin_acceleration is not None:
        check_shape(
            "skin_acceleration", skin_acceleration, (weights.shape[0], -1),
            "Pass skin_acceleration_features(...) of the same frames, (..., V, K).",
        )  # fmt: skip
        feats.append(skin_acceleration.to(pose))
    return torch.cat(feats, dim=-1)


# ------------------------------------------------------------ the encoder of Sec. 3.2


@dataclass(frozen=True)
class EncoderConfig:
    """Switches and sizes of `DynamicFeatureEncoder`; the defaults are the paper's full model.

    history: T, frames of height history; the encoder takes T heights and T + 1 poses.
    with_heights: feed the heights (20 H_t); False for the pose-only baselines of Table 1.
    with_pose_derivatives: feed {L(dp_k)} besides L(p_{t+1}).
    with_height_derivatives: feed {g(dH_k)} besides 20 H_t (ignored without heights).
    uv_resolution: R of the UV map, divisible by 2^unet_depth (paper: 256).
    unet_depth, unet_width: the UNet's down levels and full-resolution width (`UNetConfig`).
    feature_channels: C, the channels of Z (paper: 64).
    pose_history: P, the pose channels take the newest P + 1 of the T + 1 poses only (None:
        all, P = T, the paper). Lets the heights reach back further than the poses. Not in
        the paper.
    with_skin_acceleration: add the P - 1 channels of `skin_acceleration_features` over the
        same P + 1 poses (the posed template's acceleration along its normals). Not in the
        paper.
    """

    history: int = 3
    with_heights: bool = True
    with_pose_derivatives: bool = True
    with_height_derivatives: bool = True
    uv_resolution: int = 256
    unet_depth: int = 4
    unet_width: int = 64
    feature_channels: int = 64
    pose_history: int | None = None
    with_skin_acceleration: bool = False

    def __post_init__(self):
        need = 2 if self.with_heights and self.with_height_derivatives else 1
        if self.history < need:
            raise ValueError(
                f"EncoderConfig.history must be >= {need} for these inputs (a derivative "
                f"needs two frames), got {self.history}."
            )
        resolve_pose_history(self.history, self.pose_history)
        if self.with_skin_acceleration and self.poses_used < 3:
            raise ValueError(
                "EncoderConfig.with_skin_acceleration needs at least 3 poses for a second "
                f"difference: pose_history (or history) >= 2, got {self.poses_used - 1}."
            )
        if self.uv_resolution % 2**self.unet_depth:
            raise ValueError(
                f"EncoderConfig.uv_resolution ({self.uv_resolution}) must be divisible by "
                f"2^unet_depth = {2**self.unet_depth}."
            )

    @property
    def poses_used(self) -> int:
        """How many of the T + 1 poses the pose channels see: P + 1."""
        return resolve_pose_history(self.history, self.pose_history) + 1

    @property
    def in_channels(self) -> int:
        """Channels of the splatted input map (`vertex_input_channels`, 24 joints)."""
        return vertex_input_channels(
            24,
            self.history,
            self.with_heights,
            self.with_pose_derivatives,
            self.with_height_derivatives,
            self.pose_history,
            self.with_skin_acceleration,
        )


# Table 1 of the paper as configurations of one encoder: Pose feeds only L(p_{t+1}),
# Pose+dPose adds the pose derivatives, Ours (AutoAvatar) adds the heights and theirs.
ENCODER_VARIANTS: dict[str, dict] = {
    "Pose": dict(with_heights=False, with_pose_derivatives=False),
    "Pose+dPose": dict(with_heights=False),
    "Ours": {},
}
# The paper's size (Sec. 4), and one that trains on a laptop CPU.
ENCODER_SIZES: dict[str, dict] = {
    "paper": dict(uv_resolution=256, unet_depth=4, unet_width=64),
    "tutorial": dict(uv_resolution=128, unet_depth=3, unet_width=16),
}


def encoder_config(variant: str = "Ours", size: str = "tutorial", **overrides) -> EncoderConfig:
    """The EncoderConfig of a Table 1 variant (ENCODER_VARIANTS) at a size (ENCODER_SIZES).

    overrides: any EncoderConfig field, e.g. ``uv_resolution=64`` for a quick run.
    """
    if variant not in ENCODER_VARIANTS:
        raise ValueError(f"variant must be one of {list(ENCODER_VARIANTS)}, got {variant!r}.")
    if size not in ENCODER_SIZES:
        raise ValueError(f"size must be one of {list(ENCODER_SIZES)}, got {size!r}.")
    return replace(EncoderConfig(**ENCODER_SIZES[size], **ENCODER_VARIANTS[variant]), **overrides)


class DynamicFeatureEncoder(nn.Module):
    """Sec. 3.2: T heights and T + 1 poses -> per-vertex dynamic features Z_{t+1} (V x C).

    config: EncoderConfig. template: the body (`data_synth.body.Template`: its skinning
    ``weights`` (V, J) and UV atlas ``uv``, ``uv_faces``, ``uv_to_vert``). parents: the J
    joints' parents (`data_synth.skeleton.PARENTS`), for W of Eq. (2). extra_channels:
    channels the UNet returns after the C features (`model.AutoAvatar` asks for one, the
    change of the heights, with `model.ModelConfig.predict_change`; not in the paper).

    Attributes: ``uv`` (the template's UVRasterizer at config.uv_resolution), ``unet``,
    ``weights`` and ``W`` (buffers), ``template`` (posed for the skin acceleration).
    """

    def __init__(
        self, config: EncoderConfig, template, parents: Sequence[int], extra_channels: int = 0
    ):
        super().__init__()
        self.config = config
        self.out_channels = config.feature_channels + extra_channels
        self.template = template
        W = joint_association_matrix(parents)
        check_shape("template.weights", template.weights, (-1, W.shape[0]))
        if W.shape[0] != 24:
            raise ValueError(f"parents must describe the 24 joints of the body, got {len(W)}.")
        self.register_buffer("weights", template.weights.detach().float().clone())
        self.register_buffer("W", W)
        self.uv = UVRasterizer.from_template(template, config.uv_resolution)
        self.unet = UNet(
            UNetConfig(
                in_channels=config.in_channels,
                out_channels=self.out_channels,
                depth=config.unet_depth,
                width=config.unet_width,
            )
        )

    def vertex_inputs(
        self, H: torch.Tensor | None, quats: torch.Tensor, root_trans: torch.Tensor
    ) -> torch.Tensor:
        """The per-vertex input channels (`vertex_inputs`) for this configuration.

        Arguments as in `forward`. Returns (..., V, config.in_channels) float32.
        """
        cfg = self.config
        if cfg.with_heights and H is None:
            raise ValueError(
                "H is None, but this encoder was configured with heights: pass the T signed "
                "heights (..., T, V) in metres, or build it with with_heights=False."
            )
        if not cfg.with_heights and H is not None:
            raise ValueError(
                "this encoder was configured without heights (a pose-only baseline): pass H=None."
            )
        check_shape(
            "quats", quats, (cfg.history + 1, 24, 4), "Pass the T + 1 poses p_{t-T+1..t+1}."
        )
        check_shape("root_trans", root_trans, (cfg.history + 1, 3), "Pass (..., T + 1, 3) metres.")
        quats, root_trans = quats.float(), root_trans.float()
        acc = None
        if cfg.with_skin_acceleration:
            n = cfg.poses_used
            verts, normals = pose_template(
                self.template,
                quats[..., -n:, :, :].to(self.weights.device),
                root_trans[..., -n:, :].to(self.weights.device),
            )
            acc = skin_acceleration_features(verts, normals)
        return vertex_inputs(
            quats,
            root_trans,
            self.weights,
            self.W,
            None if H is None else H.float(),
            with_pose_derivatives=cfg.with_pose_derivatives,
            with_height_derivatives=cfg.with_height_derivatives,
            pose_history=cfg.pose_history,
            skin_acceleration=acc,
        )

    def forward(
        self, H: torch.Tensor | None, quats: torch.Tensor, root_trans: torch.Tensor
    ) -> torch.Tensor:
        """Z_{t+1} from the history.

        H: (..., T, V) signed heights H_{t-T+1} ... H_t, metres, or None when
            config.with_heights is False.
        quats: (..., T+1, 24, 4) unit local joint rotations p_{t-T+1} ... p_{t+1}.
        root_trans: (..., T+1, 3) root translations, metres.
        Returns Z (..., V, C + extra_channels) float32 in (-1, 1) (the features, then the
        extra channels); all zero before training (the UNet's zero-initialised head).
        """
        x = self.vertex_inputs(H, quats, root_trans)  # (..., V, C_in)
        x_uv = self.uv.splat(x)  # (..., C_in, R, R), Sec. 3.2: "map ... to UV space"
        R = self.config.uv_resolution
        z_uv = self.unet(x_uv.reshape(-1, x_uv.shape[-3], R, R))  # Z_uv
        return self.uv.resample(z_uv).reshape(*x.shape[:-1], self.out_channels)
