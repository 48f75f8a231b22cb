"""G-embed and L-embed: autoregression in a learned latent space (paper Sec. 4.1, Table 1).

The paper's argument for signed heights is that a physically meaningful state generalises
where a learned one overfits. These two baselines carry the state as a latent code instead:

* **G-embed** (after DeepSDF): one global code l_g in R^512 per frame;
* **L-embed**: one local code l_l in R^(16 x 64 x 64) per frame, a small UV map.

Both are built in two phases from the shared parts (`encoding.DynamicFeatureEncoder`'s UV
splatting, UNet and resampling; `decoder.SDFDecoder`):

1. **Auto-decoding.** Every training frame has its own code, a free parameter
   (`EmbeddingAvatar.latents`), learned together with the UNet and the decoder. The
   shape decoder is the full model's encoder with the heights and the pose derivatives
   replaced by the code (the paper: "by replacing H_t, {dH}, {L(dp)} with repeated global
   embeddings", or with l_l bilinearly upsampled into the UV map): its UV input is the
   splatted L(p_{t+1}) and the code. `EmbeddingAvatar.decode`.
2. **Dynamics.** With the codes and the shape decoder frozen, a second network predicts the
   next code from the 3 before it and the poses (`EmbeddingAvatar.next_latent`): for
   G-embed an MLP (three hidden layers of 512, Softplus between them, none after the last)
   of p_{t+1}, the pose derivatives {dp_k} and the three codes; for L-embed a UNet over
   the UV map at the codes' resolution, of L(p_{t+1}), {L(dp_k)} (splatted) and the three
   codes. Trained one step ahead on the learned codes (the mean squared error, L_z).

At test time there are no codes: the history's codes are fitted to the test scans with the
training loss, the shape decoder frozen (`fit_latents`, as the paper optimises the test
sequences' codes with Eq. (3) "such that the baseline methods can use the best possible
history"); then the dynamics run on their own codes (`rollout_latents`).

Departures (the rest as the tutorial's pose-only models): the training loss is the
tutorial's heights objectives (`losses.prior_heights_loss`, `losses.heights_loss`) instead
of Eq. (3), and the decoder has the tutorial's predicted change, whose prior heights sit at
dH from the template, as for the pose-only models; the codes get DeepSDF's zero-mean prior
(L_z = latent_weight mean l^2 during auto-decoding; the paper does not say); the dynamics
are trained on code error alone (the paper does not say on what).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
import torch.nn as nn
import torch.nn.functional as F

from data_synth.skeleton import PARENTS
from geometry3d import check_shape
from minimal_autoavatar.encoding import (
    DynamicFeatureEncoder,
    pose_derivatives,
    pose_features,
    root_velocity,
    to_root_frame,
)
from minimal_autoavatar.losses import heights_loss, prior_heights_loss
from minimal_autoavatar.model import CHANGE_SCALE, AutoAvatar, ModelConfig, Prediction, model_config
from minimal_autoavatar.unet import UNet, UNetConfig
from minimal_autoavatar.uv import UVRasterizer

__all__ = [
    "KINDS",
    "EmbeddingConfig",
    "embedding_config",
    "frame_index",
    "global_pose_vector",
    "ShapeDecoder",
    "EmbeddingAvatar",
    "latent_step_losses",
    "fit_latents",
    "rollout_latents",
]

# kind -> (the Table 1 name, code channels, code resolution (0: one vector))
KINDS = {"global": ("G-embed", 512, 0), "local": ("L-embed", 16, 64)}
LATENT_HISTORY = 3  # codes of previous frames the dynamics take (the paper)


@dataclass(frozen=True)
class EmbeddingConfig(ModelConfig):
    """A `model.ModelConfig` (sizes of the shared UNet and decoder, the departures) for G-embed
    or L-embed, with the codes' sizes and the frames that have one.

    kind: "global" or "local" (`KINDS`). latent_channels, latent_resolution: a code is
        (C,) (global) or (C, r, r) (local, r divides the UV resolution).
    train_clips: ((motion, start, stop), ...) the training clips; every frame of them has a
        code (`frame_index`). The encoder config's ``history`` is the codes the dynamics take
        (3) and its pose switches are the dynamics' pose inputs.
    dynamics_hidden: G-embed's MLP width (paper: 512).
    latent_weight: the weight of the codes' zero-mean prior while auto-decoding.
    latent_lr_scale: the codes' learning rate over the stage's (each code is seen once in
        840 iterations on the tutorial data, the network at every one).
    """

    kind: str = "global"
    latent_channels: int = 512
    latent_resolution: int = 0
    train_clips: tuple[tuple[str, int, int], ...] = ()
    dynamics_hidden: int = 512
    latent_weight: float = 1e-4
    latent_lr_scale: float = 10.0

    def __post_init__(self):
        super().__post_init__()
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {list(KINDS)}, got {self.kind!r}.")
        e = self.encoder
        if e.with_heights or e.history != LATENT_HISTORY:
            raise ValueError(
                f"an embedding model's encoder config is pose-only with history = "
                f"{LATENT_HISTORY} (the codes the dynamics take), got with_heights="
                f"{e.with_heights}, history={e.history} (use `embedding_config`)."
            )
        if not self.predict_change:
            raise ValueError(
                "an embedding model's decoder sits at its predicted change from the template "
                "(the losses train those prior heights): build it with predict_change=True."
            )
        local = self.kind == "local"
        r, step = self.latent_resolution, 2**e.unet_depth
        if self.latent_channels < 1 or (local and (r < step or r % step)) or (local is (r == 0)):
            raise ValueError(
                f"{self.kind} codes need latent_channels >= 1 and latent_resolution "
                + (f"a multiple of 2^unet_depth = {step}" if local else "0")
                + f", got {self.latent_channels}, {r}."
            )
        if not self.train_clips or any(stop - start < 1 for _, start, stop in self.train_clips):
            raise ValueError("train_clips must list the training clips (motion, start, stop).")

    @property
    def variant(self) -> str:
        return KINDS[self.kind][0]

    @property
    def latent_shape(self) -> tuple[int, ...]:
        r = self.latent_resolution
        return (self.latent_channels,) + ((r, r) if r else ())

    @classmethod
    def from_dict(cls, d: dict) -> EmbeddingConfig:
        d = dict(d)
        d["train_clips"] = tuple((m, int(a), int(b)) for m, a, b in d["train_clips"])
        return super().from_dict(d)


def embedding_config(kind: str, clips, size: str = "tutorial", **kwargs) -> EmbeddingConfig:
    """The EmbeddingConfig of ``kind`` ("global" or "local") at a size, its codes at the
    paper's sizes, for the training clips ``clips`` (`data_synth.dataset.Clip`s of one
    subject). kwargs: the departures of `model.model_config` (predict_change, fill_holes)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}.")
    _, channels, resolution = KINDS[kind]
    base = model_config("Pose+dPose", size, history=LATENT_HISTORY, **kwargs)
    return EmbeddingConfig(
        **{f.name: getattr(base, f.name) for f in fields(ModelConfig)},
        kind=kind,
        latent_channels=channels,
        latent_resolution=resolution,
        train_clips=tuple((c.motion, c.start, c.stop) for c in clips),
    )


