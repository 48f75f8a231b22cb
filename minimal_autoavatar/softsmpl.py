"""SoftSMPL, the registration-based system of the paper's Fig. 7 (Santesteban et al. 2020, [44]).

AutoAvatar learns from raw scans. SoftSMPL learns from *registrations*: the template mesh
fitted to every scan, vertex for vertex, which a real capture gives only after a non-rigid
registration of the scans (DFaust ships them; "accurate surface registration ... remains
non-trivial", the paper says, and AutoAvatar does without it). The synthetic world has them
for free: the true surface in template topology (`data_synth.dataset.Dataset.true_surface`),
the subject's own surface posed with the *true* pose, with its soft-tissue motion.

What a registration buys is a target per vertex, and a pose of its own: a body model fitted
to a registration, whose vertices correspond to the model's, recovers the pose far better
than a fit to a raw scan, so the registration can be carried back to the rest pose with it
(`registration_offsets`), and what remains, the offsets the network learns, is the
subject's shape and its soft tissue alone. Here that pose is the true one. Unposed with the
pose fitted to the scan instead (``SoftSmplConfig.targets = "fitted"``), the offsets also
hold the fitting error of every training frame, which the GRU learns for the training
poses and predicts on every other motion: canonicalisation with a fitted pose puts the
fitting error into the canonical shape (the paper's point against SNARF, measured in
benchmarks/RESULTS.md, "What SoftSMPL's registrations buy").

The model: a recurrent network over the history of fitted poses predicts per-vertex offsets
of the rest template, and linear blend skinning with the frame's fitted pose carries the
offset template to the posed mesh,

    x_v = sum_j w_vj (R_j (v_v + d_v) + t_j) = LBS(v_v) + (sum_j w_vj R_j) d_v,

d (V, 3) = mean + B z, z (K,) a code in a learned linear subspace B (K, V, 3) of the
offsets, read off the GRU's last state by a linear layer (zero-initialised: the untrained
model is the posed template). Per frame the GRU sees the pose as PoseTCN's TCN sees it at
a vertex that every joint moves (`posetcn.tcn_inputs` with unit weights: every joint's
local rotation, the root in its own frame, and the root's rotation and position relative
to the last frame's root), so a sequence is told apart by how the body moves, not where.

Three departures from SoftSMPL, for the size of this world: the subspace is linear and
learned with the network (SoftSMPL's is a nonlinear autoencoder trained first on the
offsets); the GRU runs over a window of the last ``frames`` poses from a zero state at
every frame (SoftSMPL carries the state through a whole sequence; the window is PoseTCN's
16 frames, about half a second, longer than the soft tissue of this world remembers); and
the static pose-dependent part (SMPL's pose blend shapes) is not a separate term: the
mean and the code of a still pose carry it. There is no body shape input: the model is of
one subject, as every model here.

Training: the mean squared distance from the predicted rest offsets to the registration's,
frame by frame (`registration_loss`; the ``"registration"`` loss of `train.StageConfig`).
The GRU sees the fitted poses, in training as at test time: the pose of the registration
only unposes the targets. Evaluation: the predicted mesh is measured as the template
references are, by the same metrics (`evaluate.rollout_predictor`): the scan's distance to
it, its inside by `metrics.inside_closed_mesh`, and its heights along the fitted template's
normals by ray casting (`observer.signed_heights_from_mesh`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn

from data_synth.body import Template, pose_template, skinning_transforms
from data_synth.skeleton import NUM_JOINTS
from geometry3d import check_shape
from minimal_autoavatar.observer import H_MAX, H_MIN, signed_heights_from_mesh
from minimal_autoavatar.posetcn import TCN_FRAMES, frame_channels, tcn_inputs

__all__ = [
    "TARGETS",
    "SoftSmplConfig",
    "MeshPrediction",
    "SoftSmplAvatar",
    "pose_sequence",
    "unpose",
    "registration_offsets",
    "registration_loss",
]

# the poses a registration can be unposed with (`SoftSmplConfig.targets`)
TARGETS = ("registration", "fitted")


@dataclass(frozen=True)
class SoftSmplConfig:
    """Everything that shapes a `SoftSmplAvatar` besides its template.

    frames: the poses the GRU runs over, the last one the predicted frame's (PoseTCN's 16).
    hidden, layers: the GRU's state size and depth. subspace: K, the dimension of the
    offsets' learned subspace. targets: the pose a registration is unposed with into the
    offsets the model learns (`registration_offsets`): "registration", its own (module
    docstring), or "fitted", the pose fitted to the frame's scan, which puts the body
    model's fitting error into the targets (benchmarks/RESULTS.md, "What SoftSMPL's
    registrations buy"). h_min, h_max: the range of the heights read off the predicted mesh
    (`model.ModelConfig`'s).
    """

    frames: int = TCN_FRAMES
    hidden: int = 256
    layers: int = 1
    subspace: int = 32
    targets: str = "registration"
    h_min: float = H_MIN
    h_max: float = H_MAX

    def __post_init__(self):
        for name in ("frames", "hidden", "layers", "subspace"):
            if getattr(self, name) < 1:
                raise ValueError(f"SoftSmplConfig.{name} must be >= 1, got {getattr(self, name)}.")
        if self.targets not in TARGETS:
            raise ValueError(
                f"SoftSmplConfig.targets must be one of {TARGETS}, got {self.targets!r}."
            )
        if not self.h_min < 0 < self.h_max:
            raise ValueError(f"need h_min < 0 < h_max, got [{self.h_min}, {self.h_max}].")

    # a pose-only model of meshes, with nothing of the autoregression's switches
    predict_change = False
    fill_holes = False
    feed_back_prior = False

    @property
    def variant(self) -> str:
        return "SoftSMPL"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SoftSmplConfig:
        return cls(**d)


@dataclass
class MeshPrediction:
    """A predicted surface given as a mesh in the template's topology: mesh_verts (V, 3)
    metres with the template's faces (F, 3), the fitted template posed at the frame (verts,
    normals (V, 3)), whose normals the heights are measured along, and the rest offsets
    (V, 3) that the mesh is the skinning of."""

    mesh_verts: torch.Tensor
    faces: torch.Tensor
    verts: torch.Tensor
    normals: torch.Tensor
    offsets: torch.Tensor

    def numpy(self):
        """(verts (V, 3) float64, faces (F, 3)) as numpy arrays, detached, on the CPU."""
        v = self.mesh_verts.detach().cpu().double().numpy()
        return v, self.faces.cpu().numpy()


def pose_sequence(quats: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """The GRU's input (..., F, 4 J + 7) of F frames of poses quats (..., F, J, 4), trans
    (..., F, 3): per frame every joint's local rotation (the root's the identity) and the
    root's rotation and position relative to the last frame's root (module docstring)."""
    ones = torch.ones(1, NUM_JOINTS, dtype=quats.dtype, device=quats.device)
    eye = torch.eye(NUM_JOINTS, dtype=quats.dtype, device=quats.device)
    return tcn_inputs(quats, trans, ones, eye)[..., 0, :, :]


class SoftSmplAvatar(nn.Module):
    """SoftSMPL (Fig. 7; a row of Table 1 here) as a pose-only model: ``predict(None, quats,
    trans)`` with the last ``config.frames`` poses (quats (F, 24, 4), trans (F, 3)) gives the
    frame's mesh (`MeshPrediction`), and `heights_from_prediction` its heights."""

    uses_heights = False

    def __init__(self, config: SoftSmplConfig, template: Template):
        super().__init__()
        if not isinstance(config, SoftSmplConfig):
            raise TypeError(f"config must be a SoftSmplConfig, got {type(config)}.")
        self.config, self.template = config, template
        self.history = config.frames - 1
        V, K = template.num_verts, config.subspace
        self.gru = nn.GRU(frame_channels(NUM_JOINTS), config.hidden, config.layers,
                          batch_first=True)  # fmt: skip
        self.to_code = nn.Linear(config.hidden, K)
        nn.init.zeros_(self.to_code.weight)
        nn.init.zeros_(self.to_code.bias)
        # the subspace starts random (a zero one would get no gradient), the mean at zero
        self.basis = nn.Parameter(1e-3 * torch.randn(K, V, 3))
        self.mean = nn.Parameter(torch.zeros(V, 3))
        # the device the model is on (the other models' convention)
        self.register_buffer("knn_idx", template.knn_idx.clone(), persistent=False)
        self.register_buffer("faces", template.faces.clone(), persistent=False)

    def rest_offsets(self, quats: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
        """(V, 3) metres: the offsets d of the rest template at the last of the frames."""
        x = pose_sequence(quats, trans)[None]  # (1, F, C)
        _, state = self.gru(x)
        code = self.to_code(state[-1, 0])  # (K,)
        return self.mean + torch.einsum("k,kvc->vc", code, self.basis)

    def predict(self, H, quats: torch.Tensor, trans: torch.Tensor, frozen=None):
        """The mesh of the last frame of quats (F, 24, 4), trans (F, 3), F = config.frames.
        H must be None (a pose-only model); frozen is ignored (no features to freeze)."""
        if H is not None:
            raise ValueError("a SoftSMPL model is pose-only: pass H=None.")
        F = self.config.frames
        if quats.dim() != 3 or trans.dim() != 2:
            raise ValueError(
                f"quats and trans must be one window of poses, (F, 24, 4) and (F, 3) with "
                f"F = {F}, got {tuple(quats.shape)} and {tuple(trans.shape)}."
            )
        check_shape("quats", quats, (F, NUM_JOINTS, 4), f"Pass the last {F} poses (F, 24, 4).")
        check_shape("trans", trans, (F, 3), f"Pass the last {F} root translations (F, 3).")
        device = self.knn_idx.device
        q, t = quats.to(device).float(), trans.to(device).float()
        d = self.rest_offsets(q, t)
        verts, normals = pose_template(self.template, q[-1], t[-1])
        rot, _ = _blended(self.template, q[-1], t[-1])
        mesh = verts + (rot @ d[:, :, None]).squeeze(-1)
        return MeshPrediction(mesh, self.faces, verts, normals, d)

    def heights_from_prediction(self, prediction: MeshPrediction) -> torch.Tensor:
        """(V,) metres: the predicted mesh's heights along the posed template's normals (its
        first crossing, `observer.signed_heights_from_mesh`)."""
        c = self.config
        v, f = prediction.numpy()
        return signed_heights_from_mesh(
            v, f, prediction.verts.detach().cpu(), prediction.normals.detach().cpu(),
            h_min=c.h_min, h_max=c.h_max, window=0.0,
        )  # fmt: skip

    next_heights = heights_from_prediction


def _blended(template: Template, quats: torch.Tensor, trans: torch.Tensor):
    """Each vertex's blended transform of linear blend skinning, (rot (..., V, 3, 3), trans
    (..., V, 3)): vertex v at rest point x goes to rot[v] @ x + trans[v]."""
    rot, t = skinning_transforms(template, quats, trans)
    w = template.weights.to(rot)
    return torch.einsum("vj,...jab->...vab", w, rot), torch.einsum("vj,...ja->...va", w, t)


def unpose(template: Template, verts: torch.Tensor, quats: torch.Tensor, trans: torch.Tensor):
    """Points (..., V, 3) in the template's topology, posed by quats (..., 24, 4), trans
    (..., 3), carried back to the rest pose by the inverse of each vertex's blended
    transform: `data_synth.body.pose_template` of the result is ``verts`` again."""
    check_shape("verts", verts, (template.num_verts, 3), "One point per template vertex.")
    rot, t = _blended(template, quats.to(verts), trans.to(verts))
    return torch.linalg.solve(rot, (verts - t)[..., None]).squeeze(-1)


def registration_offsets(
    template: Template, registrations: torch.Tensor, quats: torch.Tensor, trans: torch.Tensor
) -> torch.Tensor:
    """(..., V, 3) metres: registrations (..., V, 3) unposed with the pose quats (..., 24, 4),
    trans (..., 3) (`unpose`), minus the rest template: the offsets a SoftSMPL model learns,
    whose skinning with that pose is the registration."""
    return unpose(template, registrations, quats, trans) - template.verts.to(registrations)


def registration_loss(prediction: MeshPrediction, target: torch.Tensor) -> torch.Tensor:
    """The mean over the vertices of the squared distance (m^2) from the predicted rest
    offsets to the target's (V, 3) metres (`registration_offsets` of the frame)."""
    check_shape(
        "target", target, tuple(prediction.offsets.shape),
        "Pass the frame's registration offsets, one per template vertex (V, 3).",
    )  # fmt: skip
    diff = prediction.offsets - target.to(prediction.offsets)
    return (diff * diff).sum(-1).mean()
