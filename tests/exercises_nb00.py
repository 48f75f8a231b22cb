"""Reference solution and plausible mistakes for the oscillator check of notebook 00
(merged into tests/test_exercises.py, where check_quat_mul is listed)."""

from __future__ import annotations

import numpy as np

from data_synth import softtissue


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
