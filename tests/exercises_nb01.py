"""Reference solutions and plausible mistakes for the checks of notebook 01 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import torch

from minimal_autoavatar.observer import Bracket, bracket_first_crossing, secant_step


def _secant_sign(h0, f0, h1, f1):  # steps away from the zero
    return h0 + f0 * (h1 - h0) / (f1 - f0)


def _secant_mixed_ends(h0, f0, h1, f1):  # starts from h0 but with the value at h1
    return h0 - f1 * (h1 - h0) / (f1 - f0)


def _secant_midpoint(h0, f0, h1, f1):  # bisection instead of the secant
    return 0.5 * (h0 + h1)


def _secant_flipped_slope(h0, f0, h1, f1):  # (f0 - f1) in the denominator
    return h0 - f0 * (h1 - h0) / (f0 - f1)


def _secant_guarded(h0, f0, h1, f1):  # a "safe" division that assumes f1 > f0
    return h0 - f0 * (h1 - h0) / (f1 - f0).clamp(min=1e-3)


def _bracket(values, hs, first, found):
    """The Bracket, with the reference's conventions, for a given upper sample index."""
    lo = (first - 1).clamp(min=0)
    return Bracket(
        torch.where(found, hs[lo], hs[0]),
        torch.where(found, hs[first], hs[0]),
        torch.where(found, values.gather(-1, lo[..., None])[..., 0], -1.0),
        torch.where(found, values.gather(-1, first[..., None])[..., 0], 1.0),
        found,
    )


def _exits(values):
    """(..., S-1) bool: an inside -> outside change between samples k and k + 1."""
    outside = values >= 0
    return outside[..., 1:] & ~outside[..., :-1]


def _bracket_last(values, hs):  # the last exit instead of the first
    change = _exits(values)
    idx = torch.arange(1, values.shape[-1]).expand_as(change)
    last = torch.where(change, idx, 1).amax(dim=-1)
    return _bracket(values, hs, last, (values[..., 0] < 0) & change.any(dim=-1))


def _bracket_any_change(values, hs):  # entries (outside -> inside) count too
    sign = values >= 0
    change = sign[..., 1:] != sign[..., :-1]
    first = change.to(torch.uint8).argmax(dim=-1) + 1
    return _bracket(values, hs, first, change.any(dim=-1))


def _bracket_off_by_one(values, hs):  # the interval after the crossing
    outside = values >= 0
    first = outside.to(torch.uint8).argmax(dim=-1)
    found = (~outside[..., 0]) & outside.any(dim=-1)
    return _bracket(values, hs, (first + 1).clamp(max=values.shape[-1] - 1), found)


def _bracket_starts_anywhere(values, hs):  # forgets that the ray must start inside
    change = _exits(values)
    first = change.to(torch.uint8).argmax(dim=-1) + 1
    return _bracket(values, hs, first, change.any(dim=-1))


def _bracket_strict(values, hs):  # values > 0 as outside: a sample exactly 0 is inside
    outside = values > 0
    first = outside.to(torch.uint8).argmax(dim=-1)
    return _bracket(values, hs, first, (~outside[..., 0]) & outside.any(dim=-1))


def _bracket_zero_defaults(values, hs):  # no-crossing rays left with f_lo = f_hi = 0
    b = bracket_first_crossing(values, hs)
    zero = torch.zeros_like(b.f_lo)
    return b._replace(
        f_lo=torch.where(b.found, b.f_lo, zero), f_hi=torch.where(b.found, b.f_hi, zero)
    )


def _bracket_wrong_axis(values, hs):  # argmax over dim=1: right for (M, S) only
    outside = values >= 0
    first = outside.to(torch.uint8).argmax(dim=1)
    return _bracket(values, hs, first, (~outside[..., 0]) & outside.any(dim=1))


CASES = {
    "check_secant_step": (
        secant_step,
        [_secant_sign, _secant_mixed_ends, _secant_midpoint, _secant_flipped_slope,
         _secant_guarded],
    ),
    "check_bracket_first_crossing": (
        bracket_first_crossing,
        [_bracket_last, _bracket_any_change, _bracket_off_by_one, _bracket_starts_anywhere,
         _bracket_strict, _bracket_zero_defaults, _bracket_wrong_axis],
    ),
}  # fmt: skip
