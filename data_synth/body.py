"""The template body: the role SMPL plays in the paper.

AutoAvatar needs a fitted parametric body for three things (paper Sec. 3): its
vertices and normals are the *articulated observer points* where signed heights are
measured, its UV map is where the per-vertex inputs are splatted for the UNet, and its
skinning weights localise the pose (Eq. 3). This module builds such a body from
scratch, per subject, so nothing has to be downloaded.

Frame: metres, +y up, +z forward (the body faces +z), +x to the body's left. The rest
pose is an A-pose: standing, legs straight and slightly apart, arms straight and 45
degrees below horizontal in the frontal plane (so the armpits are open), palms facing
the thighs. The soles touch y = 0. The 24 joints are SMPL's (`data_synth.skeleton`).

Construction, in the order of `build_template`:

1. Joints from the subject's proportions (`rest_joints`).
2. A signed distance field: round cones and ellipsoids along the bones (each owned by
   one joint), joined with a polynomial smooth minimum so junctions have no creases.
3. Marching cubes on a grid whose spacing sets the vertex count, then tangential
   relaxation with projection back onto the zero level set: the triangles become
   nearly equilateral and every vertex lies on the surface.
4. Skinning weights: each vertex starts fully bound to the joint of the nearest
   primitive and the weights diffuse over the surface (heat flow for a fixed time, in
   m^2, so every size gets the same blend widths).
5. Part labels, soft-region memberships, a UV atlas of disk-shaped charts mapped with
   Floater's mean value parametrisation, and a farthest-point vertex subsample.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
import torch
import trimesh
from skimage.measure import marching_cubes

from data_synth.skeleton import JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, forward_kinematics
from data_synth.subjects import SOFT_REGIONS, Subject, get_subject
from geometry3d import check_shape, quat_to_matrix, vertex_normals

__all__ = [
    "PART_NAMES",
    "SOFT_REGIONS",
    "SIZES",
    "Template",
    "rest_joints",
    "build_template",
    "skinning_transforms",
    "pose_template",
    "template_to_trimesh",
]

PART_NAMES: tuple[str, ...] = (
    "head",
    "neck",
    "torso",
    "left_arm",
    "right_arm",
    "left_hand",
    "right_hand",
    "left_leg",
    "right_leg",
    "left_foot",
    "right_foot",
)

# The body part each joint's bone belongs to (the bone of joint j runs from j to its
# children, as in SMPL, where the weight of "left_elbow" moves the forearm).
_JOINT_PART: dict[str, str] = {
    "pelvis": "torso", "spine1": "torso", "spine2": "torso", "spine3": "torso",
    "left_collar": "torso", "right_collar": "torso", "neck": "neck", "head": "head",
    "left_hip": "left_leg", "left_knee": "left_leg", "right_hip": "right_leg",
    "right_knee": "right_leg", "left_ankle": "left_foot", "left_foot": "left_foot",
    "right_ankle": "right_foot", "right_foot": "right_foot",
    "left_shoulder": "left_arm", "left_elbow": "left_arm", "right_shoulder": "right_arm",
    "right_elbow": "right_arm", "left_wrist": "left_hand", "left_hand": "left_hand",
    "right_wrist": "right_hand", "right_hand": "right_hand",
}  # fmt: skip
_JOINT_TO_PART = np.array([PART_NAMES.index(_JOINT_PART[n]) for n in JOINT_NAMES])

# Marching-cubes grid spacing per size, metres. The vertex count follows from the
# body's area (1.6-1.9 m^2 for the presets): V ~ 1.4 * area / spacing^2.
SIZES: dict[str, float] = {"tiny": 0.044, "tutorial": 0.0245, "large": 0.0162}

_ARM_DOWN = np.pi / 4  # A-pose: arms 45 degrees below horizontal
_WEIGHT_DIFFUSION_TIME = 1.0e-3  # m^2; heat kernel std sqrt(2 t) ~ 4.5 cm of blending
_REGION_DIFFUSION_TIME = 1.5e-3  # m^2; softens the edges of the soft regions
_MAX_INFLUENCES = 4  # joints per vertex, as in SMPL
_SUBSAMPLE_FRACTION = 0.57  # the paper keeps 3928 of SMPL's 6890 vertices
_UV_MARGIN = 4.0 / 256.0  # gap between charts: 4 texels of a 256 x 256 map


@dataclass(frozen=True)
class Template:
    """A closed, genus-0 template mesh in the rest pose with everything SMPL provides.

    verts: (V, 3) float32, metres, rest pose.
    faces: (F, 3) long, counter-clockwise seen from outside.
    rest_joints: (24, 3) float32, metres, joint positions in the rest pose.
    weights: (V, 24) float32, linear-blend-skinning weights, >= 0, rows sum to 1, at
        most four non-zero per vertex.
    parts: (V,) long, index into PART_NAMES.
    soft_regions: (V, 5) float32 in [0, 1], membership of each SOFT_REGIONS entry.
    uv: (U, 2) float32 in [0, 1]^2, the UV atlas, one entry per (chart, vertex); a
        vertex on a seam has several copies.
    uv_faces: (F, 3) long, the corners of each face in ``uv``.
    uv_to_vert: (U,) long, the vertex of each UV entry: ``uv_to_vert[uv_faces] == faces``.
    knn_idx: (S,) long, sorted, a farthest-point subsample of about 57% of the vertices,
        the candidates of the decoder's k-NN query (paper Sec. 4: 3928 of 6890).
    name: the subject's name. size: one of SIZES.

    The tensors are fresh copies on every `build_template` call; changing them in place
    does not affect other templates.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    rest_joints: torch.Tensor
    weights: torch.Tensor
    parts: torch.Tensor
    soft_regions: torch.Tensor
    uv: torch.Tensor
    uv_faces: torch.Tensor
    uv_to_vert: torch.Tensor
    knn_idx: torch.Tensor
    name: str
    size: str

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_uv(self) -> int:
        return int(self.uv.shape[0])

    @property
    def rest_normals(self) -> torch.Tensor:
        """(V, 3) float32, unit outward area-weighted normals of the rest pose."""
        return vertex_normals(self.verts, self.faces)

    def part_mask(self, *names: str) -> torch.Tensor:
        """(V,) bool, True on vertices of any of the given PART_NAMES entries.

        E.g. ``template.part_mask("head", "left_hand", "right_hand")`` for the vertices
        whose features the paper freezes at inference.
        """
        bad = [n for n in names if n not in PART_NAMES]
        if bad:
            raise ValueError(f"names must be PART_NAMES entries {PART_NAMES}, got {bad}.")
        ids = torch.tensor([PART_NAMES.index(n) for n in names], dtype=torch.long)
        return torch.isin(self.parts, ids)


