"""Soft-tissue dynamics: what Dyna / DMPL learn from DFaust, simulated instead.

Every template vertex i carries one scalar s_i, the offset of the true surface from
the skinned (posed, undeformed) surface along the posed vertex normal n_i. It is a
damped oscillator driven by the acceleration of the skin, coupled to its neighbours:

    s_i'' = -omega_i^2 s_i - 2 zeta_i omega_i s_i' - gain_i (n_i . a_i) - kappa (L s)_i

* a_i is the acceleration of the skinned vertex (metres/s^2, finite differences of the
  posed vertices). Only acceleration drives the tissue: standing still or gliding at
  constant velocity leaves it at rest. The minus sign is inertia: when the skin
  accelerates outwards the tissue lags behind, i.e. moves inwards relative to it.
* omega_i (rad/s) and zeta_i set how it rings: fat at 2-4 Hz with damping ratio
  0.1-0.2, muscle at 5-8 Hz with 0.3-0.5; gain_i (dimensionless) is how much it
  responds, zero on the head, hands and feet.
* L = I - D^-1 A is the uniform graph Laplacian of the mesh (D the vertex degrees, A
  the adjacency); kappa (1/s^2) turns it into a membrane, so neighbours pull each
  other and a landing's jolt spreads as a damped surface wave.

Because s_t depends on the whole past of the motion, the same pose can carry different
offsets: the history dependence that AutoAvatar's autoregression exists to model.

Integration (see `integrate_oscillators`): Strang splitting per substep, half a kick
from the Laplacian, the exact solution of each vertex's damped oscillator over the
substep, another half kick. The exact local step neither damps nor excites the
oscillation (implicit Euler at 1/60 s would remove most of a 3 Hz jiggle in a few
periods); the kicks are symplectic and the substep is chosen well inside their
stability limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from data_synth.body import PART_NAMES, Template
from data_synth.subjects import Subject, get_subject
from geometry3d import check_shape

__all__ = [
    "TissueParams",
    "uniform_laplacian",
    "skin_acceleration",
    "oscillator_coefficients",
    "oscillator_step",
    "integrate_oscillators",
    "simulate",
    "tissue_params",
    "REGION_FREQUENCY_HZ",
    "REGION_DAMPING",
    "MUSCLE_FREQUENCY_HZ",
    "MUSCLE_DAMPING",
    "MUSCLE_GAIN",
    "RIGID_PARTS",
    "WAVE_SPEED",
]

# Physical parameters of the body, before the subject's scales. Fat: one entry per
# SOFT_REGIONS entry (belly, chest, buttocks, thighs, upper arms); a vertex outside
# every region is muscle. A subject multiplies the frequencies by its
# frequency_scale, the damping ratios by its damping_scale and uses its own fat gains.
REGION_FREQUENCY_HZ: tuple[float, ...] = (2.6, 2.8, 2.8, 2.9, 2.9)
REGION_DAMPING: tuple[float, ...] = (0.14, 0.14, 0.14, 0.14, 0.14)
MUSCLE_FREQUENCY_HZ = 6.0
MUSCLE_DAMPING = 0.35
MUSCLE_GAIN = 0.05
# Bone right under the skin: these parts do not jiggle (gain 0).
RIGID_PARTS: tuple[str, ...] = ("head", "left_hand", "right_hand", "left_foot", "right_foot")
# Speed of the surface waves of the Laplacian membrane, m/s. kappa follows from it and
# the mean edge length, so every template size has the same coupling physics.
WAVE_SPEED = 1.0

# h * sqrt(max stiffness) for one substep. The kick-drift-kick step of an oscillator is
# stable below 2; 1 keeps the coupling's phase error small as well.
_MAX_STEP_PHASE = 1.0


@dataclass(frozen=True)
class TissueParams:
    """Per-vertex oscillator parameters of the soft-tissue simulation.

    omega: (V,) natural angular frequencies, rad/s (2 pi x Hz), > 0.
    zeta: (V,) damping ratios, in (0, 1) (under-damped: tissue rings).
    gain: (V,) dimensionless drive gains, >= 0; 0 makes a vertex rigid.
    laplacian: (V, V) scipy sparse graph Laplacian with eigenvalues in [0, 2], e.g.
        `uniform_laplacian`.
    kappa: coupling stiffness, 1/s^2, >= 0 (0 = independent oscillators).
    max_offset: metres, > 0; offsets are squashed by max_offset * tanh(s / max_offset),
        a safety net that a sensible motion never reaches.
    Arrays are stored as float64 numpy arrays whatever was passed in.
    """

    omega: np.ndarray
    zeta: np.ndarray
    gain: np.ndarray
    laplacian: sp.csr_matrix
    kappa: float = 0.0
    max_offset: float = 0.05

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("omega", "zeta", "gain"):
            value = getattr(self, name)
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu().numpy()
            arrays[name] = np.asarray(value, dtype=np.float64)
            if arrays[name].ndim != 1:
                raise ValueError(f"{name} must have shape (V,), got {arrays[name].shape}.")
            object.__setattr__(self, name, arrays[name])
        v = arrays["omega"].shape[0]
        if arrays["zeta"].shape != (v,) or arrays["gain"].shape != (v,):
            raise ValueError(
                f"omega, zeta and gain must all have shape (V,); got {arrays['omega'].shape}, "
                f"{arrays['zeta'].shape}, {arrays['gain'].shape}."
            )
        if not np.all(arrays["omega"] > 0):
            raise ValueError("omega must be > 0 rad/s everywhere (2 pi x frequency in Hz).")
        if not np.all((arrays["zeta"] > 0) & (arrays["zeta"] < 1)):
            raise ValueError("zeta must be in (0, 1) everywhere: the tissue is under-damped.")
        if not np.all(arrays["gain"] >= 0):
            raise ValueError("gain must be >= 0 everywhere (0 = rigid).")
        if not sp.issparse(self.laplacian) or self.laplacian.shape != (v, v):
            raise ValueError(
                f"laplacian must be a scipy sparse ({v}, {v}) matrix, got "
                f"{type(self.laplacian).__name__} {getattr(self.laplacian, 'shape', None)}; "
                "build it with uniform_laplacian(faces, V)."
            )
        object.__setattr__(self, "laplacian", sp.csr_matrix(self.laplacian, dtype=np.float64))
        if self.kappa < 0 or self.max_offset <= 0:
            raise ValueError(
                f"kappa must be >= 0 (1/s^2) and max_offset > 0 (metres), got {self.kappa}, "
                f"{self.max_offset}."
            )

    @property
    def num_verts(self) -> int:
        return int(self.omega.shape[0])


def uniform_laplacian(faces, n_verts: int) -> sp.csr_matrix:
    """The random-walk graph Laplacian L = I - D^-1 A of a triangle mesh.

    faces: (F, 3) int (torch or numpy), vertex indices in [0, n_verts).
    n_verts: V. Returns a (V, V) float64 csr matrix; (L s)_i = s_i - mean of s over the
    1-ring of i. Its eigenvalues are real and lie in [0, 2] (it is similar to the
    symmetric normalised Laplacian), which bounds the coupling's stiffness by 2 kappa.
    An isolated vertex gets a zero row.
    """
    f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an (F, 3) integer array, got {f.dtype} {f.shape}.")
    if f.size and (f.min() < 0 or f.max() >= n_verts):
        raise ValueError(f"faces index vertices outside [0, {n_verts}); is n_verts right?")
    i = np.concatenate((f[:, 0], f[:, 1], f[:, 2]))
    j = np.concatenate((f[:, 1], f[:, 2], f[:, 0]))
    adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_verts, n_verts)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)  # each undirected edge once, both ways
    deg = np.asarray(adj.sum(axis=1)).ravel()
    inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
    return sp.csr_matrix(sp.diags((deg > 0).astype(np.float64)) - sp.diags(inv) @ adj)


def skin_acceleration(skinned_verts: torch.Tensor, fps: float = 60.0) -> torch.Tensor:
    """Acceleration of the skinned vertices by central finite differences.

    skinned_verts: (N, V, 3) metres, posed undeformed vertices at ``fps`` frames/s.
    Returns (N, V, 3) float64, metres/s^2: a_t = (x_{t+1} - 2 x_t + x_{t-1}) fps^2.

    At the ends the motion is extended at constant velocity (x_{-1} = 2 x_0 - x_1), so
    a_0 = a_{N-1} = 0: whatever uniform motion came before the clip, tissue that starts
    relaxed is in equilibrium with it (Galilean invariance). The simulation holds a_t
    over the step from frame t to t + 1: a_t is the constant acceleration of the
    parabola through x_{t-1}, x_t, x_{t+1}, so frame t + 1 never looks further ahead
    than itself.
    """
    check_shape("skinned_verts", skinned_verts, (-1, -1, 3))
    x = skinned_verts.detach().to(torch.float64)
    acc = torch.zeros_like(x)
    if x.shape[0] >= 3:
        acc[1:-1] = (x[2:] - 2.0 * x[1:-1] + x[:-2]) * fps**2
    return acc


def oscillator_coefficients(omega, zeta, h: float):
    """The exact flow of the free damped oscillator e'' = -omega^2 e - 2 zeta omega e' over h.

    omega: (V,) or scalar, natural angular frequencies, rad/s, > 0.
    zeta: (V,) or scalar, damping ratios in [0, 1) (0 = undamped; 1, critical damping, is
        excluded: the damped frequency omega_d below would be 0).
    h: the step, seconds, >= 0.
    Returns (a11, a12, a21, a22), float64 arrays of the broadcast shape of omega and zeta:
    the matrix that takes (e, e') at time 0 to (e, e') at time h. With sigma = zeta omega
    and omega_d = omega sqrt(1 - zeta^2), E = exp(-sigma h), cos = cos(omega_d h) and
    S = sin(omega_d h) / omega_d,
        e(h)  = E [(cos + sigma S) e + S e']
        e'(h) = E [-omega^2 S e + (cos - sigma S) e']
    """
    omega = np.asarray(omega, dtype=np.float64)
    zeta = np.asarray(zeta, dtype=np.float64)
    if not np.all(omega > 0):
        raise ValueError("omega must be > 0 rad/s everywhere (2 pi x frequency in Hz).")
    if not np.all((zeta >= 0) & (zeta < 1)):
        raise ValueError("zeta must be in [0, 1) everywhere: the oscillator is under-damped.")
    if not h >= 0:
        raise ValueError(f"h must be >= 0 seconds, got {h}.")
    sigma = zeta * omega
    omega_d = omega * np.sqrt(1.0 - zeta**2)
    decay = np.exp(-sigma * h)
    cos = decay * np.cos(omega_d * h)
    sin = decay * np.sin(omega_d * h) / omega_d
    return cos + sigma * sin, sin, -(omega**2) * sin, cos - sigma * sin


def _flow(coefficients, s, v, p):
    """Apply the free flow to the deviation e = s - p from the static deflection p."""
    a11, a12, a21, a22 = coefficients
    e = s - p
    return a11 * e + a12 * v + p, a21 * e + a22 * v


def oscillator_step(s, v, u, omega, zeta, h: float):
    """One exact step of the damped oscillator s'' = -omega^2 s - 2 zeta omega s' + u.

    s: offsets, metres. v: their velocities, metres/s. u: the forcing, metres/s^2, held
        constant over the step. omega: rad/s, > 0. zeta: damping ratios in [0, 1).
        All numpy arrays (or scalars) that broadcast together, e.g. one entry per vertex.
    h: the step, seconds, >= 0.
    Returns (s_next, v_next), float64 arrays of the broadcast shape: the solution at time
    h. Under constant u the oscillator settles at the static deflection p = u / omega^2,
    and e = s - p obeys the free oscillator (see `oscillator_coefficients`). The step is
    exact for any h: it adds no numerical damping (implicit Euler does) and no energy
    (explicit Euler does).
    """
    omega = np.asarray(omega, dtype=np.float64)
    s, v, u = (np.asarray(x, dtype=np.float64) for x in (s, v, u))
    return _flow(oscillator_coefficients(omega, zeta, h), s, v, u / omega**2)


def integrate_oscillators(forcing: np.ndarray, params: TissueParams, fps: float = 60.0):
    """Integrate s'' = -omega^2 s - 2 zeta omega s' - kappa L s + u from rest.

    forcing: (N, V) u in metres/s^2 (for the tissue, u = -gain (n . a)); u[t] acts
        on the step from frame t to t + 1 and is held constant over it.
    params: TissueParams with V vertices (gain is not used here: it is inside u).
    fps: frames per second.
    Returns (N, V) float64 offsets s in metres, s[0] = 0, no soft limit.

    Each frame is cut into n substeps of length h with h sqrt(max omega^2 + 2 kappa) <= 1.
    A substep is a Strang splitting: v -= h/2 kappa L s; exact damped-oscillator flow of
    every vertex for h under constant u (`oscillator_step`); v -= h/2 kappa L s. With
    kappa = 0 this reproduces the analytic response exactly, whatever the step.
    """
    u = np.asarray(forcing, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != params.num_verts:
        raise ValueError(
            f"forcing must have shape (N, {params.num_verts}) to match params, got {u.shape}."
        )
    if fps <= 0:
        raise ValueError(f"fps must be > 0 (frames per second), got {fps}.")
    dt = 1.0 / fps
    omega = params.omega
    stiffest = math.sqrt(float(omega.max()) ** 2 + 2.0 * params.kappa)
    n_sub = max(1, math.ceil(dt * stiffest / _MAX_STEP_PHASE))
    h = dt / n_sub
    # The coefficients of oscillator_step, computed once for all frames and substeps.
    flow = oscillator_coefficients(omega, params.zeta, h)
    half_kick = 0.5 * h * params.kappa * params.laplacian

    s = np.zeros(params.num_verts)
    v = np.zeros(params.num_verts)
    out = np.zeros_like(u)
    for t in range(u.shape[0] - 1):
        p = u[t] / omega**2
        for _ in range(n_sub):
            if params.kappa:
                v = v - half_kick @ s
            s, v = _flow(flow, s, v, p)
            if params.kappa:
                v = v - half_kick @ s
        out[t + 1] = s
    return out


def simulate(
    skinned_verts: torch.Tensor,
    normals: torch.Tensor,
    params: TissueParams,
    fps: float = 60.0,
) -> torch.Tensor:
    """Dynamic soft-tissue offsets along the posed normals for one motion clip.

    skinned_verts: (N, V, 3) metres, the posed template without dynamics (skinning only),
        at ``fps`` frames/s.
    normals: (N, V, 3) unit outward normals of that posed template.
    params: TissueParams for the same V vertices (see `tissue_params`).
    Returns (N, V) float32 metres, positive outwards; the true surface is
    ``skinned_verts + offsets[..., None] * normals``. The tissue is at rest at frame 0,
    and offsets[t] depends on frames 0 .. t only.
    """
    check_shape("skinned_verts", skinned_verts, (-1, -1, 3))
    if skinned_verts.dim() != 3 or normals.shape != skinned_verts.shape:
        raise ValueError(
            f"skinned_verts and normals must both have shape (N, V, 3), got "
            f"{tuple(skinned_verts.shape)} and {tuple(normals.shape)}."
        )
    if skinned_verts.shape[1] != params.num_verts:
        raise ValueError(
            f"skinned_verts has {skinned_verts.shape[1]} vertices but params has "
            f"{params.num_verts}; build the params from the same template."
        )
    acc = skin_acceleration(skinned_verts, fps)
    n = normals.detach().to(torch.float64)
    drive = (n * acc).sum(-1).numpy()  # (N, V) normal component, m/s^2
    s = integrate_oscillators(-params.gain * drive, params, fps)
    m = params.max_offset
    return torch.from_numpy(m * np.tanh(s / m)).float()


def tissue_params(template: Template, subject: str | Subject | None = None) -> TissueParams:
    """The soft-tissue parameters of a subject on its template.

    template: a `data_synth.body.Template` (its faces, parts and soft_regions are used).
    subject: a SUBJECTS key or a Subject; defaults to the template's own subject.
    Returns TissueParams with V = template.num_verts.

    Per vertex, the region memberships m_r (normalised to sum at most 1 where regions
    overlap) blend the fat parameters of the regions with muscle for the remainder
    1 - sum m_r: omega = 2 pi (sum m_r f_r + (1 - sum m_r) f_muscle) x frequency_scale,
    zeta likewise x damping_scale, gain = sum m_r fat_gain_r + (1 - sum m_r) MUSCLE_GAIN.
    The gain fades to zero over the RIGID_PARTS with two steps of 1-ring averaging,
    so no seam of gain runs around the wrists, the ankles and the base of the head.
    The membrane stiffness is kappa = 4 c^2 / h^2, with c = WAVE_SPEED and h the mean
    edge length: on a regular triangle mesh, kappa L is then -c^2 times the Laplace-
    Beltrami operator.
    """
    subject = get_subject(template.name if subject is None else subject)
    n = template.num_verts
    lap = uniform_laplacian(template.faces, n)
    m = template.soft_regions.detach().double().numpy()
    m = m / np.maximum(m.sum(axis=1, keepdims=True), 1.0)
    muscle = 1.0 - m.sum(axis=1)
    freq = m @ np.asarray(REGION_FREQUENCY_HZ) + muscle * MUSCLE_FREQUENCY_HZ
    zeta = m @ np.asarray(REGION_DAMPING) + muscle * MUSCLE_DAMPING
    gain = m @ np.asarray(subject.fat_gain) + muscle * MUSCLE_GAIN
    rigid_ids = [PART_NAMES.index(p) for p in RIGID_PARTS]
    # Averaging the indicator of the jiggling parts keeps it exactly 0 inside rigid parts.
    moving = (~np.isin(template.parts.numpy(), rigid_ids)).astype(np.float64)
    for _ in range(2):
        moving = moving - lap @ moving  # one step of 1-ring averaging
    v = template.verts.detach().double().numpy()
    f = template.faces.numpy()
    edges = np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
    h = float(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1).mean())
    return TissueParams(
        omega=2.0 * np.pi * freq * subject.frequency_scale,
        zeta=np.clip(zeta * subject.damping_scale, 0.02, 0.95),
        gain=gain * np.clip(moving, 0.0, 1.0),
        laplacian=lap,
        kappa=4.0 * WAVE_SPEED**2 / h**2,
    )
