"""Checks for notebook 01, articulated observer points."""

from __future__ import annotations

import torch

from minimal_autoavatar.observer import (
    bracket_first_crossing,
    height_samples,
    points_along_normals,
    secant_step,
)

from ._harness import Case, run_cases

__all__ = ["check_secant_step", "check_bracket_first_crossing"]


def _t(*values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def check_secant_step(func) -> None:
    """Exercise 1.1: ``secant_step(h0, f0, h1, f1)``, the zero of the line through (h0, f0)
    and (h1, f1), h = h1 - f1 (h1 - h0) / (f1 - f0); tensors in, a tensor out, broadcasting
    like any elementwise operation."""

    def linear(h):  # f(h) = 2 (h - 13 mm): the secant of a line is its zero, in one step
        return 2.0 * (h - 0.013)

    def curved(h):  # an SDF bent along the ray, zero at h = 10 mm
        return (h + 0.03) ** 2 - 0.04**2

    g = torch.Generator().manual_seed(0)
    h0 = -0.02 + 0.05 * torch.rand(3, 7, generator=g, dtype=torch.float64)
    h1 = h0 + 0.005 + 0.02 * torch.rand(3, 7, generator=g, dtype=torch.float64)
    f0 = -0.001 - 0.02 * torch.rand(3, 7, generator=g, dtype=torch.float64)
    f1 = 0.02 * torch.rand(3, 7, generator=g, dtype=torch.float64)
    lo, hi = _t(-0.02, 0.0, 0.01), _t(0.04, 0.02, 0.03)
    cases = [
        Case("a linear f(h) = 2 (h - 0.013): one step lands on 0.013",
             (lo, linear(lo), hi, linear(hi))),
        Case("a curved f(h) = (h + 0.03)^2 - 0.04^2 on brackets around 0.01",
             (lo, curved(lo), hi, curved(hi))),
        Case("the ends given the other way round (f0 > 0 > f1)",
             (hi, linear(hi) + 0.001, lo, linear(lo) + 0.001)),
        Case("a batch of (3, 7) random brackets, f0 < 0 <= f1", (h0, f0, h1, f1)),
        Case("one bracket shared by 7 rays (h0, h1 of shape (1,), f0, f1 of shape (7,))",
             (_t(0.0), f0[0], _t(0.02), f1[0])),
        Case("f1 = 0: the zero is h1 itself", (_t(-0.02, 0.0), _t(-0.01, -0.3),
                                               _t(0.0, 0.02), _t(0.0, 0.0))),
        Case("an empty bracket as bracket_first_crossing gives it (h0 = h1 = h_min, f0 = -1, "
             "f1 = 1): stays at h_min", (_t(-0.02, -0.02), _t(-1.0, -1.0), _t(-0.02, -0.02),
                                         _t(1.0, 1.0))),
        Case("f0 = f1 (a flat line has no zero: the plain formula divides by 0 and gives "
             "-inf or nan; the search never calls it so, do not guard it)",
             (_t(0.0, 0.0), _t(0.5, 0.0), _t(0.02, 0.02), _t(0.5, 0.0))),
    ]  # fmt: skip
    run_cases(
        "Exercise 1.1 (secant_step)",
        func,
        secant_step,
        cases,
        atol=1e-9,
        rtol=1e-7,
        hint="the line through (h0, f0) and (h1, f1) has slope (f1 - f0) / (h1 - h0); step "
        "from one end by minus its value over that slope: h1 - f1 (h1 - h0) / (f1 - f0).",
    )


def _pattern(*signs: float) -> torch.Tensor:
    """One ray's samples, (1, S): the magnitudes grow away from h = 0 like an SDF's."""
    s = torch.tensor(signs, dtype=torch.float64)
    return (s * (0.002 + 0.003 * torch.arange(len(signs), dtype=torch.float64)))[None]


def check_bracket_first_crossing(func) -> None:
    """Exercise 1.2: ``bracket_first_crossing(values, hs)`` -> ``Bracket(h_lo, h_hi, f_lo,
    f_hi, found)``: the two samples around the first inside -> outside change along each
    ray, valid only when the ray starts inside; h_lo = h_hi = hs[0], f_lo = -1, f_hi = 1
    and found = False otherwise."""
    hs = height_samples(6, dtype=torch.float64)  # -2, 0, 2, 4, 6, 8 cm
    g = torch.Generator().manual_seed(1)
    noisy = torch.randn(2, 40, 6, generator=g, dtype=torch.float64) * 0.02
    noisy[..., 0] -= 0.01  # most rays start inside
    # rays of a sphere of radius 0.33 m seen from points at 0.30 m with outward normals, and
    # from points at 0.38 m (starting outside): crossings at +3 cm and none
    dirs = torch.nn.functional.normalize(
        torch.randn(8, 3, generator=g, dtype=torch.float64), dim=-1
    )
    radii = torch.tensor([0.30] * 4 + [0.38] * 4, dtype=torch.float64)[:, None]
    sphere = points_along_normals(radii * dirs, dirs, hs).norm(dim=-1) - 0.33  # (8, 6)
    cases = [
        Case("one ray, crossing between the 3rd and 4th samples",
             (_pattern(-1, -1, -1, 1, 1, 1), hs)),
        Case("one ray, crossing in the first interval", (_pattern(-1, 1, 1, 1, 1, 1), hs)),
        Case("all inside: no crossing in range", (_pattern(-1, -1, -1, -1, -1, -1), hs)),
        Case("all outside: no crossing in range", (_pattern(1, 1, 1, 1, 1, 1), hs)),
        Case("two exits: the first one counts", (_pattern(-1, -1, 1, -1, -1, 1), hs)),
        Case("outside -> inside only (entering another body part): no exit, not found",
             (_pattern(1, 1, -1, -1, -1, -1), hs)),
        Case("starts outside, enters, then exits: not found (the ray must start inside)",
             (_pattern(1, -1, -1, 1, 1, 1), hs)),
        Case("a sample exactly 0 counts as outside (values >= 0)",
             (torch.tensor([[-0.03, -0.01, 0.0, 0.01, 0.03, 0.05]], dtype=torch.float64), hs)),
        Case("8 rays of a sphere, 4 starting inside and 4 outside, (8, 6)", (sphere, hs)),
        Case("a batch of random rays, (2, 40, 6)", (noisy, hs)),
        Case("5 samples (the authors' code), a batch (2, 40, 5)",
             (noisy[..., :5], height_samples(5, dtype=torch.float64))),
    ]  # fmt: skip
    run_cases(
        "Exercise 1.2 (bracket_first_crossing)",
        func,
        bracket_first_crossing,
        cases,
        atol=0.0,
        rtol=0.0,
        hint="outputs 0-4 are h_lo, h_hi, f_lo, f_hi, found. outside = values >= 0; the first "
        "outside sample along the last axis is the bracket's upper end, the sample before it "
        "the lower end; found needs the first sample inside and some sample outside. Work "
        "along dim=-1 so any batch shape works.",
    )