# --------------------------------------------------------------------------- joints


def _joint_layout(s: Subject) -> np.ndarray:
    """(24, 3) float64 rest joint positions, metres, for subject ``s``."""
    k = s.height / 1.70  # lengths along the body scale with height
    j = np.zeros((NUM_JOINTS, 3))

    def put(name: str, x: float, y: float, z: float) -> None:
        j[JOINT_INDEX[name]] = (x, y * k, z * k)

    hw, sw = s.hip_width / 2, s.shoulder_width / 2
    put("pelvis", 0.0, 0.95, -0.005)
    put("spine1", 0.0, 1.05, -0.015)
    put("spine2", 0.0, 1.17, -0.01)
    put("spine3", 0.0, 1.29, -0.01)
    put("neck", 0.0, 1.48, -0.025)
    put("head", 0.0, 1.565, 0.0)
    for side, sx in (("left", 1.0), ("right", -1.0)):
        put(f"{side}_hip", sx * hw, 0.88, 0.0)
        put(f"{side}_knee", sx * (hw + 0.005), 0.50, 0.01)
        put(f"{side}_ankle", sx * (hw + 0.015), 0.085, -0.015)
        put(f"{side}_foot", sx * (hw + 0.02), 0.025, 0.105)
        put(f"{side}_collar", sx * 0.4 * sw, 1.42, -0.02)
        put(f"{side}_shoulder", sx * sw, 1.41, -0.02)
        d = np.array([sx * np.cos(_ARM_DOWN), -np.sin(_ARM_DOWN), 0.0])
        sh = j[JOINT_INDEX[f"{side}_shoulder"]]
        j[JOINT_INDEX[f"{side}_elbow"]] = sh + 0.28 * k * d
        j[JOINT_INDEX[f"{side}_wrist"]] = sh + 0.53 * k * d
        j[JOINT_INDEX[f"{side}_hand"]] = sh + 0.615 * k * d
    return j


def rest_joints(subject: str | Subject = "A") -> torch.Tensor:
    """(24, 3) float32 rest-pose joint positions of ``subject``, metres."""
    return torch.from_numpy(_joint_layout(get_subject(subject))).float()


# --------------------------------------------------------------------- the body SDF


@dataclass(frozen=True)
class _Primitive:
    """A round cone (kind "cone": spheres swept from ``a``, radius ``ra``, to ``b``,
    radius ``rb``) or an ellipsoid (kind "ellipsoid": centre ``a``, semi-axes ``radii``
    along the rows of ``axes``), owned by one joint and smooth-unioned with blend
    radius ``blend`` (metres) into what came before it.
    """

    joint: int
    kind: str
    a: np.ndarray
    b: np.ndarray | None = None
    ra: float = 0.0
    rb: float = 0.0
    axes: np.ndarray | None = None
    radii: np.ndarray | None = None
    blend: float = 0.0