def frame_index(config: EmbeddingConfig, motion: str, frame: int) -> int:
    """The row of `EmbeddingAvatar.latents` that is the code of ``frame`` of ``motion``."""
    offset = 0
    for m, start, stop in config.train_clips:
        if m == motion and start <= frame < stop:
            return offset + frame - start
        offset += stop - start
    raise ValueError(
        f"frame {frame} of '{motion}' is in no training clip {config.train_clips}: only the "
        "training frames have a learned code (fit one with `fit_latents`)."
    )


def global_pose_vector(quats: torch.Tensor, root_trans: torch.Tensor) -> torch.Tensor:
    """G-embed's pose input, not localized: p_{t+1} of the J - 1 non-root joints and, for
    the T derivatives, dp_k of those joints and the root's dp_k and velocity in the root's
    frame at p_{t+1} (as `encoding.pose_features` has them).

    quats: (..., T+1, J, 4); root_trans: (..., T+1, 3). Returns (..., 4 (J-1) + T (4 J + 3)).
    """
    check_shape("quats", quats, (-1, -1, 4), "Pass poses as (..., T+1, J, 4) quaternions.")
    dp = pose_derivatives(quats)  # (..., T, J, 4)
    root_dp, root_vel = to_root_frame(quats[..., 0, :], dp[..., 0, :], root_velocity(root_trans))
    parts = [quats[..., -1, 1:, :].flatten(-2), dp[..., 1:, :].flatten(-3)]
    return torch.cat(parts + [root_dp.flatten(-2), root_vel.flatten(-2)], dim=-1)


