"""SNARF's forward skinning and its root finding (Chen et al. 2021, the paper's [9]).

SNARF keeps the body in a canonical pose: a surface f_c(x_c) there, and a *forward*
skinning field w(x_c), weights over the J bones at every canonical point, which poses it:

    x_d = d(x_c) = sum_j w_j(x_c) (R_j x_c + t_j)        (R_j, t_j: bone j's transform)

A posed query x_d has no closed-form canonical point: SNARF finds the canonical
correspondences, the roots of g(x_c) = d(x_c) - x_d, by Broyden's method, started from one
guess per bone of a few bones (x_c = B_i^{-1} x_d, the query moved rigidly back with bone
i), and keeps the roots that converged. The surface value of the query is then that of
its best valid root (`correspondences` returns all of them; picking is the caller's).

Gradients do not go through the iterations: the root x* is found without them and then
corrected once, x = x* - J^{-1} g(x*), with J = dd/dx_c at x* detached. The value is
x* (g(x*) = 0), and the derivatives are those of the implicit function theorem,
dx/dtheta = -J^{-1} dg/dtheta for the field's parameters and the bones, dx/dx_d = J^{-1}:
what SNARF's released code does (Broyden without gradients, then the correction step).

Here the skinning field is a voxel grid of logits over the canonical body's box, trilinearly
interpolated and passed through a softmax (`SkinningField`), as Fast-SNARF precomputes it,
initialised from the template's skinning weights; a point outside the box gets the weights
of the box's border, and its roots are never valid.

The model (`SnarfAvatar`, Table 1's SNARF row, a pose-only model): the canonical surface is
an MLP of the canonical point and of the pose (SNARF conditions its shape on the pose, the
local rotations of every joint but the root through a linear layer to a few channels),
added to the template prior in the rest pose (`decoder.template_prior` on the rest
template: the network starts from the body, as the tutorial's decoders do); a posed query's
value is that of its valid root with the lowest value (the surface that claims it); a query
with no valid root is outside the body, as SNARF takes it: the absolute value at the root
with the smallest residual (the guess of that root's bone), positive, with the canonical
surface's gradient. Trained with the same losses on
the same raw scans and fitted poses as the other models (`train.CONFIGS`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.spatial import cKDTree

from data_synth.body import Template, pose_template, skinning_transforms
from data_synth.skeleton import JOINT_INDEX, NUM_JOINTS
from geometry3d import check_shape
from minimal_autoavatar.decoder import positional_encoding, template_prior
from minimal_autoavatar.observer import H_MAX, H_MIN, signed_heights

__all__ = [
    "INIT_BONES",
    "SkinningField",
    "skin",
    "skinning_jacobian",
    "rigid_guesses",
    "broyden",
    "Correspondences",
    "correspondences",
    "attach",
    "distinct_roots",
    "SnarfConfig",
    "CanonicalSDF",
    "SnarfPrediction",
    "SnarfAvatar",
]

# the bones whose inverse transforms give the initial guesses (SNARF: 9 of SMPL's 24, the
# pelvis and the bones of the limbs that move most)
INIT_BONES: tuple[int, ...] = tuple(
    JOINT_INDEX[n]
    for n in (
        "pelvis", "left_hip", "right_hip", "left_knee", "right_knee",
        "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    )
)  # fmt: skip


class SkinningField(nn.Module):
    """w(x_c): skinning weights over the J bones at canonical points, from a grid of logits.

    template: the body whose rest pose is the canonical space. resolution: grid nodes along
    the longest side of the rest body's box grown by ``margin`` metres (the other sides in
    proportion). The logits start at log(w + 1e-3) of the template's weights averaged over
    the 8 rest vertices nearest each node (inverse-distance weights), so the field starts
    as the template's skinning spread into space; they are a parameter, learned with the
    surface when the model trains.
    """

    def __init__(self, template: Template, resolution: int = 32, margin: float = 0.1):
        super().__init__()
        if resolution < 2:
            raise ValueError(f"resolution must be >= 2 nodes, got {resolution}.")
        rest = template.verts.double()
        lo, hi = rest.min(0).values - margin, rest.max(0).values + margin
        size = hi - lo
        shape = [max(2, round(resolution * float(s / size.max()))) for s in size]
        axes = [torch.linspace(float(lo[i]), float(hi[i]), shape[i]) for i in range(3)]
        nodes = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        dist, idx = cKDTree(rest.numpy()).query(nodes.numpy(), k=8)
        inv = 1.0 / torch.as_tensor(dist).clamp_min(1e-4)
        w = (inv[..., None] * template.weights.double()[torch.as_tensor(idx)]).sum(1)
        w = w / inv.sum(1, keepdim=True)
        logits = torch.log(w + 1e-3).float().reshape(*shape, NUM_JOINTS)
        # grid_sample wants (1, J, D, H, W) with the grid's x along W, y along H, z along D
        self.logits = nn.Parameter(logits.permute(3, 2, 1, 0)[None].contiguous())
        self.register_buffer("lo", lo.float())
        self.register_buffer("hi", hi.float())

    def inside(self, x: torch.Tensor) -> torch.Tensor:
        """(...,) bool: the canonical points x (..., 3) that lie in the grid's box."""
        return ((x >= self.lo) & (x <= self.hi)).all(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Weights (..., J), >= 0, summing to 1, at canonical points x (..., 3) metres.
        Differentiable with respect to x and the logits."""
        check_shape("x", x, (3,), "Pass canonical points (..., 3) in metres.")
        batch = x.shape[:-1]
        u = 2.0 * (x.reshape(1, -1, 1, 1, 3) - self.lo) / (self.hi - self.lo) - 1.0
        logits = self.logits.to(x.dtype)
        out = F.grid_sample(logits, u, mode="bilinear", padding_mode="border", align_corners=True)
        return torch.softmax(out.reshape(NUM_JOINTS, -1).T, dim=-1).reshape(*batch, NUM_JOINTS)


def _check_bones(rot: torch.Tensor, trans: torch.Tensor) -> None:
    check_shape("rot", rot, (NUM_JOINTS, 3, 3), "Pass the bones' rotations (24, 3, 3).")
    check_shape("trans", trans, (NUM_JOINTS, 3), "Pass the bones' translations (24, 3).")
    if rot.dim() != 3 or trans.dim() != 2:
        raise ValueError(
            f"rot and trans are the bones of one pose, (24, 3, 3) and (24, 3) "
            f"(`data_synth.body.skinning_transforms`), got {tuple(rot.shape)} and "
            f"{tuple(trans.shape)}."
        )


def skin(field: SkinningField, x_c: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor):
    """d(x_c) = sum_j w_j(x_c) (R_j x_c + t_j): canonical points (..., 3) posed by the bones
    rot (24, 3, 3), trans (24, 3) of one pose. Returns (..., 3) metres."""
    _check_bones(rot, trans)
    w = field(x_c)  # (..., J)
    rot, trans = rot.to(x_c), trans.to(x_c)
    blended_rot = torch.einsum("...j,jab->...ab", w, rot)
    return (blended_rot @ x_c[..., None]).squeeze(-1) + w @ trans


def skinning_jacobian(
    field: SkinningField, x_c: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor
) -> torch.Tensor:
    """J = dd/dx_c (..., 3, 3) at canonical points (..., 3), detached: the blended rotation
    plus the change of the weights, by autograd (three backward passes)."""
    with torch.enable_grad():
        x = x_c.detach().requires_grad_(True)
        y = skin(field, x, rot.detach(), trans.detach())
        rows = [torch.autograd.grad(y[..., i].sum(), x, retain_graph=i < 2)[0] for i in range(3)]
    return torch.stack(rows, dim=-2)


def rigid_guesses(
    x_d: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor, bones=INIT_BONES
) -> torch.Tensor:
    """The initial guesses (..., K, 3): each posed point x_d (..., 3) moved back by the
    inverse of each of the K ``bones``' rigid transforms, R^T (x_d - t)."""
    _check_bones(rot, trans)
    b = torch.as_tensor(bones, dtype=torch.long, device=rot.device)
    r, t = rot[b].to(x_d), trans[b].to(x_d)  # (K, 3, 3), (K, 3)
    return torch.einsum("kba,...kb->...ka", r, x_d[..., None, :] - t)


def broyden(g, x0: torch.Tensor, J_inv: torch.Tensor, max_steps: int, tol: float):
    """Solve g(x) = 0 for a batch of independent 3-d problems by Broyden's method
    (the "good" update of the inverse Jacobian), without gradients.

    g(x, idx): the residuals (M, 3) of the problems ``idx`` (M,) long (indices into the
    flattened batch) at the points x (M, 3); each problem's residual depends on its own point
    alone. x0: (..., 3) the starting points. J_inv: (..., 3, 3) the inverse Jacobians at x0.
    A problem stops once |g(x)| < tol (metres), and is no longer evaluated, or after
    max_steps steps. Returns (x (..., 3), |g(x)| (...,)).
    """
    with torch.no_grad():
        shape = x0.shape[:-1]
        x, J_inv = x0.reshape(-1, 3).clone(), J_inv.reshape(-1, 3, 3).clone()
        idx = torch.arange(x.shape[0], device=x.device)
        gx = g(x, idx)
        residual = gx.norm(dim=-1)
        for _ in range(max_steps):
            active = idx[residual[idx] >= tol]  # the problems still open
            if active.numel() == 0:
                break
            if active.numel() < idx.numel():
                keep = residual[idx] >= tol
                gx, idx = gx[keep], active
            Ji = J_inv[idx]
            dx = -(Ji @ gx[..., None]).squeeze(-1)
            x[idx] += dx
            g_new = g(x[idx], idx)
            dg = g_new - gx
            Jdg = (Ji @ dg[..., None]).squeeze(-1)
            dxJ = (dx[..., None, :] @ Ji).squeeze(-2)  # dx^T J_inv
            denom = (dxJ * dg).sum(-1)
            ok = denom.abs() > 1e-20
            scale = torch.where(ok, 1.0 / torch.where(ok, denom, 1.0), 0.0)
            J_inv[idx] = Ji + scale[:, None, None] * (dx - Jdg)[:, :, None] * dxJ[:, None, :]
            gx = g_new
            residual[idx] = gx.norm(dim=-1)
        return x.reshape(*shape, 3), residual.reshape(shape)


@dataclass
class Correspondences:
    """The canonical correspondences of posed points (`correspondences`), without gradients.

    x_c: (..., N, K, 3) one root per initial guess, metres; where the search did not
        converge, the guess itself (the query moved back rigidly by its bone).
    valid: (..., N, K) bool, the roots that converged (|d(x_c) - x_d| < tol) inside the
        field's box.
    residual: (..., N, K) metres, |d(x_c) - x_d| after the last step.
    """

    x_c: torch.Tensor
    valid: torch.Tensor
    residual: torch.Tensor


def correspondences(
    field: SkinningField,
    x_d: torch.Tensor,
    rot: torch.Tensor,
    trans: torch.Tensor,
    bones=INIT_BONES,
    max_steps: int = 10,
    tol: float = 1e-5,
) -> Correspondences:
    """The canonical points x_c with d(x_c) = x_d, one search per initial guess (module
    docstring): Broyden from each of ``bones``' rigid guesses (its inverse Jacobian started
    at the inverse of that bone's rotation), at most max_steps steps to a residual below tol
    metres. No gradients: `attach` gives a root its derivatives.

    x_d: (N, 3) posed points, metres. rot (24, 3, 3), trans (24, 3): the bones of their pose
    (`data_synth.body.skinning_transforms`). Returns `Correspondences` with K = len(bones).
    """
    check_shape("x_d", x_d, (3,), "Pass posed points (N, 3) in metres.")
    _check_bones(rot, trans)
    if max_steps < 0 or not tol > 0:
        raise ValueError(f"need max_steps >= 0 and tol > 0, got {max_steps} and {tol}.")
    with torch.no_grad():
        x0 = rigid_guesses(x_d, rot, trans, bones)  # (..., N, K, 3)
        target = x_d[..., None, :]
        # the Jacobian of a rigid guess is its bone's rotation (the weights' change left out)
        b = torch.as_tensor(bones, dtype=torch.long, device=rot.device)
        J_inv0 = rot[b].transpose(-1, -2).to(x0).expand(*x0.shape, 3)
        target = target.expand_as(x0).reshape(-1, 3)
        root, residual = broyden(
            lambda x, i: skin(field, x, rot, trans) - target[i], x0, J_inv0, max_steps, tol
        )
        valid = (residual < tol) & field.inside(root)
        return Correspondences(torch.where(valid[..., None], root, x0), valid, residual)


def attach(
    field: SkinningField,
    x_c: torch.Tensor,
    valid: torch.Tensor,
    bone: torch.Tensor,
    x_d: torch.Tensor,
    rot: torch.Tensor,
    trans: torch.Tensor,
) -> torch.Tensor:
    """The canonical points x_c (..., 3) of the posed points x_d (..., 3), found without
    gradients (`correspondences`), with their derivatives: a valid root (``valid`` (...,))
    through one correction step with the detached inverse Jacobian there, x_c - J^{-1}
    (d(x_c) - x_d), whose value is the root and whose derivatives are the implicit function
    theorem's, with respect to x_d, the bones and the field; an invalid one as the rigid
    guess of its ``bone`` (...,) long, R^T (x_d - t), whose Jacobian is a rotation, so that a
    query no root explains (far from the body, or where the field folds) keeps the canonical
    surface's gradient instead of one blown up by a nearly singular J."""
    r, t = rot[bone].to(x_d), trans[bone].to(x_d)
    out = (r.transpose(-1, -2) @ (x_d - t)[..., None])[..., 0]  # the rigid guesses
    # the correction on the valid roots alone: an invalid root's J may be singular, and its
    # inverse would put NaN into the gradients even where it is not used
    root = x_c.detach()[valid]
    J_inv = torch.linalg.inv(skinning_jacobian(field, root, rot, trans))
    step = (J_inv @ (skin(field, root, rot, trans) - x_d[valid])[..., None])[..., 0]
    out = out.clone()
    out[valid] = root - step
    return out


# ------------------------------------------------------------------------------ the model


@dataclass(frozen=True)
class SnarfConfig:
    """Everything that shapes a `SnarfAvatar` besides its template.

    grid: the skinning field's nodes along the canonical box's longest side (`SkinningField`).
    hidden, layers: the canonical SDF's MLP (``layers`` hidden layers of ``hidden``, Softplus
        of ``softplus_beta``, weight norm, as the decoder's). pos_freqs: frequencies of the
        positional encoding of each canonical coordinate (`decoder.positional_encoding`).
    pose_channels: the pose code's channels (a linear map of the 23 non-root local rotations).
    prior_k: the rest template's vertices whose tangent planes the template prior averages.
    bones, max_steps, tol: the root finding (`correspondences`): SNARF's 9 initial guesses
        and 20 steps, which find the value that all 24 bones and 50 steps find for about
        98 % of a training step's queries (benchmarks/results/snarf_cost.md).
    h_min, h_max, height_samples, height_iters: the observer-point search on the predicted
        surface, as `model.ModelConfig`.
    """

    grid: int = 32
    hidden: int = 128
    layers: int = 3
    pos_freqs: int = 4
    pose_channels: int = 8
    softplus_beta: float = 100.0
    prior_k: int = 6
    bones: tuple[int, ...] = INIT_BONES
    max_steps: int = 20
    tol: float = 1e-5
    h_min: float = H_MIN
    h_max: float = H_MAX
    height_samples: int = 6
    height_iters: int = 3

    def __post_init__(self):
        object.__setattr__(self, "bones", tuple(int(b) for b in self.bones))
        for name in ("grid", "hidden", "layers", "pose_channels", "prior_k"):
            if getattr(self, name) < 1:
                raise ValueError(f"SnarfConfig.{name} must be >= 1, got {getattr(self, name)}.")
        if not self.bones or any(not 0 <= b < NUM_JOINTS for b in self.bones):
            raise ValueError(
                f"SnarfConfig.bones must be joint indices in [0, {NUM_JOINTS}), at least one "
                f"(the initial guesses of the root finding), got {self.bones}."
            )
        if self.max_steps < 1 or not self.tol > 0 or self.pos_freqs < 0:
            raise ValueError(
                f"SnarfConfig needs max_steps >= 1, tol > 0 and pos_freqs >= 0, got "
                f"{self.max_steps}, {self.tol} and {self.pos_freqs}."
            )
        if not self.h_min < 0 < self.h_max:
            raise ValueError(f"need h_min < 0 < h_max, got [{self.h_min}, {self.h_max}].")

    # a pose-only model of one frame's pose, with nothing of the autoregression's switches
    predict_change = False
    fill_holes = False
    feed_back_prior = False

    @property
    def variant(self) -> str:
        return "SNARF"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SnarfConfig:
        return cls(**{**d, "bones": tuple(d["bones"])})


class CanonicalSDF(nn.Module):
    """f_c(x_c, theta): the template prior in the rest pose plus an MLP of the canonical point
    (positionally encoded, relative to the rest pelvis) and the pose code; the MLP's last
    layer starts at zero, so f_c starts as the rest template's signed distance."""

    def __init__(self, config: SnarfConfig, template: Template):
        super().__init__()
        self.config = config
        self.register_buffer("rest_verts", template.verts.clone(), persistent=False)
        self.register_buffer("rest_normals", template.rest_normals.clone(), persistent=False)
        self.register_buffer("center", template.rest_joints[0].clone(), persistent=False)
        n_in = 3 * (1 + 2 * config.pos_freqs) + config.pose_channels
        layers, c = [], n_in
        for _ in range(config.layers):
            layers += [nn.utils.parametrizations.weight_norm(nn.Linear(c, config.hidden))]
            layers += [nn.Softplus(beta=config.softplus_beta)]
            c = config.hidden
        last = nn.Linear(c, 1)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.mlp = nn.Sequential(*layers, last)
        self.pose = nn.Linear(4 * (NUM_JOINTS - 1), config.pose_channels)

    def pose_code(self, quats: torch.Tensor) -> torch.Tensor:
        """(pose_channels,) from one pose's local rotations quats (24, 4), the root's left
        out, each quaternion with w >= 0."""
        q = quats[1:].float()
        q = torch.where(q[..., :1] < 0, -q, q)
        return self.pose(q.reshape(-1))

    def forward(self, x_c: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """Values (...,) metres at canonical points x_c (..., 3) for the pose code (C,)."""
        shape = x_c.shape[:-1]
        x = x_c.reshape(-1, 3)
        prior = template_prior(x, self.rest_verts, self.rest_normals, self.config.prior_k)
        pe = positional_encoding(x - self.center, self.config.pos_freqs).reshape(x.shape[0], -1)
        inputs = torch.cat((pe, code.to(x).expand(x.shape[0], -1)), dim=-1)
        return (prior + self.mlp(inputs).squeeze(-1)).reshape(shape)


def distinct_roots(found: Correspondences, tol: float = 1e-4) -> torch.Tensor:
    """(N, K) bool: the roots whose value decides a query: each valid root that no earlier
    guess of the query already reached (within tol metres: searches from different bones
    often converge to the same point), and, for a query without a valid root, the root with
    the smallest residual."""
    x, valid = found.x_c, found.valid
    same = (x[:, :, None] - x[:, None, :]).norm(dim=-1) < tol  # (N, K, K)
    same &= valid[:, :, None] & valid[:, None, :]
    K = valid.shape[-1]
    earlier = torch.ones(K, K, dtype=torch.bool, device=x.device).tril(-1)  # j < k
    keep = valid & ~(same & earlier).any(-1)
    none = ~valid.any(-1)
    best = torch.zeros_like(keep)
    best[none, found.residual[none].argmin(-1)] = True
    return keep | best


class SnarfPrediction:
    """The SDF of one posed frame: ``pred(queries)`` maps (..., N, 3) points to (..., N)
    values, the valid root with the lowest canonical value, or, for a query without a valid
    root (outside the posed body, as SNARF takes it), the absolute value at the root nearest
    to being one (module docstring). Attributes as
    `model.Prediction` where the losses, meshing and the observer search read them:
    ``verts``, ``normals`` (V, 3) the fitted body posed, ``prior_heights`` None."""

    prior_heights = None

    def __init__(self, model: SnarfAvatar, rot, trans, code, verts, normals, grad=True):
        self.model, self.rot, self.trans, self.code = model, rot, trans, code
        self.verts, self.normals, self.grad = verts, normals, grad

    def __call__(self, queries: torch.Tensor) -> torch.Tensor:
        check_shape("queries", queries, (3,), "Pass posed points (..., N, 3) in metres.")
        c, m = self.model.config, self.model
        x = queries.reshape(-1, 3)
        found = correspondences(m.field, x, self.rot, self.trans, c.bones, c.max_steps, c.tol)
        with torch.no_grad():  # the candidates' values, to pick one
            score, values = distinct_roots(found), torch.full_like(found.residual, torch.inf)
            values[score] = m.sdf(found.x_c[score], self.code)
            # the lowest valid value; with no valid root, the root nearest to being one
            none = ~found.valid.any(-1)
            pick = torch.where(none, found.residual.argmin(-1), values.argmin(-1))[:, None]
        if not (self.grad and torch.is_grad_enabled()):
            f = values.gather(-1, pick)[:, 0]
        else:  # the picked root alone, with its derivatives (the others carry none in SNARF)
            x_c = found.x_c.gather(-2, pick[..., None].expand(-1, 1, 3))[:, 0]
            bone = torch.as_tensor(c.bones, device=x.device)[pick[:, 0]]
            x_c = attach(m.field, x_c, ~none, bone, x, self.rot, self.trans)
            f = m.sdf(x_c, self.code)
        # no canonical point reaches the query: it is outside the posed body (SNARF's rule)
        return torch.where(none, f.abs(), f).reshape(queries.shape[:-1])

    def bounds(self, margin: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
        """(min (3,), max (3,)) of the posed body grown by ``margin`` metres."""
        v = self.verts.detach()
        return v.min(0).values - margin, v.max(0).values + margin

    def detach(self) -> SnarfPrediction:
        """The same SDF, evaluated without gradients (evaluation)."""
        return SnarfPrediction(
            self.model, self.rot.detach(), self.trans.detach(), self.code.detach(),
            self.verts.detach(), self.normals.detach(), grad=False,
        )  # fmt: skip


class SnarfAvatar(nn.Module):
    """Table 1's SNARF row as a pose-only model: ``predict(None, quats, trans)`` with the
    pose of the frame alone (T = 0: quats (1, 24, 4), trans (1, 3)), and the observer-point
    search on what it predicts (`heights_from_prediction`), as the other models."""

    history = 0
    uses_heights = False

    def __init__(self, config: SnarfConfig, template: Template):
        super().__init__()
        if not isinstance(config, SnarfConfig):
            raise TypeError(f"config must be a SnarfConfig, got {type(config)}.")
        self.config, self.template = config, template
        self.field = SkinningField(template, config.grid)
        self.sdf = CanonicalSDF(config, template)
        # the device the model is on (the other models' convention)
        self.register_buffer("knn_idx", template.knn_idx.clone(), persistent=False)
        self.register_buffer("faces", template.faces.clone(), persistent=False)

    def predict(self, H, quats: torch.Tensor, trans: torch.Tensor, frozen=None):
        """The SDF of the frame whose pose is quats (1, 24, 4), trans (1, 3). H must be None
        (a pose-only model); frozen is ignored (no features to freeze)."""
        if H is not None:
            raise ValueError("a SNARF model is pose-only: pass H=None.")
        check_shape("quats", quats, (1, NUM_JOINTS, 4), "Pass the frame's pose (1, 24, 4).")
        check_shape("trans", trans, (1, 3), "Pass the frame's root translation (1, 3).")
        device = self.knn_idx.device
        q, t = quats[-1].to(device).float(), trans[-1].to(device).float()
        rot, tr = skinning_transforms(self.template, q, t)
        verts, normals = pose_template(self.template, q, t)
        return SnarfPrediction(self, rot, tr, self.sdf.pose_code(q), verts, normals)

    def heights_from_prediction(self, prediction: SnarfPrediction) -> torch.Tensor:
        """(V,) metres, detached: the observer-point search on the predicted SDF."""
        c = self.config
        with torch.no_grad():
            return signed_heights(
                prediction.detach(), prediction.verts, prediction.normals, h_min=c.h_min,
                h_max=c.h_max, n_samples=c.height_samples, n_iters=c.height_iters,
            )  # fmt: skip

    next_heights = heights_from_prediction