def _primitives(s: Subject) -> list[_Primitive]:
    """The subject's body as a list of primitives, torso first, then head and limbs."""
    j = _joint_layout(s)
    J = {n: j[i] for i, n in enumerate(JOINT_NAMES)}
    k, g, lg = s.height / 1.70, s.torso_girth, s.limb_girth
    eye = np.eye(3)
    prims: list[_Primitive] = []

    def ell(joint, centre, radii, blend, axes=eye):
        prims.append(
            _Primitive(
                JOINT_INDEX[joint],
                "ellipsoid",
                np.asarray(centre, float),
                axes=np.asarray(axes, float),
                radii=np.asarray(radii, float),
                blend=blend,
            )
        )

    def cone(joint, a, b, ra, rb, blend):
        prims.append(
            _Primitive(
                JOINT_INDEX[joint],
                "cone",
                np.asarray(a, float),
                b=np.asarray(b, float),
                ra=ra,
                rb=rb,
                blend=blend,
            )
        )

    py, hy = J["pelvis"][1], J["left_hip"][1]
    # Torso: pelvis, belly (pushed forward by subject.belly), waist, ribcage; then the
    # buttocks and pectorals, and the collar cones that carry the shoulders.
    ell(
        "pelvis",
        (0, py - 0.02 * k, -0.01 * k),
        ((0.075 + s.hip_width / 2) * g, 0.11 * k, 0.105 * g),
        0,
    )
    ell(
        "spine1",
        (0, J["spine1"][1] - 0.03 * k, (0.015 + 0.5 * s.belly) * k),
        (0.14 * g, 0.12 * k, (0.1 + 0.5 * s.belly) * g),
        0.06,
    )
    ell("spine2", (0, J["spine2"][1], -0.01 * k), (0.135 * g, 0.11 * k, 0.095 * g), 0.06)
    chest_w = 0.16 * g * (s.shoulder_width / 0.36) ** 0.5
    ell("spine3", (0, J["spine3"][1], -0.005 * k), (chest_w, 0.13 * k, 0.105 * g), 0.05)
    for sx in (1.0, -1.0):
        ell(
            "pelvis",
            (sx * 0.068 * g, hy + 0.01 * k, -0.055 * g),
            (0.085 * g, 0.095 * k, 0.075 * g),
            0.04,
        )
        ell(
            "spine3",
            (sx * 0.07 * g, J["spine3"][1] - 0.01 * k, 0.045 * g),
            (0.075 * g, 0.065 * k, 0.06 * g),
            0.03,
        )
    for side in ("left", "right"):
        sh = J[f"{side}_shoulder"]
        base = np.array([0.0, J[f"{side}_collar"][1], -0.025 * k])
        cone(
            f"{side}_collar",
            base,
            sh - np.sign(sh[0]) * np.array([0.01, 0, 0]),
            0.065 * k * g,
            0.05 * lg,
            0.04,
        )
    cone(
        "neck",
        (0, J["spine3"][1] + 0.08 * k, -0.02 * k),
        (0, J["head"][1] + 0.02 * k, -0.005 * k),
        0.058 * k,
        0.052 * k,
        0.04,
    )
    hd = J["head"]
    ell("head", hd + np.array([0, 0.03, 0.015]) * k, np.array([0.077, 0.105, 0.095]) * k, 0.03)
    ell("head", hd + np.array([0, -0.04, 0.04]) * k, np.array([0.055, 0.045, 0.06]) * k, 0.03)
    ell("head", hd + np.array([0, 0.005, 0.105]) * k, np.array([0.014, 0.025, 0.02]) * k, 0.01)
    for side in ("left", "right"):
        sh, el, wr, ha = (J[f"{side}_{n}"] for n in ("shoulder", "elbow", "wrist", "hand"))
        d = (wr - sh) / np.linalg.norm(wr - sh)
        t = np.cross(d, (0.0, 0.0, 1.0))
        hand_axes = np.stack((d, t / np.linalg.norm(t), (0.0, 0.0, 1.0)))
        ell(f"{side}_shoulder", sh + 0.02 * k * d, np.full(3, 0.055 * lg), 0.03)
        cone(f"{side}_shoulder", sh, el, 0.048 * lg, 0.038 * lg, 0.03)
        cone(f"{side}_elbow", el, wr, 0.038 * lg, 0.027 * lg, 0.02)
        ell(
            f"{side}_wrist",
            0.5 * (wr + ha) + 0.01 * k * d,
            (0.055 * k, 0.02 * lg, 0.045 * k),
            0.015,
            hand_axes,
        )
        ell(f"{side}_hand", ha + 0.04 * k * d, (0.055 * k, 0.015 * lg, 0.043 * k), 0.015, hand_axes)
        hp, kn, an, ft = (J[f"{side}_{n}"] for n in ("hip", "knee", "ankle", "foot"))
        cone(f"{side}_hip", hp + np.array([0, 0.02 * k, 0]), kn, 0.085 * lg, 0.055 * lg, 0.04)
        ell(
            f"{side}_knee",
            kn + 0.3 * (an - kn) + np.array([0, 0, -0.025 * k]),
            (0.048 * lg, 0.11 * k, 0.05 * lg),
            0.03,
        )
        cone(f"{side}_knee", kn, an, 0.05 * lg, 0.033 * lg, 0.03)
        ell(
            f"{side}_ankle",
            (an[0], 0.045 * k, an[2] + 0.04 * k),
            (0.043 * lg, 0.043 * k, 0.1 * k),
            0.025,
        )
        ell(
            f"{side}_foot",
            (ft[0], 0.028 * k, ft[2] + 0.02 * k),
            (0.045 * lg, 0.028 * k, 0.06 * k),
            0.02,
        )
    return prims


def _primitive_sdf(p: np.ndarray, q: _Primitive, min_radius: float = 0.0) -> np.ndarray:
    """(N,) signed distance of points ``p`` (N, 3) to primitive ``q``, metres.

    ``min_radius`` fattens thin primitives for sampling on a coarse grid.
    """
    if q.kind == "cone":
        # Inigo Quilez's exact round-cone distance.
        r1, r2 = max(q.ra, min_radius), max(q.rb, min_radius)
        ba = q.b - q.a
        l2 = ba @ ba
        rr = r1 - r2
        a2 = l2 - rr * rr
        pa = p - q.a
        y = pa @ ba
        z = y - l2
        x2 = np.sum((pa * l2 - y[:, None] * ba) ** 2, axis=1)
        y2, z2 = y * y * l2, z * z * l2
        kk = np.sign(rr) * rr * rr * x2
        d_side = (np.sqrt(x2 * a2 / l2) + y * rr) / l2 - r1
        d_b = np.sqrt(x2 + z2) / l2 - r2
        d_a = np.sqrt(x2 + y2) / l2 - r1
        return np.where(
            np.sign(z) * a2 * z2 > kk, d_b, np.where(np.sign(y) * a2 * y2 < kk, d_a, d_side)
        )
    # Ellipsoid: the first-order distance estimate k0 (k0 - 1) / k1, exact on the
    # surface with unit gradient there, which is all marching cubes and the projection need.
    r = np.maximum(q.radii, min_radius)
    loc = (p - q.a) @ q.axes.T
    k0 = np.linalg.norm(loc / r, axis=1)
    k1 = np.maximum(np.linalg.norm(loc / (r * r), axis=1), 1e-12)
    return k0 * (k0 - 1.0) / k1


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum: equals min(a, b) where |a - b| > k, rounds below it."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


_FAR = 0.15  # metres; beyond this from a primitive's bounding box it cannot matter


def _body_sdf(p: np.ndarray, prims: list[_Primitive], min_radius: float = 0.0) -> np.ndarray:
    """(N,) signed distance estimate of the body at points (N, 3); negative inside.

    Exact up to the smooth blends within _FAR of the surface. Each primitive is only
    evaluated inside its bounding box grown by _FAR: outside it, it is farther than the
    body's own surface could be and cannot change the minimum.
    """
    f = np.full(len(p), _FAR)
    for q in prims:
        lo, hi = _bounds(q, min_radius)
        near = np.flatnonzero(np.all((p > lo) & (p < hi), axis=1))
        f[near] = _smooth_min(f[near], _primitive_sdf(p[near], q, min_radius), q.blend)
    return f