class ShapeDecoder(DynamicFeatureEncoder):
    """Phase 1's code -> per-vertex features Z: the shared encoder whose UV input is the
    splatted L(p_{t+1}) and the code (repeated at every vertex, or upsampled bilinearly)."""

    def __init__(self, config: EmbeddingConfig, template, parents: Sequence[int], extra: int):
        super().__init__(config.encoder, template, parents, extra)
        self.latent_shape = config.latent_shape
        e = config.encoder
        self.unet = UNet(
            UNetConfig(
                in_channels=4 * 24 + config.latent_channels,
                out_channels=self.out_channels,
                depth=e.unet_depth,
                width=e.unet_width,
            )
        )

    def forward(self, latent: torch.Tensor, quats: torch.Tensor, root_trans: torch.Tensor):
        """latent: (B, *latent_shape); quats (B, 24, 4), root_trans (B, 3) the pose p_{t+1}.
        Returns Z (B, V, C + extra) in (-1, 1)."""
        check_shape("latent", latent, self.latent_shape, f"Pass (B, {self.latent_shape}) codes.")
        check_shape("quats", quats, (24, 4), "Pass the (B, 24, 4) pose p_{t+1}.")
        pose = pose_features(quats[:, None].float(), root_trans[:, None].float(), self.weights,
                             self.W, with_derivatives=False)  # fmt: skip
        R = self.config.uv_resolution
        if latent.dim() == 2:  # a global code, repeated at every vertex (then splatted)
            x = torch.cat((pose, latent[:, None, :].expand(-1, pose.shape[1], -1)), dim=-1)
            x_uv = self.uv.splat(x)
        else:  # a local code, upsampled into the UV map
            up = F.interpolate(latent, size=(R, R), mode="bilinear", align_corners=False)
            x_uv = torch.cat((self.uv.splat(pose), up), dim=1)
        return self.uv.resample(self.unet(x_uv))


