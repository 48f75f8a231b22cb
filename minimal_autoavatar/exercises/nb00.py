"""Checks for notebook 00, the jiggling-body dataset."""

from __future__ import annotations

import torch

from ..geometry import quat_from_axis_angle, quat_mul
from ._harness import Case, run_cases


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