def _bounds(q: _Primitive, min_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Corners of the box, grown by _FAR, outside which primitive q cannot matter."""
    if q.kind == "cone":
        r = max(q.ra, q.rb, min_radius)
        return np.minimum(q.a, q.b) - r - _FAR, np.maximum(q.a, q.b) + r + _FAR
    r = max(q.radii.max(), min_radius)
    return q.a - r - _FAR, q.a + r + _FAR


def _grid_sdf(axes: list[np.ndarray], prims: list[_Primitive], min_radius: float) -> np.ndarray:
    """`_body_sdf` on the grid ``axes[0] x axes[1] x axes[2]``, one box of it per primitive."""
    f = np.full([len(a) for a in axes], _FAR)
    for q in prims:
        lo, hi = _bounds(q, min_radius)
        sl = tuple(
            slice(np.searchsorted(a, l), np.searchsorted(a, h))
            for a, l, h in zip(axes, lo, hi, strict=True)
        )
        block = np.stack(
            np.meshgrid(*(a[s] for a, s in zip(axes, sl, strict=True)), indexing="ij"), -1
        )
        d = _primitive_sdf(block.reshape(-1, 3), q, min_radius).reshape(block.shape[:3])
        f[sl] = _smooth_min(f[sl], d, q.blend)
    return f


def _project_to_surface(p: np.ndarray, prims: list[_Primitive], steps: int) -> np.ndarray:
    """Newton steps p <- p - f grad f / |grad f|^2 onto the zero level set. p: (N, 3)."""
    eps = 1e-5
    offsets = np.vstack((np.zeros(3), eps * np.eye(3)))
    for _ in range(steps):
        # One call for the point and its three forward-difference neighbours.
        f = _body_sdf((p[None] + offsets[:, None]).reshape(-1, 3), prims).reshape(4, -1)
        grad = ((f[1:] - f[0]) / eps).T
        p = p - (f[0] / np.maximum(np.sum(grad * grad, axis=1), 1e-6))[:, None] * grad
    return p


# ------------------------------------------------------------------ mesh utilities


def _normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """`vertex_normals` in numpy, for the build loops (no torch dispatch per step)."""
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.stack(
        [np.bincount(faces.ravel(), np.repeat(fn[:, c], 3), len(verts)) for c in range(3)], axis=1
    )
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges, smaller index first."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0)


def _adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    e = _edges(faces)
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return (a + a.T).tocsr()


def _diffusion_operator(verts: np.ndarray, faces: np.ndarray, t: float) -> spla.SuperLU:
    """LU factors of (I - t L), L a graph Laplacian scaled to approximate Laplace-Beltrami.

    On a regular triangulation with edge length e, sum_j (f_j - f_i) ~ 1.5 e^2 lap f, so
    L_ij = 4 / (n_i e_ij^2) with n_i the valence. (I - t L) is an M-matrix with unit row
    sums: solving with it keeps values non-negative and partitions of unity intact.
    """
    n = len(verts)
    e = _edges(faces)
    w = 1.0 / np.sum((verts[e[:, 0]] - verts[e[:, 1]]) ** 2, axis=1)
    a = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n))
    a = (a + a.T).tocsr()
    valence = np.diff(a.indptr)
    lap = sp.diags(4.0 / valence) @ (a - sp.diags(np.asarray(a.sum(axis=1)).ravel()))
    return spla.splu((sp.eye(n) - t * lap).tocsc())


def _diffuse(op: spla.SuperLU, x: np.ndarray, steps: int) -> np.ndarray:
    """``steps`` implicit heat steps. One big step has a kink at sharp label edges (its
    kernel is exp(-|x| / sqrt(t))); a few smaller ones approach the Gaussian heat kernel."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    for _ in range(steps):
        x = op.solve(x)
    return x


# ----------------------------------------------------------------------- the surface


def _surface(prims: list[_Primitive], spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed, genus-0, outward-oriented triangle mesh of the SDF's zero level set."""
    lo = np.min([q.a - 0.15 for q in prims], axis=0) - 2 * spacing
    hi = np.max([q.a + 0.15 for q in prims], axis=0) + 2 * spacing
    shape = np.ceil((hi - lo) / spacing).astype(int) + 1
    axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
    # Thin parts (fingers, nose) are fattened to ~half a cell for sampling, so a coarse
    # grid cannot cut them off; the projection below puts the vertices back on the true
    # surface. Gaps (crotch, armpits) open downwards, so closing them near their apex
    # on a coarse grid cannot create a handle.
    field = _grid_sdf(axes, prims, min_radius=0.55 * spacing)
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(spacing,) * 3)
    verts = verts + lo
    faces = faces.astype(np.int64)
    mesh = trimesh.Trimesh(verts, faces, process=True)
    parts = mesh.split(only_watertight=False)
    mesh = max(parts, key=lambda m: len(m.faces))
    if mesh.volume < 0:
        mesh.invert()
    verts, faces = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    # Tangential relaxation: move each vertex towards the mean of its neighbours within
    # the tangent plane (evens out marching cubes' slivers), then back onto the surface.
    adj = _adjacency(faces, len(verts))
    mean = sp.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    verts = _project_to_surface(verts, prims, steps=2)
    for _ in range(10):
        n = _normals(verts, faces)
        d = mean @ verts - verts
        d -= np.sum(d * n, axis=1, keepdims=True) * n
        verts = _project_to_surface(verts + 0.8 * d, prims, steps=1)
    verts = _project_to_surface(verts, prims, steps=3)
    euler = len(verts) - len(_edges(faces)) + len(faces)
    if euler != 2:
        raise RuntimeError(
            f"the template surface has Euler characteristic {euler}, not 2 (a sphere); "
            f"the grid spacing {spacing} m is too coarse for these proportions."
        )
    return verts, faces


# ---------------------------------------------------------- weights, parts, regions


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _skinning_weights(
    verts: np.ndarray, faces: np.ndarray, prims: list[_Primitive]
) -> tuple[np.ndarray, np.ndarray]:
    """(V, 24) LBS weights and (V,) joint of the nearest primitive."""
    d = np.stack([_primitive_sdf(verts, q) for q in prims], axis=1)
    owner = np.array([q.joint for q in prims])[d.argmin(axis=1)]
    w0 = np.zeros((len(verts), NUM_JOINTS))
    w0[np.arange(len(verts)), owner] = 1.0
    w = _diffuse(_diffusion_operator(verts, faces, _WEIGHT_DIFFUSION_TIME / 4), w0, steps=4)
    # Keep the strongest few influences, as SMPL does; the dropped tails are tiny.
    order = np.argsort(-w, axis=1)
    keep = np.zeros_like(w, dtype=bool)
    np.put_along_axis(keep, order[:, :_MAX_INFLUENCES], True, axis=1)
    w = np.where(keep & (w > 0.01), np.maximum(w, 0.0), 0.0)
    return w / w.sum(axis=1, keepdims=True), owner


def _soft_regions(
    verts: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray
) -> np.ndarray:
    """(V, 5) memberships in [0, 1] of SOFT_REGIONS, from weights, height and facing."""
    jy = {n: joints[i, 1] for i, n in enumerate(JOINT_NAMES)}
    wj = {n: weights[:, i] for i, n in enumerate(JOINT_NAMES)}
    nz = _normals(verts, faces)[:, 2]
    y = verts[:, 1]
    front, back = _smoothstep(0.1, 0.6, nz), _smoothstep(0.1, 0.6, -nz)

    def band(lo: float, hi: float, soft: float) -> np.ndarray:
        return _smoothstep(lo - soft, lo + soft, y) * (1.0 - _smoothstep(hi - soft, hi + soft, y))

    torso = wj["pelvis"] + wj["spine1"] + wj["spine2"] + wj["spine3"]
    belly = torso * front * band(jy["left_hip"] + 0.02, jy["spine2"], 0.04)
    chest = (
        (torso + wj["left_collar"] + wj["right_collar"])
        * front
        * band(jy["spine2"] + 0.04, jy["left_shoulder"] - 0.02, 0.04)
    )
    buttocks = (
        (wj["pelvis"] + 0.5 * (wj["left_hip"] + wj["right_hip"]))
        * back
        * band(jy["left_hip"] - 0.14, jy["pelvis"] + 0.06, 0.04)
    )
    thighs = (wj["left_hip"] + wj["right_hip"]) * band(jy["left_knee"] + 0.06, jy["left_hip"], 0.04)
    upper_arms = wj["left_shoulder"] + wj["right_shoulder"]
    m = np.stack((belly, chest, buttocks, thighs, upper_arms), axis=1)
    m = _diffuse(_diffusion_operator(verts, faces, _REGION_DIFFUSION_TIME / 3), m, steps=3)
    return np.clip(m / np.maximum(m.max(axis=0, keepdims=True), 1e-9), 0.0, 1.0)


# -------------------------------------------------------------------------- UV atlas


def _face_sides(verts: np.ndarray, faces: np.ndarray, face_part: np.ndarray, joints: np.ndarray):
    """(F,) 0/1: which half of its part a face lies in (front/back; feet: inner/outer)."""
    c = verts[faces].mean(axis=1)
    side = np.zeros(len(faces), dtype=np.int64)
    for p, name in enumerate(PART_NAMES):
        sel = face_part == p
        members = [i for i, n in enumerate(JOINT_NAMES) if _JOINT_PART[n] == name]
        ref = joints[members].mean(axis=0)
        axis = 0 if name.endswith("foot") else 2
        side[sel] = c[sel, axis] > ref[axis]
    return side


def _face_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both faces of every interior edge: (f0 (P,), f1 (P,))."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(e, axis=1) @ np.array([faces.max() + 1, 1])
    fid = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(key, kind="stable")
    key, fid = key[order], fid[order]
    pair = key[1:] == key[:-1]
    return fid[:-1][pair], fid[1:][pair]


def _clean_labels(faces: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Give a face the label of at least two of its three neighbours when they agree.

    This removes most single-face islands and "ears" (a face with two edges on its
    chart's boundary, see `_charts`), so fewer one-face charts are needed.
    """
    f0, f1 = _face_pairs(faces)
    nbr = np.full((len(faces), 3), -1)
    slot = np.zeros(len(faces), dtype=np.int64)
    for a, b in ((f0, f1), (f1, f0)):
        for i, j in zip(a.tolist(), b.tolist(), strict=True):
            nbr[i, slot[i]] = j
            slot[i] += 1
    label = label.copy()
    for _ in range(20):
        nl = label[nbr]
        todo = np.flatnonzero((nl != label[:, None]).sum(axis=1) >= 2)
        changed = False
        # One face at a time, so two neighbours never swap labels back and forth.
        for f in todo.tolist():
            a, b, c = label[nbr[f]].tolist()
            pick = b if b == c else a
            if pick != label[f] and (a == pick) + (b == pick) + (c == pick) >= 2:
                label[f] = pick
                changed = True
        if not changed:
            break
    return label


def _face_components(faces: np.ndarray, label: np.ndarray) -> np.ndarray:
    """(F,) component id of faces connected through edges to faces of equal ``label``."""
    f0, f1 = _face_pairs(faces)
    same = label[f0] == label[f1]
    n = len(faces)
    g = sp.coo_matrix((np.ones(same.sum()), (f0[same], f1[same])), shape=(n, n))
    return csgraph.connected_components(g, directed=False)[1]


def _boundary_loop(fc: np.ndarray) -> np.ndarray | None:
    """The boundary of a chart as one vertex loop, chart on its left; None unless a disk.

    fc: (Fc, 3) faces of one connected chart. A connected chart is a disk when its Euler
    characteristic is 1 and its boundary is one simple loop.
    """
    he = np.stack((fc, np.roll(fc, -1, axis=1)), axis=-1).reshape(-1, 2)
    base = int(fc.max()) + 1
    key = he[:, 0] * base + he[:, 1]
    boundary = he[~np.isin(he[:, 1] * base + he[:, 0], key)]
    n_edges = (len(he) + len(boundary)) // 2
    if len(np.unique(fc)) - n_edges + len(fc) != 1 or len(boundary) == 0:
        return None
    if len(np.unique(boundary[:, 0])) != len(boundary):
        return None  # a vertex where the chart pinches
    nxt = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist(), strict=True))
    loop = [int(boundary[0, 0])]
    while (v := nxt[loop[-1]]) != loop[0]:
        loop.append(v)
    return np.array(loop) if len(loop) == len(boundary) else None


def _signed_area(tri: np.ndarray) -> np.ndarray:
    """(F,) signed areas of 2-D triangles (F, 3, 2), positive when counter-clockwise."""
    u, v = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    return 0.5 * (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])


def _ears(fc: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Indices into ``fc`` of faces whose corners are three consecutive boundary vertices."""
    succ = dict(zip(loop.tolist(), np.roll(loop, -1).tolist(), strict=True))
    ears = [
        i
        for i, (a, b, c) in enumerate(fc.tolist())
        if any(
            succ.get(x) == y and succ.get(y) == z for x, y, z in ((a, b, c), (b, c, a), (c, a, b))
        )
    ]
    return np.array(ears, dtype=np.int64)


def _mean_value_map(verts: np.ndarray, fc: np.ndarray, loop: np.ndarray) -> np.ndarray | None:
    """Floater's mean value parametrisation of a disk chart onto a rounded rectangle.

    Returns (Vc, 2) UVs for the vertices ``np.unique(fc)`` in that order, or None if a
    face came out flipped or degenerate (floating point on very skinny charts). With the
    boundary on a convex curve and positive weights, the map is one-to-one (Floater
    2003): no face of a chart overlaps another.
    """
    vids = np.unique(fc)
    local = np.searchsorted(vids, fc)
    x = verts[vids]
    centred = x - x.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    e1, e2 = vt[0], vt[1]
    fn = np.cross(x[local[:, 1]] - x[local[:, 0]], x[local[:, 2]] - x[local[:, 0]]).sum(axis=0)
    if np.cross(e1, e2) @ fn < 0:
        e2 = -e2  # so the projection keeps the chart's orientation
    a, b = max(sv[0], 1e-9), max(sv[1], 0.2 * sv[0], 1e-9)

    def curve(t: np.ndarray) -> np.ndarray:
        # The superellipse |x/a|^4 + |y/b|^4 = 1: strictly convex, as Floater's theorem
        # needs, yet nearly rectangular, so the charts pack with little waste.
        c, s = np.cos(t), np.sin(t)
        return np.stack(
            (a * np.sign(c) * np.sqrt(np.abs(c)), b * np.sign(s) * np.sqrt(np.abs(s))), 1
        )

    # Boundary: arc-length fractions of the loop go to equal arc-length fractions of the
    # curve, turned so the loop lands near where the chart's own projection puts it.
    lb = np.searchsorted(vids, loop)
    seg = np.linalg.norm(x[np.roll(lb, -1)] - x[lb], axis=1)
    frac = np.concatenate(([0.0], np.cumsum(seg)[:-1])) / seg.sum()
    th = np.linspace(0.0, 2 * np.pi, 4097)
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(curve(th), axis=0), axis=1))))
    theta = np.interp(frac, arc / arc[-1], th)
    phi = np.arctan2((centred[lb] @ e2) / b, (centred[lb] @ e1) / a)
    theta = theta + np.angle(np.mean(np.exp(1j * (phi - theta))))
    uv = np.zeros((len(vids), 2))
    uv[lb] = curve(theta)
    # Mean value weights w_ij = (tan(alpha/2) + tan(beta/2)) / |x_i - x_j|, alpha and beta
    # the angles at x_i of the two faces beside edge ij.
    rows, cols, vals = [], [], []
    for c in range(3):
        i, j, k = local[:, c], local[:, (c + 1) % 3], local[:, (c + 2) % 3]
        u, v = x[j] - x[i], x[k] - x[i]
        nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
        tan_half = np.linalg.norm(np.cross(u, v), axis=1) / (nu * nv + np.sum(u * v, axis=1))
        rows += [i, i]
        cols += [j, k]
        vals += [tan_half / nu, tan_half / nv]
    n = len(vids)
    w = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    inner = np.setdiff1d(np.arange(n), lb)
    if len(inner):
        lap = (sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w).tocsr()
        rhs = w[inner][:, lb] @ uv[lb]
        uv[inner] = np.column_stack(
            [spla.spsolve(lap[inner][:, inner].tocsc(), rhs[:, i]) for i in range(2)]
        )
    tri = uv[local]
    area = _signed_area(tri)
    return uv if area.min() > 1e-9 * area.sum() else None


