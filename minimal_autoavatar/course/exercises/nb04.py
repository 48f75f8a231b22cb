"""Checks for notebook 04, the IGR losses."""

from __future__ import annotations

import torch

from minimal_autoavatar.losses import eikonal_loss, offsurface_loss

from ._harness import Case, run_cases

__all__ = ["check_eikonal_loss", "check_offsurface_loss"]


def _randn(*shape: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=torch.float64)


def _unit(*shape: int, seed: int) -> torch.Tensor:
    x = _randn(*shape, seed=seed)
    return x / x.norm(dim=-1, keepdim=True)


def check_eikonal_loss(func) -> None:
    """Exercise 4.1: L_igr = mean over points of (||grad f(q)||_2 - 1)^2."""
    lengths = torch.tensor([0.5, 1.0, 2.0, 3.0], dtype=torch.float64)[:, None]
    cases = [
        Case("unit gradients (an exact SDF): 0", (_unit(100, 3, seed=0),)),
        Case("zero gradients (a constant f): 1", (torch.zeros(10, 3, dtype=torch.float64),)),
        Case("gradients of length 0.5, 1, 2, 3 along random directions",
             (lengths * _unit(4, 3, seed=1),)),
        Case("gradient (2, 0, 0): length 2, (2 - 1)^2 = 1",
             (torch.tensor([[2.0, 0.0, 0.0]], dtype=torch.float64),)),
        Case("a (3, 1) gradient of a single point (norm over the 3 components)",
             (torch.tensor([[0.3, 0.4, 1.2]], dtype=torch.float64),)),
        Case("random gradients of 200 points", (_randn(200, 3, seed=2),)),
        Case("batched over frames: (2, 50, 3), one mean over all", (_randn(2, 50, 3, seed=3),)),
        Case("frames with different lengths: 7 points of norm 2 and 3 of norm 1",
             (torch.cat((2 * _unit(7, 3, seed=4), _unit(3, 3, seed=5))).reshape(2, 5, 3),)),
    ]  # fmt: skip
    run_cases(
        "Exercise 4.1 (eikonal_loss)",
        func,
        eikonal_loss,
        cases,
        atol=1e-9,
        hint="take the Euclidean norm of each gradient over its last axis (x, y, z), subtract 1, "
        "square, then average over every point of every frame; the norm, not its square.",
    )


def check_offsurface_loss(func) -> None:
    """Exercise 4.2: L_o = mean over points of exp(-gamma |f(q)|)."""
    cases = [
        Case("f = 0 everywhere: exp(0) = 1", (torch.zeros(20, dtype=torch.float64),)),
        Case("f = 1 cm and 10 cm, gamma = 50",
             (torch.tensor([0.01, 0.1], dtype=torch.float64),)),
        Case("negative values, inside the surface (the absolute value)",
             (torch.tensor([-0.01, -0.05, -0.002], dtype=torch.float64),)),
        Case("random values of +-5 cm", (0.05 * _randn(300, seed=0),)),
        Case("gamma = 10 (the argument, not the paper's 50)",
             (0.05 * _randn(100, seed=1),), dict(gamma=10.0)),
        Case("gamma = 200, sharper", (0.01 * _randn(100, seed=2),), dict(gamma=200.0)),
        Case("gamma passed by position", (0.02 * _randn(50, seed=3), 25.0)),
        Case("batched over frames: (3, 40), one mean over all", (0.03 * _randn(3, 40, seed=4),)),
    ]  # fmt: skip
    run_cases(
        "Exercise 4.2 (offsurface_loss)",
        func,
        offsurface_loss,
        cases,
        atol=1e-9,
        hint="exp(-gamma * |f|), with the absolute value (inside, f < 0), averaged over all "
        "points; use the gamma you are given.",
    )