class EmbeddingAvatar(AutoAvatar):
    """G-embed or L-embed (module docstring). ``decode(latent, quats, trans)`` is a frame's
    SDF (a `model.Prediction`), ``next_latent`` the dynamics. ``latents`` (N, *latent_shape)
    holds the training frames' codes (`frame_index`) once `init_latents` has made them (for
    training: a shipped model has none and fits its codes to the test scans, `fit_latents`).
    """

    def __init__(self, config: EmbeddingConfig, template, parents: Sequence[int] = PARENTS):
        if not isinstance(config, EmbeddingConfig):
            raise TypeError(f"config must be an EmbeddingConfig, got {type(config)}.")
        super().__init__(config, template, parents)
        extra = self.encoder.out_channels - config.encoder.feature_channels
        self.encoder = ShapeDecoder(config, template, parents, extra)
        self.latents = None
        e = config.encoder
        if config.kind == "global":
            d = 4 * 23 + e.history * (4 * 24 + 3) + LATENT_HISTORY * config.latent_channels
            h = config.dynamics_hidden
            self.dynamics = nn.Sequential(
                nn.Linear(d, h), nn.Softplus(), nn.Linear(h, h), nn.Softplus(),
                nn.Linear(h, h), nn.Softplus(), nn.Linear(h, config.latent_channels),
            )  # fmt: skip
        else:
            self.dynamics_uv = UVRasterizer.from_template(template, config.latent_resolution)
            self.dynamics = UNet(
                UNetConfig(
                    in_channels=e.in_channels + LATENT_HISTORY * config.latent_channels,
                    out_channels=config.latent_channels,
                    depth=e.unet_depth,
                    width=e.unet_width,
                )
            )

    def init_latents(self, seed: int = 0) -> None:
        """One code per training frame, drawn from N(0, 0.01^2) (DeepSDF), as ``latents``."""
        c = self.config
        n = sum(stop - start for _, start, stop in c.train_clips)
        g = torch.Generator().manual_seed(seed)
        codes = 0.01 * torch.randn(n, *c.latent_shape, generator=g)
        self.latents = nn.Parameter(codes.to(self.knn_idx.device))

    def predict(self, H, quats, trans, frozen=None):
        raise TypeError(
            f"{self.config.variant} predicts from codes, not heights: use decode(latent, ...) "
            "and next_latent(...), or rollout_latents."
        )

    def decode(self, latent: torch.Tensor, quats: torch.Tensor, trans: torch.Tensor):
        """The SDF of the frames whose codes are ``latent`` (*latent_shape) or (B,
        *latent_shape), posed at quats (24, 4) / (B, 24, 4), trans (3,) / (B, 3)."""
        one = latent.dim() == len(self.config.latent_shape)
        if one:
            latent, quats, trans = latent[None], quats[None], trans[None]
        device = self.knn_idx.device
        Z = self.encoder(latent.to(device), quats.to(device), trans.to(device))
        Z, change = Z[..., :-1], CHANGE_SCALE * Z[..., -1]  # the prior heights: dH alone
        verts, normals = self.body(quats, trans)
        if one:
            Z, change, verts, normals = Z[0], change[0], verts[0], normals[0]
        return Prediction(self.decoder, Z, verts, normals, self.knn_idx, change)

    def next_latent(self, latents: torch.Tensor, quats: torch.Tensor, trans: torch.Tensor):
        """The dynamics: the code of frame t+1 from those of t-2 .. t, latents (3,
        *latent_shape), and the poses quats (4, 24, 4), trans (4, 3) of frames t-2 .. t+1."""
        check_shape("latents", latents, (LATENT_HISTORY, *self.config.latent_shape),
                    f"Pass the codes of the {LATENT_HISTORY} frames before.")  # fmt: skip
        device = self.knn_idx.device
        latents, quats, trans = latents.to(device), quats.to(device).float(), trans.to(device)
        if self.config.kind == "global":
            x = torch.cat((global_pose_vector(quats, trans.float()), latents.flatten()))
            return self.dynamics(x)
        pose = self.encoder.vertex_inputs(None, quats, trans)  # L(p_{t+1}), {L(dp_k)}
        x = torch.cat((self.dynamics_uv.splat(pose), latents.flatten(0, 1)), dim=0)
        return self.dynamics(x[None])[0]


def latent_step_losses(model: EmbeddingAvatar, seq, scan_h, u: int, stage) -> dict:
    """The loss terms of one training iteration of an embedding model at frame u of ``seq``:
    with "latent" in ``stage.losses``, phase 2 (L_z, the dynamics' mean squared error on the
    frozen codes of frames u-3 .. u); otherwise phase 1 (frame u decoded from its own code,
    L_hp and L_hs as the stage asks, and the codes' prior as L_z)."""
    c: EmbeddingConfig = model.config
    if model.latents is None:
        raise ValueError("the model has no training codes: call init_latents() first.")
    terms = {}
    if "latent" in stage.losses:
        rows = [frame_index(c, seq.motion, a) for a in range(u - LATENT_HISTORY, u + 1)]
        codes = model.latents[rows].detach()
        a = slice(u - LATENT_HISTORY, u + 1)
        pred = model.next_latent(codes[:-1], seq.fit_quats[a], seq.fit_trans[a])
        terms["L_z"] = (pred - codes[-1]).square().mean()
        return terms
    code = model.latents[frame_index(c, seq.motion, u)]
    pred = model.decode(code, seq.fit_quats[u], seq.fit_trans[u])
    target = scan_h[u].to(model.knn_idx.device)
    if "prior" in stage.losses:
        terms["L_hp"] = prior_heights_loss(pred, target, c.h_min, c.h_max)
    if "sdf" in stage.losses:
        terms["L_hs"] = heights_loss(pred, target, c.h_min, c.h_max)
    terms["L_z"] = c.latent_weight * code.square().mean()
    return terms