def _split_in_two(verts: np.ndarray, fc_idx: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """Cut a chart (face indices) at the median of its longest principal direction."""
    c = verts[faces[fc_idx]].mean(axis=1)
    axis = np.linalg.svd(c - c.mean(axis=0), full_matrices=False)[2][0]
    s = c @ axis
    half = s > np.median(s)
    if half.all() or not half.any():
        half = np.arange(len(fc_idx)) >= len(fc_idx) // 2
    out = []
    for sel in (half, ~half):
        sub = fc_idx[sel]
        comp = _face_components(faces[sub], np.zeros(len(sub), dtype=np.int64))
        out += [sub[comp == i] for i in range(comp.max() + 1)]
    return out


def _charts(verts: np.ndarray, faces: np.ndarray, face_label: np.ndarray):
    """Disk-shaped charts with their local UVs: a list of (face indices, vids, uv)."""
    comp = _face_components(faces, face_label)
    todo = [np.flatnonzero(comp == i) for i in range(comp.max() + 1)]
    done = []
    while todo:
        idx = todo.pop()
        fc = faces[idx]
        loop = _boundary_loop(fc)
        ears = _ears(fc, loop) if loop is not None and len(idx) > 1 else np.zeros(0, dtype=np.int64)
        if len(ears) == len(idx):
            ears = ears[1:]  # a strip of ears: keep one as the rest
        if len(ears):
            # An ear's corners all lie on the boundary curve, next to each other, so it
            # would map to a sliver; it becomes a one-face chart of its own instead.
            todo += [idx[[e]] for e in ears] + [np.delete(idx, ears)]
            continue
        uv = None if loop is None else _mean_value_map(verts, fc, loop)
        if uv is None:
            todo += _split_in_two(verts, idx, faces)
        else:
            done.append((idx, np.unique(fc), uv))
    return done


def _skyline_pack(
    sizes: np.ndarray, max_height: float = np.inf
) -> tuple[np.ndarray, np.ndarray, float]:
    """Bottom-left packing of rectangles (n, 2) = (w, h), in order, into a unit-wide strip.

    Each rectangle goes, upright or turned 90 degrees, where its top ends lowest on the
    skyline of those already placed (the leftmost such place, upright first on a tie).
    Returns (corner (n, 2), turned (n,) bool, height). The skyline never comes down, so
    once it rises above ``max_height`` the packing stops and the height is inf.
    """
    sky = [(0.0, 1.0, 0.0)]  # (x, width, y) segments covering [0, 1]
    pos, turned = np.zeros_like(sizes), np.zeros(len(sizes), dtype=bool)
    peak = 0.0
    for r, (w0, h0) in enumerate(sizes):
        seg = np.array(sky)
        sx, sy = seg[:, 0], seg[:, 2]
        end = sx + seg[:, 1]
        best = None
        for turn, w, h in ((False, w0, h0), (True, h0, w0)):
            # Candidates: the segment starts x (increasing) with x + w <= 1 ...
            fits = ~(sx + w > 1.0 + 1e-12)
            x = sx[: len(sx) if fits.all() else int(np.argmin(fits))]
            if len(x) == 0:
                continue
            # ... resting on the highest segment that overlaps [x, x + w).
            over = (sx < (x + w - 1e-12)[:, None]) & (end > (x + 1e-12)[:, None])
            if not over.any(axis=1).all():
                raise ValueError("a skyline segment overlaps no segment: degenerate sizes")
            y = np.where(over, sy, -np.inf).max(axis=1)
            top = y + h
            # The lowest top, then the leftmost x: the first candidate with both.
            k = np.flatnonzero(top == top.min())
            k = k[np.argmin(x[k])]
            if best is None or (top[k], x[k]) < (best[0], best[1]):
                best = (top[k], x[k], y[k], w, turn)
        if best is None:
            return pos, turned, np.inf
        top, x, y, w, turn = best
        pos[r], turned[r] = (x, y), turn
        peak = max(peak, top)
        if peak > max_height:
            return pos, turned, np.inf
        new = []
        for sx, sw, sy in sky:  # cut the covered span out of the skyline
            if sx < x:
                new.append((sx, min(sw, x - sx), sy))
            if sx + sw > x + w:
                start = max(sx, x + w)
                new.append((start, sx + sw - start, sy))
        new.append((x, w, top))
        sky = sorted(new)
    return pos, turned, max(sy for _, _, sy in sky)


def _uv_atlas(verts: np.ndarray, faces: np.ndarray, face_label: np.ndarray):
    """(uv (U, 2), uv_faces (F, 3), uv_to_vert (U,)): charts packed in [0, 1]^2."""
    charts = _charts(verts, faces, face_label)
    local, sizes = [], []
    for idx, vids, uv in charts:
        tri3 = verts[faces[idx]]
        area3 = 0.5 * np.linalg.norm(
            np.cross(tri3[:, 1] - tri3[:, 0], tri3[:, 2] - tri3[:, 0]), axis=1
        )
        loc = np.searchsorted(vids, faces[idx])
        tri2 = uv[loc]
        area2 = _signed_area(tri2)
        # Equal texel density everywhere: each chart's UV area equals its surface area.
        uv = (uv - uv.mean(axis=0)) * np.sqrt(area3.sum() / area2.sum())
        ev = np.linalg.eigh(np.cov(uv.T))[1][:, 1]
        rot = np.array([[ev[0], ev[1]], [-ev[1], ev[0]]])  # a proper rotation: keeps orientation
        uv = uv @ rot.T
        uv = uv - uv.min(axis=0)
        local.append(uv)
        sizes.append(uv.max(axis=0))
    sizes = np.array(sizes)
    order = np.argsort(-sizes.max(axis=1), kind="stable")
    # Largest scale at which the packing, margins included, fits the unit square.
    lo, hi = 0.0, 1.0 / np.sqrt(np.sum(sizes.prod(axis=1)))
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        height = _skyline_pack(sizes[order] * mid + _UV_MARGIN, max_height=1.0)[2]
        lo, hi = (mid, hi) if height <= 1.0 else (lo, mid)
    pos, turned, _ = _skyline_pack(sizes[order] * lo + _UV_MARGIN)
    offset, turn = np.zeros_like(sizes), np.zeros(len(sizes), dtype=bool)
    offset[order], turn[order] = pos + 0.5 * _UV_MARGIN, turned
    uv_all, uv_to_vert = [], []
    uv_faces = np.zeros_like(faces)
    start = 0
    for c, (idx, vids, _) in enumerate(charts):
        uv = local[c] * lo
        if turn[c]:  # a quarter turn, (u, v) -> (h - v, u): orientation is kept
            uv = np.stack((uv[:, 1].max() - uv[:, 1], uv[:, 0]), axis=1)
        uv_all.append(uv + offset[c])
        uv_to_vert.append(vids)
        uv_faces[idx] = start + np.searchsorted(vids, faces[idx])
        start += len(vids)
    return np.concatenate(uv_all), uv_faces, np.concatenate(uv_to_vert)


# ------------------------------------------------------------------------ subsample


def _farthest_point_sample(x: np.ndarray, n: int) -> np.ndarray:
    """(n,) sorted indices of a farthest-point sample of points x (N, 3), from x[0]."""
    chosen = np.empty(n, dtype=np.int64)
    d2 = np.full(len(x), np.inf)
    sq = np.sum(x * x, axis=1)
    i = 0
    for s in range(n):
        chosen[s] = i
        # |x - x_i|^2 = |x|^2 - 2 x . x_i + |x_i|^2, one matrix-vector product per pick.
        np.minimum(d2, sq - 2.0 * (x @ x[i]) + sq[i], out=d2)
        i = int(d2.argmax())
    return np.sort(chosen)


# -------------------------------------------------------------------------- building


@functools.lru_cache(maxsize=8)
def _build_arrays(subject: Subject, size: str) -> dict[str, np.ndarray]:
    prims = _primitives(subject)
    joints = _joint_layout(subject)
    verts, faces = _surface(prims, SIZES[size])
    weights, owner = _skinning_weights(verts, faces, prims)
    parts = _JOINT_TO_PART[owner]
    regions = _soft_regions(verts, faces, weights, joints)
    # A face belongs to the part of most of its corners (the first corner on a 3-way tie).
    fp = parts[faces]
    face_part = np.where(fp[:, 1] == fp[:, 2], fp[:, 1], fp[:, 0])
    side = _face_sides(verts, faces, face_part, joints)
    uv, uv_faces, uv_to_vert = _uv_atlas(verts, faces, _clean_labels(faces, 2 * face_part + side))
    knn_idx = _farthest_point_sample(verts, round(_SUBSAMPLE_FRACTION * len(verts)))
    return {
        "verts": verts.astype(np.float32),
        "faces": faces,
        "rest_joints": joints.astype(np.float32),
        "weights": weights.astype(np.float32),
        "parts": parts.astype(np.int64),
        "soft_regions": regions.astype(np.float32),
        "uv": uv.astype(np.float32),
        "uv_faces": uv_faces.astype(np.int64),
        "uv_to_vert": uv_to_vert.astype(np.int64),
        "knn_idx": knn_idx,
    }


def build_template(subject: str | Subject = "A", size: str = "tutorial") -> Template:
    """The template body of ``subject`` at resolution ``size``.

    subject: a key of `data_synth.subjects.SUBJECTS` ("A", "B", "C") or a Subject.
    size: "tiny" (1100-1350 vertices for the presets, for unit tests), "tutorial"
        (3800-4500) or "large" (8800-10400, SMPL-sized).
    Returns a Template (see its docstring for shapes). Deterministic; the geometry is
    cached per (subject, size), so repeated calls are cheap.
    """
    subject = get_subject(subject)
    if size not in SIZES:
        raise ValueError(f"size must be one of {tuple(SIZES)}, got {size!r}.")
    arrays = _build_arrays(subject, size)
    tensors = {k: torch.from_numpy(v.copy()) for k, v in arrays.items()}
    return Template(**tensors, name=subject.name, size=size)


# ---------------------------------------------------------------------------- posing


def skinning_transforms(
    template: Template, local_quats: torch.Tensor, root_trans: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-joint rigid transforms that take rest-pose points to the posed body.

    local_quats: (..., 24, 4) unit quaternions (w, x, y, z), each joint relative to its
        parent in the rest pose. root_trans: (..., 3) metres, pelvis displacement.
    Returns (rot (..., 24, 3, 3), trans (..., 24, 3) metres): a rest point x bound to
    joint j goes to ``rot[j] @ x + trans[j]``.
    """
    check_shape("local_quats", local_quats, (NUM_JOINTS, 4), "One quaternion per joint.")
    check_shape("root_trans", root_trans, (3,))
    rest = template.rest_joints.to(local_quats)
    glob, joints = forward_kinematics(local_quats, root_trans.to(local_quats), rest)
    rot = quat_to_matrix(glob)
    # Joint j rotates about its rest position and lands there at its posed position.
    trans = joints - (rot @ rest[..., None]).squeeze(-1)
    return rot, trans


def pose_template(
    template: Template,
    local_quats: torch.Tensor,
    root_trans: torch.Tensor,
    rest_offsets: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear blend skinning of the template (the posed SMPL mesh of the paper).

    local_quats: (..., 24, 4) unit quaternions, relative to the rest pose.
    root_trans: (..., 3) metres, added to the pelvis.
    rest_offsets: optional (V,) metres, moves each rest vertex along its rest normal
        before skinning (e.g. `data_synth.subjects.personal_offsets`).
    Returns (verts (..., V, 3) metres, normals (..., V, 3) unit, outward). Differentiable
    with respect to the quaternions, translation and offsets.
    """
    check_shape("local_quats", local_quats, (NUM_JOINTS, 4), "One quaternion per joint.")
    check_shape("root_trans", root_trans, (3,))
    if local_quats.shape[:-2] != root_trans.shape[:-1]:
        raise ValueError(
            f"local_quats (..., 24, 4) and root_trans (..., 3) need the same batch shape, "
            f"got {tuple(local_quats.shape)} and {tuple(root_trans.shape)}."
        )
    rest = template.verts.to(local_quats)
    if rest_offsets is not None:
        if rest_offsets.shape != (template.num_verts,):
            raise ValueError(
                f"rest_offsets must have shape ({template.num_verts},), one offset in "
                f"metres per template vertex, got {tuple(rest_offsets.shape)}."
            )
        rest = rest + rest_offsets.to(rest)[:, None] * template.rest_normals.to(rest)
    rot, trans = skinning_transforms(template, local_quats, root_trans)
    w = template.weights.to(rest)
    # Blend the transforms, then apply: v = (sum_j w_j R_j) x + sum_j w_j t_j.
    blend_rot = torch.einsum("vj,...jab->...vab", w, rot)
    blend_trans = torch.einsum("vj,...ja->...va", w, trans)
    verts = (blend_rot @ rest[..., None]).squeeze(-1) + blend_trans
    return verts, vertex_normals(verts, template.faces)


def template_to_trimesh(
    template: Template, verts: torch.Tensor | None = None, with_uv: bool = True
) -> trimesh.Trimesh:
    """The template (or a posed copy) as a trimesh, for export to OBJ/PLY or ray casting.

    verts: optional (V, 3) metres, e.g. one frame of `pose_template`; the rest pose if None.
    with_uv: if True the mesh is split along the UV seams, one trimesh vertex per UV
        entry, and carries the atlas as a TextureVisuals (what OBJ needs); if False it
        is the closed, watertight mesh in template topology.
    """
    v = template.verts if verts is None else verts
    check_shape("verts", v, (template.num_verts, 3), "Pass one posed frame, (V, 3).")
    if v.dim() != 2:
        raise ValueError(f"verts must be one frame (V, 3), got {tuple(v.shape)}.")
    v = v.detach().cpu().double().numpy()
    if not with_uv:
        return trimesh.Trimesh(v, template.faces.numpy(), process=False)
    visual = trimesh.visual.TextureVisuals(uv=template.uv.numpy())
    return trimesh.Trimesh(
        v[template.uv_to_vert.numpy()], template.uv_faces.numpy(), visual=visual, process=False
    )
