"""Reference solutions and plausible mistakes for the checks of notebook 01 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import torch

from minimal_autoavatar.course.exercises.nb01 import refine_bracket
from minimal_autoavatar.observer import H_MIN, Bracket, bracket_first_crossing, secant_step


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


# ---------------------------------------------------------------- refine_bracket


def _points(verts, normals, h):
    return verts + h[..., None] * normals


def _keep(b, h, f, inside):
    """The bracket with (h, f) in place of the ends where ``inside`` (lo) and elsewhere (hi)."""
    h_lo, h_hi, f_lo, f_hi = b
    return (torch.where(inside, h, h_lo), torch.where(inside, h_hi, h),
            torch.where(inside, f, f_lo), torch.where(inside, f_hi, f))  # fmt: skip


def _refine_plain_secant(sdf, verts, normals, bracket, n_iters):  # the last two points
    h0, f0, h1, f1 = bracket.h_lo, bracket.f_lo, bracket.h_hi, bracket.f_hi
    for _ in range(n_iters):
        h = secant_step(h0, f0, h1, f1)
        h0, f0, h1, f1 = h1, f1, h, sdf(_points(verts, normals, h))
    return torch.where(bracket.found, secant_step(h0, f0, h1, f1), bracket.h_lo)


def _refine_with(sdf, verts, normals, bracket, n_iters, rule="right", step=secant_step,
                 loops=None, final=True):  # fmt: skip
    """The loop, with one thing done differently (``rule``, ``step``, ``loops``, ``final``)."""
    b = (bracket.h_lo, bracket.h_hi, bracket.f_lo, bracket.f_hi)
    h = b[0]
    for _ in range(n_iters if loops is None else loops):
        h_lo, h_hi, f_lo, f_hi = b
        if rule == "ends again":  # evaluates the bracket's ends once more every iteration
            f_lo = sdf(_points(verts, normals, h_lo))
            f_hi = sdf(_points(verts, normals, h_hi))
        h = step(h_lo, f_lo, h_hi, f_hi)
        f = sdf(_points(verts, normals, h))
        if rule == "wrong end":
            b = _keep(b, h, f, f >= 0)
        elif rule == "zero inside":
            b = _keep(b, h, f, f <= 0)
        elif rule == "stale f":  # the heights move, the values stay
            nb = _keep(b, h, f, f < 0)
            b = (nb[0], nb[1], f_lo, f_hi)
        else:
            b = _keep(b, h, f, f < 0)
    h_lo, h_hi, f_lo, f_hi = b
    out = secant_step(h_lo, f_lo, h_hi, f_hi) if final else h
    return torch.where(bracket.found, out, bracket.h_lo)


def _refine_wrong_end(sdf, verts, normals, bracket, n_iters):  # f >= 0 replaces h_lo
    return _refine_with(sdf, verts, normals, bracket, n_iters, rule="wrong end")


def _refine_zero_inside(sdf, verts, normals, bracket, n_iters):  # f <= 0 as inside
    return _refine_with(sdf, verts, normals, bracket, n_iters, rule="zero inside")


def _refine_stale_f(sdf, verts, normals, bracket, n_iters):  # f_lo, f_hi never updated
    return _refine_with(sdf, verts, normals, bracket, n_iters, rule="stale f")


def _refine_bisection(sdf, verts, normals, bracket, n_iters):  # the midpoint, not the secant
    return _refine_with(sdf, verts, normals, bracket, n_iters,
                        step=lambda h_lo, f_lo, h_hi, f_hi: 0.5 * (h_lo + h_hi))  # fmt: skip


def _refine_one_more(sdf, verts, normals, bracket, n_iters):  # range(n_iters + 1)
    return _refine_with(sdf, verts, normals, bracket, n_iters, loops=n_iters + 1)


def _refine_one_fewer(sdf, verts, normals, bracket, n_iters):  # range(n_iters - 1)
    return _refine_with(sdf, verts, normals, bracket, n_iters, loops=max(0, n_iters - 1))


def _refine_reevaluates_ends(sdf, verts, normals, bracket, n_iters):  # 3 calls an iteration
    return _refine_with(sdf, verts, normals, bracket, n_iters, rule="ends again")


def _refine_no_final_step(sdf, verts, normals, bracket, n_iters):  # the last evaluated point
    return _refine_with(sdf, verts, normals, bracket, n_iters, final=False)


def _refine_not_found_zero(sdf, verts, normals, bracket, n_iters):  # no crossing: 0, not h_min
    h = refine_bracket(sdf, verts, normals, bracket, n_iters)
    return torch.where(bracket.found, h, torch.zeros_like(h))


def _refine_hardcoded_h_min(sdf, verts, normals, bracket, n_iters):  # observer.H_MIN, not h_lo
    h = refine_bracket(sdf, verts, normals, bracket, n_iters)
    return torch.where(bracket.found, h, torch.full_like(h, H_MIN))


CASES = {
    "check_bracket_first_crossing": (
        bracket_first_crossing,
        [_bracket_last, _bracket_any_change, _bracket_off_by_one, _bracket_starts_anywhere,
         _bracket_strict, _bracket_zero_defaults, _bracket_wrong_axis],
    ),
    "check_refine_bracket": (
        refine_bracket,
        [_refine_plain_secant, _refine_wrong_end, _refine_stale_f, _refine_bisection,
         _refine_one_more, _refine_one_fewer, _refine_reevaluates_ends, _refine_no_final_step,
         _refine_zero_inside, _refine_not_found_zero, _refine_hardcoded_h_min],
    ),
}  # fmt: skip
