"""PoseTCN, the pose-only baseline of Table 1 with a long pose history (paper Sec. 4.1).

The paper: "we use a TCN that takes as input the sequence of poses with the length of 16. We
first compute localized pose parameters, as in our method, for each frame and apply the TCN
to obtain 64-dim features for each SMPL vertex. The features are then fed into the UNet and
SDF decoders identical to our method."

So a PoseTCN model is the pose-only `model.AutoAvatar` with one piece swapped: its encoder's
per-vertex input channels are not the localized pose (and derivatives) of the last frames but
the output of a temporal convolution over the localized poses of the last F = 16 frames
p_{t-14} .. p_{t+1}; the UV splatting, the UNet, the resampling at the vertices and the
decoder are the shared ones (`encoding.DynamicFeatureEncoder`, `decoder.SDFDecoder`).

Per frame k the TCN sees, at every vertex, L(p_k) (`encoding.pose_features` of that frame
alone: 4 J channels, the root's column the identity) and the root's rotation and position
relative to the root at p_{t+1}, in that root's frame (7 channels, the same at every
vertex). The paper's localized pose of a single frame drops the root, so a sequence of them
cannot tell a body standing still from one running or jumping; the relative root trajectory
keeps the whole input unchanged under a rigid motion of the sequence, like the root
derivatives of the full model (`encoding.to_root_frame`). This choice is not in the paper.

The TCN: causal 1-d convolutions of kernel 2 over time, dilations 1, 2, 4, 8 (the receptive
field is the 16 frames), Softplus between them, the same weights at every vertex (the
vertices are the batch). Bai et al. 2018 (the paper's [17]) add residual blocks and dropout;
four layers suffice for 16 frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
import torch.nn as nn

from data_synth.skeleton import PARENTS
from geometry3d import check_shape, quat_conjugate, quat_mul, quat_normalize, quat_rotate
from minimal_autoavatar.encoding import DynamicFeatureEncoder, EncoderConfig, pose_features
from minimal_autoavatar.model import AutoAvatar, ModelConfig, model_config
from minimal_autoavatar.unet import UNet, UNetConfig

__all__ = [
    "TCN_FRAMES",
    "PoseTCNConfig",
    "posetcn_config",
    "frame_channels",
    "tcn_inputs",
    "TemporalConv",
    "PoseTCNEncoder",
    "PoseTCNAvatar",
]

TCN_FRAMES = 16  # the paper's sequence of poses


@dataclass(frozen=True)
class PoseTCNConfig(ModelConfig):
    """A `model.ModelConfig` (the UNet's and decoder's sizes, the departures) for a PoseTCN
    model, with the temporal convolution's sizes.

    The encoder config must be pose-only (``with_heights=False``) with ``history`` =
    tcn_frames - 1 (the model takes T + 1 = tcn_frames poses). tcn_channels: the features per
    vertex the TCN gives the UNet (paper: 64). tcn_hidden: the width of its hidden layers.
    """

    tcn_frames: int = TCN_FRAMES
    tcn_channels: int = 64
    tcn_hidden: int = 64

    def __post_init__(self):
        super().__post_init__()
        e = self.encoder
        if e.with_heights or e.history != self.tcn_frames - 1:
            raise ValueError(
                f"a PoseTCN model is pose-only and takes tcn_frames = {self.tcn_frames} "
                f"poses: its encoder config needs with_heights=False and history = "
                f"{self.tcn_frames - 1}, got with_heights={e.with_heights}, "
                f"history={e.history} (use `posetcn_config`)."
            )
        if self.tcn_frames & (self.tcn_frames - 1) or self.tcn_frames < 2:
            raise ValueError(
                f"tcn_frames must be a power of two >= 2 (the dilations double), got "
                f"{self.tcn_frames}."
            )
        if self.tcn_channels < 1 or self.tcn_hidden < 1:
            raise ValueError(
                f"tcn_channels and tcn_hidden must be >= 1, got {self.tcn_channels}, "
                f"{self.tcn_hidden}."
            )

    @property
    def variant(self) -> str:
        return "PoseTCN"


def posetcn_config(size: str = "tutorial", frames: int = TCN_FRAMES, **kwargs) -> PoseTCNConfig:
    """The PoseTCNConfig at a size ("paper" or "tutorial") taking ``frames`` poses; kwargs:
    the departures of `model.model_config` (predict_change, fill_holes, template_prior) or
    encoder fields."""
    base = model_config("Pose", size, history=frames - 1, **kwargs)
    return PoseTCNConfig(
        **{f.name: getattr(base, f.name) for f in fields(ModelConfig)}, tcn_frames=frames
    )


def frame_channels(num_joints: int = 24) -> int:
    """Channels per frame of `tcn_inputs`: L(p_k) (4 J) and the relative root (4 + 3)."""
    return 4 * num_joints + 7


def tcn_inputs(
    quats: torch.Tensor, root_trans: torch.Tensor, weights: torch.Tensor, W: torch.Tensor
) -> torch.Tensor:
    """The per-vertex, per-frame inputs of the TCN (module docstring).

    quats: (..., F, J, 4) unit local joint rotations p_{t-F+2} .. p_{t+1}; root_trans:
    (..., F, 3) metres; weights (V, J), W (J, J) as in `encoding.pose_features`.
    Returns (..., V, F, 4 J + 7): per frame L(p_k), then the root's rotation (w >= 0) and
    position relative to the root at p_{t+1}, in its frame.
    """
    check_shape("quats", quats, (-1, -1, 4), "Pass poses as (..., F, J, 4) quaternions.")
    check_shape("root_trans", root_trans, (-1, 3), "Pass (..., F, 3) metres.")
    # every frame alone (T = 0): L(p_k) with its root in its own frame
    local = pose_features(quats[..., None, :, :], root_trans[..., None, :], weights, W, False)
    last = quat_conjugate(quats[..., -1:, 0, :])  # the root at p_{t+1}, inverted
    rot = quat_normalize(quat_mul(last, quats[..., 0, :]))  # (..., F, 4)
    rot = torch.where(rot[..., :1] < 0, -rot, rot)
    pos = quat_rotate(last, root_trans - root_trans[..., -1:, :])  # (..., F, 3)
    root = torch.cat((rot, pos), dim=-1)  # (..., F, 7)
    V = weights.shape[0]
    root = root[..., None, :, :].expand(*root.shape[:-2], V, *root.shape[-2:])
    return torch.cat((local.movedim(-3, -2), root), dim=-1)


class TemporalConv(nn.Module):
    """A causal dilated convolution over F frames: (B, F, C_in) -> (B, C_out), kernel 2,
    dilations 1, 2, .., F/2 (log2 F layers, the receptive field exactly the F frames),
    Softplus between the layers."""

    def __init__(self, frames: int, in_channels: int, hidden: int, out_channels: int):
        super().__init__()
        layers, c, d = [], in_channels, 1
        while d < frames:
            last = 2 * d == frames
            layers.append(nn.Conv1d(c, out_channels if last else hidden, 2, dilation=d))
            if not last:
                layers.append(nn.Softplus())
            c, d = hidden, 2 * d
        self.frames = frames
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_shape("x", x, (self.frames, -1), f"Pass (B, {self.frames}, C) frames.")
        return self.net(x.movedim(-1, -2)).squeeze(-1)


class PoseTCNEncoder(DynamicFeatureEncoder):
    """The shared encoder (UV splatting, UNet, resampling) whose per-vertex input channels
    are the TCN's features of the last tcn_frames localized poses (`tcn_inputs`)."""

    def __init__(
        self,
        config: PoseTCNConfig,
        template,
        parents: Sequence[int] = PARENTS,
        extra_channels: int = 0,
    ):
        super().__init__(config.encoder, template, parents, extra_channels)
        e: EncoderConfig = config.encoder
        self.tcn = TemporalConv(
            config.tcn_frames, frame_channels(), config.tcn_hidden, config.tcn_channels
        )
        # the UNet takes the TCN's features instead of the splatted pose channels
        self.unet = UNet(
            UNetConfig(
                in_channels=config.tcn_channels,
                out_channels=self.out_channels,
                depth=e.unet_depth,
                width=e.unet_width,
            )
        )

    def vertex_inputs(
        self, H: torch.Tensor | None, quats: torch.Tensor, root_trans: torch.Tensor
    ) -> torch.Tensor:
        """The TCN's features (..., V, tcn_channels) of the F poses quats (..., F, 24, 4),
        root_trans (..., F, 3); H must be None (a pose-only model)."""
        if H is not None:
            raise ValueError("a PoseTCN model is pose-only: pass H=None.")
        F = self.tcn.frames
        check_shape("quats", quats, (F, 24, 4), f"Pass the F = {F} poses p_{{t-F+2..t+1}}.")
        check_shape("root_trans", root_trans, (F, 3), f"Pass (..., {F}, 3) metres.")
        x = tcn_inputs(quats.float(), root_trans.float(), self.weights, self.W)
        return self.tcn(x.reshape(-1, *x.shape[-2:])).reshape(*x.shape[:-2], -1)


class PoseTCNAvatar(AutoAvatar):
    """`model.AutoAvatar` with the PoseTCN encoder: ``predict(None, quats, trans)`` with the
    last tcn_frames poses; everything else (decoder, heights, meshing) as the pose-only
    models."""

    def __init__(self, config: PoseTCNConfig, template, parents: Sequence[int] = PARENTS):
        if not isinstance(config, PoseTCNConfig):
            raise TypeError(f"config must be a PoseTCNConfig, got {type(config)}.")
        super().__init__(config, template, parents)
        extra = self.encoder.out_channels - config.encoder.feature_channels
        self.encoder = PoseTCNEncoder(config, template, parents, extra)
