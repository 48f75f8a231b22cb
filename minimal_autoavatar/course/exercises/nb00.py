"""Checks for notebook 00, the jiggling-body dataset."""

from __future__ import annotations

import math

import numpy as np
import torch

from data_synth.softtissue import oscillator_step
from geometry3d import quat_from_axis_angle, quat_mul

from ._harness import Case, run_cases

__all__ = ["check_quat_mul", "check_oscillator_step"]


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
