"""Reference solutions and plausible mistakes for the oscillator and forcing checks of
notebook 00 (merged into tests/test_exercises.py, where check_quat_mul is listed)."""

from __future__ import annotations

import numpy as np
import torch

from data_synth import softtissue
from minimal_autoavatar.course.exercises import nb00


def _explicit_euler(s, v, u, omega, zeta, h):  # forward Euler: gains energy, wrong phase
    a = -(omega**2) * s - 2 * zeta * omega * v + u
    return s + h * v, v + h * a


def _implicit_euler(s, v, u, omega, zeta, h):  # backward Euler: stable, but damps the jiggle
    # s1 = s + h v1 and v1 = v + h (-omega^2 s1 - 2 zeta omega v1 + u), solved for v1.
    v1 = (v + h * (u - omega**2 * s)) / (1 + 2 * zeta * omega * h + (omega * h) ** 2)
    return s + h * v1, v1


def _symplectic_euler(s, v, u, omega, zeta, h):  # semi-implicit Euler: stable, not exact
    v1 = v + h * (-(omega**2) * s - 2 * zeta * omega * v + u)
    return s + h * v1, v1


def _free_flow(s, v, p, omega, sigma, omega_d, h):
    """The exact-step formula with its ingredients passed in, to build the mistakes."""
    e, decay = s - p, np.exp(-sigma * h)
    c, sn = decay * np.cos(omega_d * h), decay * np.sin(omega_d * h) / omega_d
    return (c + sigma * sn) * e + sn * v + p, -(omega**2) * sn * e + (c - sigma * sn) * v


def _undamped_frequency(s, v, u, omega, zeta, h):  # rings at omega instead of omega_d
    return _free_flow(s, v, u / omega**2, omega, zeta * omega, omega, h)


def _no_static_deflection(s, v, u, omega, zeta, h):  # forgets that u moves the rest position
    return _free_flow(s, v, 0.0, omega, zeta * omega, omega * np.sqrt(1 - zeta**2), h)


def _damping_sign(s, v, u, omega, zeta, h):  # exp(+zeta omega h): the tissue is pumped
    return _free_flow(s, v, u / omega**2, omega, -zeta * omega, omega * np.sqrt(1 - zeta**2), h)


def _velocity_without_decay(s, v, u, omega, zeta, h):  # v(h) misses the factor exp(-sigma h)
    s1, v1 = softtissue.oscillator_step(s, v, u, omega, zeta, h)
    return s1, v1 * np.exp(zeta * omega * h)


CASES = {
    "check_oscillator_step": (
        softtissue.oscillator_step,
        [_explicit_euler, _implicit_euler, _symplectic_euler, _undamped_frequency,
         _no_static_deflection, _damping_sign, _velocity_without_decay],
    ),
}  # fmt: skip


# tissue_forcing: what a learner plausibly writes instead of -gain (n . a), a by central
# second differences over frames times fps^2, zero at the two ends, in float64.
def _second_difference(skinned):  # x_{t+1} - 2 x_t + x_{t-1} inside the clip, metres/frame^2
    x = skinned.double()
    out = torch.zeros_like(x)
    out[1:-1] = x[2:] - 2 * x[1:-1] + x[:-2]
    return out


def _forcing(acc, normals, gain):
    return -gain * (normals.double() * acc).sum(-1).numpy()


def _plus_sign(skinned, normals, gain, fps):  # forgets inertia: the tissue follows the skin
    return -nb00.tissue_forcing(skinned, normals, gain, fps)


def _forward_difference(skinned, normals, gain, fps):  # a_t from frames t, t+1, t+2
    x = skinned.double()
    acc = torch.zeros_like(x)
    acc[:-2] = (x[2:] - 2 * x[1:-1] + x[:-2]) * fps**2
    return _forcing(acc, normals, gain)


def _backward_difference(skinned, normals, gain, fps):  # a_t from frames t-2, t-1, t
    x = skinned.double()
    acc = torch.zeros_like(x)
    acc[2:] = (x[2:] - 2 * x[1:-1] + x[:-2]) * fps**2
    return _forcing(acc, normals, gain)


def _gradient_twice(skinned, normals, gain, fps):  # np.gradient of np.gradient: t-2 .. t+2
    x = skinned.double().numpy()
    acc = np.gradient(np.gradient(x, 1 / fps, axis=0), 1 / fps, axis=0)
    return _forcing(torch.from_numpy(acc), normals, gain)


def _acceleration_vector(skinned, normals, gain, fps):  # no projection on the normal
    return -torch.from_numpy(gain)[:, None] * _second_difference(skinned) * fps**2


def _acceleration_norm(skinned, normals, gain, fps):  # |a| instead of n . a
    return -gain * (_second_difference(skinned) * fps**2).norm(dim=-1).numpy()


def _per_frame_squared(skinned, normals, gain, fps):  # forgets the fps^2
    return _forcing(_second_difference(skinned), normals, gain)


def _fps_not_squared(skinned, normals, gain, fps):
    return _forcing(_second_difference(skinned) * fps, normals, gain)


def _ends_copied(skinned, normals, gain, fps):  # the first and last frames take their neighbour's
    acc = _second_difference(skinned) * fps**2
    if len(acc) >= 3:
        acc[0], acc[-1] = acc[1], acc[-2]
    return _forcing(acc, normals, gain)


def _ends_wrapped(skinned, normals, gain, fps):  # torch.roll: the clip treated as a loop
    x = skinned.double()
    acc = (x.roll(-1, 0) - 2 * x + x.roll(1, 0)) * fps**2
    return _forcing(acc, normals, gain)


def _no_gain(skinned, normals, gain, fps):
    return _forcing(_second_difference(skinned) * fps**2, normals, 1.0)


def _in_float32(skinned, normals, gain, fps):  # the differences in the vertices' own dtype
    x = skinned
    acc = torch.zeros_like(x)
    acc[1:-1] = (x[2:] - 2 * x[1:-1] + x[:-2]) * fps**2
    return -gain * (normals * acc).sum(-1).double().numpy()


CASES["check_tissue_forcing"] = (
    nb00.tissue_forcing,
    [_plus_sign, _forward_difference, _backward_difference, _gradient_twice,
     _acceleration_vector, _acceleration_norm, _per_frame_squared, _fps_not_squared,
     _ends_copied, _ends_wrapped, _no_gain, _in_float32],
)  # fmt: skip