def fit_latents(
    model: EmbeddingAvatar,
    seq,
    scan_h: torch.Tensor,
    frames,
    iterations: int,
    lr: float,
) -> torch.Tensor:
    """The codes of ``frames`` of a test sequence, fitted to its scans' heights ``scan_h``
    (N, V) with the training loss (L_hp + L_hs), the network frozen: ``iterations`` steps
    of Adam at ``lr`` from the codes' prior mean, 0, all frames at once (each step decodes
    every frame: its cost is that of a training iteration per frame; the evaluation's
    choice is `pretrained.CODE_FIT`).
    Returns (len(frames), *latent_shape), detached.
    """
    c: EmbeddingConfig = model.config
    frames = list(frames)
    if iterations < 0 or not lr > 0:
        raise ValueError(f"need iterations >= 0 and lr > 0, got {iterations}, {lr}.")
    device = model.knn_idx.device
    codes = torch.zeros(len(frames), *c.latent_shape, device=device, requires_grad=True)
    opt = torch.optim.Adam([codes], lr=lr)
    q, t = seq.fit_quats[frames], seq.fit_trans[frames]
    targets = scan_h[frames].to(model.knn_idx.device)
    was = [p.requires_grad for p in model.parameters()]
    model.requires_grad_(False)
    try:
        with torch.enable_grad():  # a rollout runs under no_grad
            for _ in range(iterations):
                pred = model.decode(codes, q, t)
                loss = 0.0
                for i in range(len(frames)):
                    one = Prediction(model.decoder, pred.Z[i], pred.verts[i], pred.normals[i],
                                     model.knn_idx, pred.prior_heights[i])  # fmt: skip
                    loss = loss + prior_heights_loss(one, targets[i], c.h_min, c.h_max)
                    loss = loss + heights_loss(one, targets[i], c.h_min, c.h_max)
                opt.zero_grad(set_to_none=True)
                (loss / len(frames)).backward()
                opt.step()
    finally:
        for p, w in zip(model.parameters(), was, strict=True):
            p.requires_grad_(w)
    return codes.detach()


def rollout_latents(
    model: EmbeddingAvatar,
    quats: torch.Tensor,
    trans: torch.Tensor,
    start: int,
    n_steps: int,
    history: torch.Tensor,
) -> torch.Tensor:
    """The autoregression in code space: the codes of frames start .. start + n_steps - 1
    from those of the 3 frames before ``start``, ``history`` (3, *latent_shape)
    (`fit_latents`), each next code from the dynamics fed its own previous ones. Returns
    (n_steps, *latent_shape); ``model.decode(codes[k], quats[start + k], trans[start + k])``
    is frame start + k's SDF."""
    if not LATENT_HISTORY <= start <= quats.shape[0] - n_steps:
        raise ValueError(
            f"need {LATENT_HISTORY} <= start and start + n_steps <= {quats.shape[0]} frames, "
            f"got start={start}, n_steps={n_steps}."
        )
    check_shape("history", history, (LATENT_HISTORY, *model.config.latent_shape),
                "Pass the codes of the 3 frames before start (fit_latents).")  # fmt: skip
    codes, out = history.to(model.knn_idx.device), []
    with torch.no_grad():
        for a in range(start, start + n_steps):
            window = slice(a - LATENT_HISTORY, a + 1)
            out.append(model.next_latent(codes, quats[window], trans[window]))
            codes = torch.cat((codes[1:], out[-1][None]))
    return torch.stack(out)
