"""Procedural motions at 60 fps: the analogue of the DFaust / AMASS sequences.

A motion is a sequence of poses of the 24-joint skeleton (`data_synth.skeleton`):
one local rotation per joint, quaternion (w, x, y, z), relative to the rest pose,
plus a root translation in metres relative to the rest root position. The rest pose
is the template's A-pose (legs straight, arms out about 45 degrees below horizontal),
so the identity rotation everywhere means "standing at rest".

Each motion is a few smooth periodic joint-angle curves (sums of sines, raised
cosines) multiplied by an envelope that ramps in from rest, so the soft-tissue
simulation starts relaxed, and, when rest frames are appended, back out to rest.
Hops are ballistic: the flight time follows from the hop height (t_f = sqrt(8 h / g)),
and the ground contact is a half-sine ground reaction force that turns the falling
body around; that fast landing is what makes fat jiggle. Everything is C2 in time
(the root height is C2, the joint angles are smooth), so finite-difference
accelerations are bounded.

Anatomical axes in the rest frame (+y up, +z forward, +x to the body's left), written
for the left side; the right side is the mirror image (a rotation vector (x, y, z)
mirrors to (x, -y, -z) across the x = 0 plane):
  hip flexion (thigh forward) -x, hip abduction (leg out) +z, knee flexion +x,
  ankle plantarflexion (toes down) +x, shoulder abduction (arm up) +z, shoulder
  flexion (arm forward) -y, elbow flexion about the axis perpendicular to the A-pose
  upper arm and to the forward direction, spine forward bend +x, twist to the left +y.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from data_synth.skeleton import JOINT_INDEX, NUM_JOINTS
from geometry3d import quat_from_axis_angle

__all__ = ["MOTION_NAMES", "Motion", "make_motion", "GRAVITY"]

GRAVITY = 9.81  # m/s^2
DEG = math.pi / 180.0
# Thigh and shank length used to lower the pelvis when both knees bend with the feet
# flat under the hips; close to the tutorial template's legs, and only the depth of
# a squat depends on it.
LEG_SEGMENT_M = 0.42
MIN_CONTACT_S = 0.12  # shortest ground contact of a hop: shorter would mean > 10 g landings

_HIP_FLEX = np.array([-1.0, 0.0, 0.0])
_HIP_ABD = np.array([0.0, 0.0, 1.0])
_KNEE_FLEX = np.array([1.0, 0.0, 0.0])
_ANKLE_PLANTAR = np.array([1.0, 0.0, 0.0])
_SHOULDER_ABD = np.array([0.0, 0.0, 1.0])
_SHOULDER_FLEX = np.array([0.0, -1.0, 0.0])
# The left forearm points along (1, -1, 0)/sqrt(2) in the A-pose; flexion swings it
# towards +z, i.e. about axis d x z.
_ELBOW_FLEX = np.array([-1.0, -1.0, 0.0]) / math.sqrt(2.0)
_COLLAR_UP = np.array([0.0, 0.0, 1.0])
_BEND_FWD = np.array([1.0, 0.0, 0.0])
_TWIST_LEFT = np.array([0.0, 1.0, 0.0])
_LEAN_LEFT = np.array([0.0, 0.0, -1.0])
_MIRROR = np.array([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Motion:
    """A pose sequence.

    name: one of MOTION_NAMES. fps: frames per second.
    local_quats: (N, 24, 4) float32 unit quaternions (w, x, y, z), w >= 0, each joint
        relative to its parent in the rest pose; frame 0 is the rest pose (identity).
    root_trans: (N, 3) float32 metres, pelvis displacement from its rest position.
    n_active: frames of motion before the appended rest frames (N - n_active of them).
    params: the jittered values actually used: amplitude, tempo (both dimensionless
        multipliers), base frequency in Hz and phase in radians.
    """

    name: str
    fps: float
    local_quats: torch.Tensor
    root_trans: torch.Tensor
    n_active: int
    params: dict[str, float] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.local_quats.shape[0])


class _Pose:
    """Accumulates per-joint rotation vectors (N, 24, 3) and the root translation (N, 3).

    Components are summed as rotation vectors rather than composed as rotations: for
    the moderate angles used here the difference is small, and a sum of smooth curves
    stays smooth, which is the property the soft-tissue simulation needs.
    """

    def __init__(self, n: int):
        self.aa = np.zeros((n, NUM_JOINTS, 3))
        self.root = np.zeros((n, 3))

    def rot(self, joint: str, axis: np.ndarray, angle) -> None:
        self.aa[:, JOINT_INDEX[joint]] += np.asarray(angle, dtype=float)[..., None] * axis

    def limb(self, side: str, joint: str, axis: np.ndarray, angle) -> None:
        """Rotate ``{side}_{joint}``; ``axis`` is written for the left side."""
        self.rot(f"{side}_{joint}", axis if side == "left" else axis * _MIRROR, angle)

    def bend_legs(self, knee, sides=("left", "right"), move_root: bool = True) -> None:
        """Knee flexion ``knee`` (radians, scalar or (N,)) with the feet flat under the hips.

        The thigh flexes by knee/2 and the ankle by -knee/2, so thigh and shank form an
        isosceles triangle and the pelvis drops by 2 L (1 - cos(knee / 2)). Hops pass
        ``move_root=False``: their root height already comes from the ballistics.
        """
        for side in sides:
            self.limb(side, "hip", _HIP_FLEX, 0.5 * knee)
            self.limb(side, "knee", _KNEE_FLEX, knee)
            self.limb(side, "ankle", _ANKLE_PLANTAR, -0.5 * knee)
        if move_root:
            self.root[:, 1] -= 2.0 * LEG_SEGMENT_M * (1.0 - np.cos(0.5 * np.asarray(knee)))


def _raised(x) -> np.ndarray:
    """(1 + cos x) / 2: 1 at x = 0, 0 at x = pi; smooth and periodic."""
    return 0.5 * (1.0 + np.cos(x))


def _hop(psi: np.ndarray, period_s: float, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Root height of periodic ballistic hops and the knee bend that absorbs each landing.

    psi: (N,) hop phase, radians; psi = 0 (mod 2 pi) is the middle of ground contact.
    period_s: seconds per hop. height_m: apex height above the touchdown height.
    Returns (y (N,) metres, knee (N,) radians).

    Flight is free fall (acceleration -g); contact lasts t_c = period - t_f with a
    half-sine ground reaction a(u) = -g + A sin(pi u / t_c), A = pi g period / (2 t_c),
    which returns exactly the momentum lost in flight (take-off speed = landing speed):
    a spring-mass hopper. The acceleration is continuous, so y is C2. During contact
    y < 0 (the pelvis sinks by `dip`); the knee bend peaks at mid-contact with the angle
    whose pelvis drop (see _Pose.bend_legs) equals `dip`, and straightens in flight.
    """
    height_m = min(height_m, GRAVITY * (period_s - MIN_CONTACT_S) ** 2 / 8.0)
    t_f = math.sqrt(8.0 * height_m / GRAVITY)
    t_c = period_s - t_f
    v0 = 0.5 * GRAVITY * t_f
    peak = math.pi * GRAVITY * period_s / (2.0 * t_c)
    w = math.pi / t_c

    def height(u):  # u: seconds since touchdown, in [0, period)
        contact = -v0 * u - 0.5 * GRAVITY * u**2 + peak / w * (u - np.sin(w * u) / w)
        uf = u - t_c
        return np.where(u < t_c, contact, v0 * uf - 0.5 * GRAVITY * uf**2)

    y = height(((psi / (2.0 * math.pi)) % 1.0 * period_s + 0.5 * t_c) % period_s)
    dip = -float(height(np.asarray(0.5 * t_c)))
    # drop = 2 L (1 - cos(knee / 2)) = 4 L sin^2(knee / 4); writing the drop as
    # dip * raised(psi)^2 makes knee = 4 asin(raised * sqrt(dip / 4L)), smooth in psi.
    knee = 4.0 * np.arcsin(_raised(psi) * math.sqrt(min(dip / (4.0 * LEG_SEGMENT_M), 1.0)))
    return y, knee


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """Quintic 6x^5 - 15x^4 + 10x^3 on [0, 1]: zero first and second derivatives at both ends."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (x * (6.0 * x - 15.0) + 10.0)


# Each motion: (base frequency in Hz, builder). A builder gets the phase ph (N,) in
# radians, the frequency f in Hz (after tempo jitter) and the amplitude multiplier a,
# and fills a _Pose. Angles are the amplitude-1 values in radians.
_Builder = Callable[[_Pose, np.ndarray, float, float], None]


def _chicken_wings(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Hands tucked near the chest, elbows flapping up and down like wings; the body
    # bobs twice per flap.
    for side in ("left", "right"):
        p.limb(side, "elbow", _ELBOW_FLEX, 110 * DEG * min(a, 1.2))
        p.limb(side, "shoulder", _SHOULDER_FLEX, 20 * DEG)
        p.limb(side, "shoulder", _SHOULDER_ABD, a * (-15 * DEG + 40 * DEG * np.sin(ph)))
        p.limb(side, "collar", _COLLAR_UP, a * 6 * DEG * np.sin(ph))
    p.bend_legs(a * 10 * DEG * _raised(2.0 * ph))


def _running_on_spot(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # One cycle = two steps; a short flight phase per step.
    for side, shift in (("left", 0.0), ("right", math.pi)):
        lift = _raised(ph + shift - math.pi / 2) ** 2
        p.limb(side, "hip", _HIP_FLEX, a * 55 * DEG * lift)
        p.limb(side, "knee", _KNEE_FLEX, a * (10 * DEG + 85 * DEG * lift))
        p.limb(side, "ankle", _ANKLE_PLANTAR, a * 20 * DEG * lift)
        p.limb(side, "elbow", _ELBOW_FLEX, 80 * DEG)
        p.limb(side, "shoulder", _SHOULDER_ABD, -30 * DEG)
        # the arm swings against the leg of the same side
        p.limb(side, "shoulder", _SHOULDER_FLEX, -a * 30 * DEG * np.sin(ph + shift))
    p.rot("pelvis", _TWIST_LEFT, a * 5 * DEG * np.sin(ph))
    p.rot("spine2", _TWIST_LEFT, -a * 5 * DEG * np.sin(ph))
    y, knee = _hop(2.0 * ph, 0.5 / f, a * 0.05)
    p.bend_legs(knee, move_root=False)
    p.root[:, 1] += y


def _jumping_jacks(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Arms from the sides to overhead and legs apart, hopping at each change.
    spread = 1.0 - _raised(ph)
    y, knee = _hop(2.0 * ph, 0.5 / f, a * 0.06)
    for side in ("left", "right"):
        p.limb(side, "shoulder", _SHOULDER_ABD, -35 * DEG + a * 145 * DEG * spread)
        p.limb(side, "elbow", _ELBOW_FLEX, 15 * DEG)
        p.limb(side, "hip", _HIP_ABD, 3 * DEG + a * 14 * DEG * spread)
    p.bend_legs(knee, move_root=False)
    p.root[:, 1] += y


def _one_leg_jump(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Hops on the left leg; the right leg is held bent; the arms help the balance.
    y, knee = _hop(ph, 1.0 / f, a * 0.10)
    p.bend_legs(knee, sides=("left",), move_root=False)
    p.limb("right", "hip", _HIP_FLEX, 35 * DEG + a * 8 * DEG * np.sin(ph))
    p.limb("right", "knee", _KNEE_FLEX, 80 * DEG + a * 10 * DEG * np.sin(ph))
    for side in ("left", "right"):
        p.limb(side, "shoulder", _SHOULDER_ABD, 10 * DEG + a * 12 * DEG * _raised(ph) ** 2)
        p.limb(side, "elbow", _ELBOW_FLEX, 30 * DEG)
    p.rot("pelvis", _LEAN_LEFT, 4 * DEG)
    p.root[:, 0] += 0.04  # weight over the stance (left) foot
    p.root[:, 1] += y


def _one_leg_loose(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Standing on the left leg, the right leg swings loosely from the hip; the knee
    # lags the thigh, as a dangling shank does.
    p.limb("right", "hip", _HIP_FLEX, a * (20 * DEG + 30 * DEG * np.sin(ph)))
    p.limb("right", "hip", _HIP_ABD, a * 8 * DEG * np.sin(2.0 * ph))
    p.limb("right", "knee", _KNEE_FLEX, a * (30 * DEG + 25 * DEG * np.sin(ph - 0.9)))
    p.bend_legs(a * 10 * DEG * _raised(2.0 * ph), sides=("left",))
    p.rot("pelvis", _LEAN_LEFT, 3 * DEG)
    p.root[:, 0] += 0.04
    for side in ("left", "right"):
        p.limb(side, "shoulder", _SHOULDER_ABD, 8 * DEG)


def _shake_arms(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Fast, loose shaking of both arms; the knees bounce a little with it.
    for side, shift in (("left", 0.0), ("right", 0.6)):
        p.limb(side, "shoulder", _SHOULDER_ABD, a * 14 * DEG * np.sin(ph + shift))
        p.limb(side, "shoulder", _SHOULDER_FLEX, a * 8 * DEG * np.sin(ph + shift + 1.2))
        p.limb(side, "elbow", _ELBOW_FLEX, a * (25 * DEG + 18 * DEG * np.sin(ph + shift + 0.5)))
        p.limb(side, "wrist", _ELBOW_FLEX, a * 15 * DEG * np.sin(ph + shift + 1.0))
    p.bend_legs(a * 8 * DEG * _raised(ph))


def _hips(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Hip circles: the pelvis sways and tilts, the chest counter-rotates to stay upright
    # and the thighs counter-rotate so the feet stay planted.
    tilt = a * np.stack((6 * DEG * np.cos(ph), 10 * DEG * np.sin(ph), 8 * DEG * np.sin(ph)), -1)
    p.aa[:, JOINT_INDEX["pelvis"]] += tilt
    for joint, share in (("spine1", 0.5), ("spine2", 0.3), ("spine3", 0.2)):
        p.aa[:, JOINT_INDEX[joint]] -= share * tilt
    for side in ("left", "right"):
        p.aa[:, JOINT_INDEX[f"{side}_hip"]] -= tilt
        p.limb(side, "shoulder", _SHOULDER_ABD, -20 * DEG)
    p.root[:, 0] += a * 0.05 * np.sin(ph)
    p.root[:, 2] += a * 0.03 * np.cos(ph)


def _knees(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Quick knee bends (bounces) with the feet flat and the arms forward for balance.
    knee = a * 55 * DEG * (1.0 - _raised(ph))
    p.bend_legs(knee)
    for side in ("left", "right"):
        p.limb(side, "shoulder", _SHOULDER_FLEX, 0.6 * knee)
    p.rot("spine1", _BEND_FWD, 0.25 * knee)


def _light_hopping(p: _Pose, ph: np.ndarray, f: float, a: float) -> None:
    # Small two-footed hops, arms hanging loose.
    y, knee = _hop(ph, 1.0 / f, a * 0.05)
    p.bend_legs(knee, move_root=False)
    for side in ("left", "right"):
        p.limb(side, "shoulder", _SHOULDER_ABD, -25 * DEG + a * 6 * DEG * _raised(ph) ** 2)
        p.limb(side, "elbow", _ELBOW_FLEX, 20 * DEG)
    p.root[:, 1] += y


_MOTIONS: dict[str, tuple[float, _Builder]] = {
    "chicken_wings": (1.6, _chicken_wings),
    "running_on_spot": (1.5, _running_on_spot),
    "jumping_jacks": (1.1, _jumping_jacks),
    "one_leg_jump": (2.2, _one_leg_jump),
    "one_leg_loose": (1.7, _one_leg_loose),
    "shake_arms": (3.5, _shake_arms),
    "hips": (1.0, _hips),
    "knees": (1.2, _knees),
    "light_hopping": (2.6, _light_hopping),
}
MOTION_NAMES: tuple[str, ...] = tuple(_MOTIONS)


def make_motion(
    name: str,
    n_frames: int,
    fps: float = 60.0,
    seed: int = 0,
    amplitude: float = 1.0,
    tempo: float = 1.0,
    ramp_s: float = 0.4,
    hold_frames: int = 0,
) -> Motion:
    """Generate one motion clip.

    name: one of MOTION_NAMES.
    n_frames: frames of motion, ramps included; must cover both ramps.
    fps: frames per second (DFaust: 60).
    seed: draws the jitter: amplitude x U(0.85, 1.15), tempo x U(0.92, 1.08) and a
        phase in [0, 2 pi); the same seed always gives the same clip.
    amplitude: multiplier of joint angles, sways and hop heights (1 = typical).
    tempo: multiplier of the base frequency (1 = typical; 1.2 is 20 % faster).
    ramp_s: seconds of the smooth ramp from rest into the motion (quintic, so velocity
        and acceleration start at zero and the tissue starts relaxed).
    hold_frames: frames of exact rest appended after the motion, to watch the tissue
        settle. When > 0, the last ramp_s of the n_frames also ramp back out to rest;
        when 0, the clip ends in full motion, like a capture that was cut.
    Returns a Motion with n_frames + hold_frames frames; frame 0 is the rest pose.
    """
    if name not in _MOTIONS:
        raise ValueError(f"name must be one of {', '.join(MOTION_NAMES)}; got {name!r}.")
    if fps <= 0:
        raise ValueError(f"fps must be > 0 (frames per second), got {fps}.")
    if ramp_s <= 0:
        raise ValueError(f"ramp_s must be > 0 seconds (the clip starts from rest), got {ramp_s}.")
    if hold_frames < 0:
        raise ValueError(f"hold_frames must be >= 0, got {hold_frames}.")
    n_ramps = 2 if hold_frames > 0 else 1
    need = n_ramps * int(math.ceil(ramp_s * fps)) + 1
    if n_frames < need:
        raise ValueError(
            f"n_frames must be at least {need} to hold {n_ramps} ramp(s) of {ramp_s} s at "
            f"{fps} fps, got {n_frames}; pass more frames or a shorter ramp_s."
        )
    if not (0.2 <= amplitude <= 2.0 and 0.5 <= tempo <= 2.0):
        raise ValueError(
            f"amplitude must be in [0.2, 2] and tempo in [0.5, 2] (multipliers of a typical "
            f"motion), got amplitude={amplitude}, tempo={tempo}."
        )
    # the name enters the seed so that two motions with the same seed differ in jitter
    rng = np.random.default_rng((seed, MOTION_NAMES.index(name)))
    amp = amplitude * rng.uniform(0.85, 1.15)
    base_hz, build = _MOTIONS[name]
    freq = base_hz * tempo * rng.uniform(0.92, 1.08)
    phase = rng.uniform(0.0, 2.0 * math.pi)

    t = np.arange(n_frames) / fps
    pose = _Pose(n_frames)
    build(pose, 2.0 * math.pi * freq * t + phase, freq, amp)
    env = _smoothstep(t / ramp_s)
    if hold_frames > 0:
        env = env * _smoothstep(((n_frames - 1) / fps - t) / ramp_s)
    aa = np.concatenate((pose.aa * env[:, None, None], np.zeros((hold_frames, NUM_JOINTS, 3))))
    root = np.concatenate((pose.root * env[:, None], np.zeros((hold_frames, 3))))
    quats = quat_from_axis_angle(torch.from_numpy(aa))
    return Motion(
        name=name,
        fps=float(fps),
        local_quats=quats.float(),
        root_trans=torch.from_numpy(root).float(),
        n_active=n_frames,
        params={"amplitude": amp, "tempo": freq / base_hz, "freq_hz": freq, "phase": phase},
    )
