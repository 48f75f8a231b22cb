"""Checks for notebook 00, the jiggling-body dataset."""

from __future__ import annotations

import math

import numpy as np
import torch

from data_synth.softtissue import oscillator_step, skin_acceleration
from geometry3d import quat_from_axis_angle, quat_mul

from ._harness import Case, ExerciseFailed, run_cases

__all__ = ["check_quat_mul", "check_oscillator_step", "check_tissue_forcing"]


def _random_quats(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_from_axis_angle(torch.randn(n, 3, generator=g, dtype=torch.float64))


def check_quat_mul(func) -> None:
    """Exercise 0.1: the Hamilton product ``a * b`` of (w, x, y, z) quaternions."""
    x90 = quat_from_axis_angle(torch.tensor([[torch.pi / 2, 0.0, 0.0]], dtype=torch.float64))
    z90 = quat_from_axis_angle(torch.tensor([[0.0, 0.0, torch.pi / 2]], dtype=torch.float64))
    cases = [
        Case("identity times a rotation", (torch.tensor([[1.0, 0, 0, 0]]).double(), x90)),
        Case("90 deg about x, then 90 deg about z (order matters)", (z90, x90)),
        Case("90 deg about z, then 90 deg about x", (x90, z90)),
        Case("a batch of 8 random rotations", (_random_quats(8, 0), _random_quats(8, 1))),
        Case("batched over frames and joints (2, 24, 4)",
             (_random_quats(48, 2).reshape(2, 24, 4), _random_quats(48, 3).reshape(2, 24, 4))),
        Case("a non-unit quaternion (the product is bilinear)",
             (2.0 * _random_quats(4, 4), _random_quats(4, 5))),
    ]  # fmt: skip
    run_cases(
        "Exercise 0.1 (quat_mul)",
        func,
        quat_mul,
        cases,
        atol=1e-9,
        hint="the vector part is a_w b_v + b_w a_v + a_v x b_v; the cross product's order "
        "decides which rotation is applied first.",
    )


def check_oscillator_step(func) -> None:
    """Exercise 0.2: the exact step ``(s, v) -> (s(h), v(h))`` of a damped oscillator
    s'' = -omega^2 s - 2 zeta omega s' + u under constant forcing u."""
    w3 = 2 * math.pi * 3.0  # a 3 Hz fat oscillator
    rng = np.random.default_rng(0)
    n = 50
    batch = (
        rng.normal(0.0, 0.01, n),  # s, metres
        rng.normal(0.0, 0.2, n),  # v, metres/s
        rng.normal(0.0, 5.0, n),  # u, metres/s^2
        2 * math.pi * rng.uniform(2.0, 8.0, n),  # omega: fat to muscle
        rng.uniform(0.1, 0.5, n),  # zeta
        1.0 / 60.0,
    )

    def arr(*x):
        return np.array(x, dtype=np.float64)

    cases = [
        Case("free ringing from 2 cm, one frame at 60 fps",
             (arr(0.02), arr(0.0), arr(0.0), arr(w3), arr(0.15), 1 / 60)),
        Case("free ringing from an initial velocity of 0.5 m/s",
             (arr(0.0), arr(0.5), arr(0.0), arr(w3), arr(0.15), 1 / 60)),
        Case("a constant push of 5 m/s^2 from rest (s tends to u / omega^2)",
             (arr(0.0, 0.0), arr(0.0, 0.0), arr(5.0, 5.0), arr(w3, w3), arr(0.15, 0.15),
              1 / 60)),
        Case("a constant push held for 3 s: settled at u / omega^2",
             (arr(0.0), arr(0.0), arr(5.0), arr(w3), arr(0.3), 3.0)),
        Case("no damping (zeta = 0)",
             (arr(0.01), arr(0.1), arr(2.0), arr(w3), arr(0.0), 1 / 60)),
        Case("heavy damping (zeta = 0.95)",
             (arr(0.01), arr(0.1), arr(2.0), arr(w3), arr(0.95), 1 / 60)),
        Case("a batch of 50 vertices with their own omega, zeta, s, v, u", batch),
        Case("scalar omega and zeta shared by 3 vertices",
             (arr(0.01, 0.0, -0.01), arr(0.0, 0.1, 0.0), arr(0.0, 0.0, 3.0), w3, 0.2, 1 / 60)),
        Case("a long step, h = 0.5 s (one and a half periods of 3 Hz)",
             (arr(0.02), arr(0.0), arr(1.0), arr(w3), arr(0.1), 0.5)),
        Case("h = 0 changes nothing",
             (arr(0.02), arr(0.3), arr(1.0), arr(w3), arr(0.1), 0.0)),
    ]  # fmt: skip
    run_cases(
        "Exercise 0.2 (oscillator_step)",
        func,
        oscillator_step,
        cases,
        atol=1e-10,
        rtol=1e-8,
        hint="write e = s - u / omega^2, step e with the free solution (it rings at the damped "
        "frequency omega_d = omega sqrt(1 - zeta^2) and decays as exp(-zeta omega h)), then "
        "add u / omega^2 back; an Euler step is not exact.",
    )


check_oscillator_step.reference = oscillator_step  # `yours_or_reference`


def tissue_forcing(skinned, normals, gain, fps: float = 60.0) -> np.ndarray:
    """The forcing u = -gain (n . a) that `softtissue.simulate` hands to
    `softtissue.integrate_oscillators`, with the same arithmetic: (N, V) float64, m/s^2.

    skinned, normals: (N, V, 3) torch tensors (metres; unit normals) at ``fps`` frames/s.
    gain: (V,) dimensionless. The reference of Exercise 0.3 (tests/test_softtissue.py
    checks that `simulate` is `integrate_oscillators` driven by it).
    """
    acc = skin_acceleration(skinned, fps)  # (N, V, 3) m/s^2, zero at the two ends
    n = normals.detach().to(torch.float64)
    return -np.asarray(gain, dtype=np.float64) * (n * acc).sum(-1).numpy()


def _unit(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1)


def _smooth_clip(n_frames: int, n_verts: int, seed: int, dtype=torch.float64, height=1.0):
    """A random smooth motion: (N, V, 3) vertices around ``height`` metres, moving a few
    centimetres per frame with accelerations of a few g; (N, V, 3) unit normals that turn
    slowly; (V,) gains in [0.1, 1]."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n_frames, dtype=torch.float64)[:, None, None] / 60.0
    rest = torch.randn(1, n_verts, 3, generator=g, dtype=torch.float64) * 0.2
    rest[..., 1] += height
    amp = torch.randn(1, n_verts, 3, generator=g, dtype=torch.float64) * 0.02
    freq = 2 * math.pi * (1.0 + 3.0 * torch.rand(1, n_verts, 3, generator=g, dtype=torch.float64))
    phase = 2 * math.pi * torch.rand(1, n_verts, 3, generator=g, dtype=torch.float64)
    drift = torch.randn(1, n_verts, 3, generator=g, dtype=torch.float64) * 0.5  # m/s
    x = rest + drift * t + amp * torch.sin(freq * t + phase)
    n0 = torch.randn(1, n_verts, 3, generator=g, dtype=torch.float64)
    dn = torch.randn(1, n_verts, 3, generator=g, dtype=torch.float64)
    normals = _unit(n0 + 2.0 * dn * t)
    gain = 0.1 + 0.9 * torch.rand(n_verts, generator=g, dtype=torch.float64).numpy()
    return x.to(dtype), normals.to(dtype), gain


# The six vertices of an octahedron of radius 15 cm around the pelvis height: their outward
# normals are +-x, +-y, +-z, so n . a can be read off the acceleration.
_OCTA = torch.tensor(
    [[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=torch.float64
)
_OCTA_GAIN = np.array([0.5, 0.5, 0.8, 0.8, 0.3, 0.3])


def _moved_octahedron(positions: torch.Tensor):
    """(N, 6, 3) octahedron translated to ``positions`` (N, 3), and its (N, 6, 3) normals."""
    verts = 0.15 * _OCTA[None] + positions[:, None, :] + torch.tensor([0.0, 1.0, 0.0]).double()
    return verts, _OCTA[None].expand(len(positions), -1, -1).clone()


def _spinning_octahedron(n_frames: int, turns_per_s: float, fps: float):
    """(N, 6, 3) octahedron spinning about the vertical (y) axis, and its turning normals."""
    angle = 2 * math.pi * turns_per_s * torch.arange(n_frames, dtype=torch.float64) / fps
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    d = _OCTA[None].expand(n_frames, -1, -1)
    normals = torch.stack(
        (c * d[..., 0] + s * d[..., 2], d[..., 1], -s * d[..., 0] + c * d[..., 2]), dim=-1
    )
    return 0.15 * normals + torch.tensor([0.0, 1.0, 0.0]).double(), normals


def _tissue_forcing_cases() -> list[Case]:
    fps = 60.0
    t = torch.arange(10, dtype=torch.float64)[:, None] / fps
    d = _unit(torch.tensor([1.0, 2.0, -2.0], dtype=torch.float64))  # a tilted direction
    still = _moved_octahedron(torch.zeros(10, 3, dtype=torch.float64))
    glide = _moved_octahedron(torch.tensor([1.5, 0.0, -0.5]).double() * t)
    fall = _moved_octahedron(
        torch.tensor([0.3, 0.0, 0.0]).double() * t
        - 0.5 * 9.81 * t**2 * torch.tensor([0.0, 1.0, 0.0]).double()
    )
    t30 = torch.arange(10, dtype=torch.float64)[:, None] / 30.0
    push = _moved_octahedron(0.4 * t30 * d + 0.5 * 4.0 * t30**2 * d)
    rigid = np.array([0.5, 0.0, 0.8, 0.0, 0.3, 0.3])
    clip = _smooth_clip(12, 7, seed=0)
    clip32 = _smooth_clip(12, 7, seed=3, dtype=torch.float32)
    return [
        Case("a still body: no acceleration, no forcing", (*still, _OCTA_GAIN, fps)),
        Case("gliding at a constant 1.6 m/s: still no forcing (only acceleration counts)",
             (*glide, _OCTA_GAIN, fps)),
        Case("falling freely (a = 9.81 m/s^2 down, along -y): u = +9.81 gain n_y inside "
             "the clip, 0 at its first and last frame", (*fall, _OCTA_GAIN, fps)),
        Case("pushed at 4 m/s^2 along the tilted direction (1, 2, -2) / 3, at 30 fps: "
             "u = -4 gain (n . d) inside the clip, 0 at its ends", (*push, _OCTA_GAIN, 30.0)),
        Case("spinning about the vertical axis at 1 turn/s: the skin accelerates inwards "
             "(centripetal), so u > 0 on the four sides, 0 on top and bottom",
             (*_spinning_octahedron(10, 1.0, fps), _OCTA_GAIN, fps)),
        Case("two rigid vertices (gain 0) while falling", (*fall, rigid, fps)),
        Case("a random smooth motion: 12 frames, 7 vertices, turning normals, own gains",
             (*clip, fps)),
        Case("the same motion filmed at 120 fps", (*_smooth_clip(12, 7, seed=1), 120.0)),
        Case("a clip of 3 frames: only the middle one has a frame on each side",
             (*_smooth_clip(3, 4, seed=2), fps)),
        Case("a clip of 2 frames: no frame has both neighbours, so u = 0",
             (*_smooth_clip(2, 4, seed=2), fps)),
        Case("float32 vertices and normals, as pose_template returns them", (*clip32, fps)),
    ]  # fmt: skip


def _as_array(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
    return np.asarray(x, dtype=np.float64)


def _tissue_forcing_mistake(func) -> str | None:
    """What a wrong ``tissue_forcing`` most likely does, from its answer on one random
    clip (float64, then float32); None when it is none of the mistakes known here."""
    skinned, normals, gain = _smooth_clip(9, 5, seed=7)
    fps = 60.0
    try:
        got = _as_array(func(skinned.clone(), normals.clone(), gain.copy(), fps))
    except Exception:
        return None
    n_frames, n_verts = skinned.shape[:2]
    if got.shape == (n_frames, n_verts, 3):
        return (
            "you returned a vector per vertex: the tissue moves along its normal only, so it "
            "feels only the component of the acceleration along the normal, n . a, one number "
            "per vertex and frame."
        )
    if got.shape != (n_frames, n_verts):
        return None
    x, n = skinned.numpy(), normals.numpy()
    second = np.zeros_like(x)  # x_{t+1} - 2 x_t + x_{t-1}, metres per frame^2
    second[1:-1] = x[2:] - 2 * x[1:-1] + x[:-2]
    acc = second * fps**2

    def u(a):  # the forcing of an acceleration (N, V, 3), or of a drive (N, V)
        return -gain * (a if a.ndim == 2 else (n * a).sum(-1))

    right = u(acc)
    forward, backward = np.zeros_like(x), np.zeros_like(x)
    forward[:-2], backward[2:] = second[1:-1] * fps**2, second[1:-1] * fps**2
    grad = np.gradient(np.gradient(x, 1 / fps, axis=0), 1 / fps, axis=0)
    copied, padded = acc.copy(), acc.copy()
    copied[0], copied[-1] = acc[1], acc[-2]
    padded[0], padded[-1] = (x[1] - 2 * x[0]) * fps**2, (x[-2] - 2 * x[-1]) * fps**2
    wrapped = (np.roll(x, -1, 0) - 2 * x + np.roll(x, 1, 0)) * fps**2
    ends = (
        "the first and last frames: each has a frame on one side only; beyond the clip the "
        "motion goes on at constant velocity, so their acceleration, and u, is 0 (tissue that "
        "starts relaxed stays in equilibrium with whatever uniform motion came before)."
    )
    one_sided = (
        "a one-sided second difference (forward: frames t, t+1, t+2; or backward: t-2, t-1, "
        "t): that is the acceleration of frame t+1 (or t-1), one frame off. The acceleration "
        "at frame t itself is the central difference, over frames t-1, t and t+1."
    )
    mistakes = [
        ("", right),
        (one_sided, u(forward)),
        (one_sided, u(backward)),
        ("the first difference taken twice with central differences (np.gradient twice): it "
         "spans frames t-2 .. t+2 and smooths the acceleration; take the second difference "
         "over t-1, t, t+1 directly.", u(grad)),
        ("the length of the acceleration, |a|: the tissue moves along its normal, so only the "
         "component of the acceleration along the normal, n . a (with its sign), drives it.",
         -gain * np.linalg.norm(acc, axis=-1)),
        ("metres per frame^2 instead of metres per s^2: a second difference over frames "
         "is divided by (1/fps)^2, i.e. multiplied by fps^2.", u(second)),
        ("multiplied by fps instead of fps^2: a second difference is divided by the frame "
         "time squared, (1/fps)^2.", u(second * fps)),
        ("multiplied by (1/fps)^2 instead of divided by it: the acceleration is in m/s^2, "
         "the second difference times fps^2.", u(second / fps**2)),
        ("the gain is missing: each vertex responds to n . a with its own gain (0 = rigid).",
         -(n * acc).sum(-1)),
        (ends, u(copied)),
        (ends, u(padded)),
        (ends, u(wrapped)),
    ]  # fmt: skip
    sign = (
        "the sign: inertia makes the tissue lag behind the skin, so when the skin accelerates "
        "outwards (n . a > 0) the tissue is pushed inwards, u < 0."
    )

    def close(a, b):
        return np.allclose(a, b, rtol=1e-6, atol=1e-9)

    for flip, prefix in ((1.0, ""), (-1.0, sign)):
        for msg, want in mistakes:
            if close(got, flip * want):
                if not msg and not prefix:
                    return _float32_mistake(func)
                return f"{prefix} Also {msg}" if prefix and msg else prefix or msg
        inner = slice(1, n_frames - 1)
        if close(got[inner], flip * right[inner]):  # right inside, wrong at the ends
            return f"{prefix} Also {ends}" if prefix else ends
    return None


def _float32_mistake(func) -> str | None:
    skinned, normals, gain = _smooth_clip(9, 5, seed=7, dtype=torch.float32)
    try:
        got = _as_array(func(skinned.clone(), normals.clone(), gain.copy(), 60.0))
    except Exception:
        return None
    want = tissue_forcing(skinned, normals, gain, 60.0)
    if got.shape == want.shape and not np.allclose(got, want, rtol=1e-7, atol=1e-9):
        return (
            "right on float64 vertices, not on float32 ones: compute in float64 (float32 "
            "rounds a position at 1 m by up to 6e-8 m, and a second difference times fps^2 "
            "turns that into errors of a few 1e-4 m/s^2 at 60 fps)."
        )
    return None


def check_tissue_forcing(func) -> None:
    """Exercise 0.3: the forcing u = -gain (n . a) of every vertex and frame, from the skin's
    acceleration by finite differences over frames."""
    try:
        run_cases(
            "Exercise 0.3 (tissue_forcing)", func, tissue_forcing, _tissue_forcing_cases(),
            atol=1e-9, rtol=1e-7,
        )  # fmt: skip
    except ExerciseFailed as err:
        mistake = _tissue_forcing_mistake(func)
        hint = mistake or (
            "u[t] is -gain times the component along the normal of the skin's acceleration at "
            "frame t itself, in m/s^2 (a second difference over frames times fps^2), 0 at the "
            "first and last frames, computed in float64."
        )
        label = "looks like" if mistake else "hint"
        raise ExerciseFailed(f"{err}\n  {label}: {hint}") from err.__cause__


check_tissue_forcing.reference = tissue_forcing  # `yours_or_reference`
