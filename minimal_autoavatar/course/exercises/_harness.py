"""Machinery behind the exercise checks: run a learner's function and the reference on
named cases and explain the first disagreement.

A check never ends in a bare ``AssertionError``: :class:`ExerciseFailed` says which
exercise, which case, what was expected and what came back. A learner's stub that
still raises ``NotImplementedError`` is let through unchanged, so the message of
the stub ("Exercise 1.2: ...") is what the learner sees.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch


class ExerciseFailed(AssertionError):
    """A learner's answer disagrees with the reference on a named case."""


@dataclass
class Case:
    """One test input: ``args``/``kwargs`` for the function, and a name a learner can read."""

    name: str
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)


def _describe(x: Any, limit: int = 6) -> str:
    if isinstance(x, torch.Tensor):
        flat = x.detach().flatten()[:limit].tolist()
        return f"tensor of shape {tuple(x.shape)}, dtype {x.dtype}, first values {_fmt(flat)}"
    if isinstance(x, np.ndarray):
        return f"array of shape {x.shape}, dtype {x.dtype}, first values {_fmt(x.ravel()[:limit])}"
    if isinstance(x, tuple | list):
        return f"{type(x).__name__} of {len(x)}: (" + ", ".join(_describe(v) for v in x) + ")"
    return repr(x)


def _fmt(values) -> str:
    return "[" + ", ".join(f"{float(v):.5g}" for v in values) + "]"


def _compare(got: Any, want: Any, atol: float, rtol: float, where: str = "") -> str | None:
    """None when ``got`` matches ``want``, else a sentence saying how it does not."""
    if isinstance(want, tuple | list):
        if not isinstance(got, tuple | list) or len(got) != len(want):
            return f"expected a {type(want).__name__} of {len(want)} values{where}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            msg = _compare(g, w, atol, rtol, f"{where} (output {i})")
            if msg:
                return msg
        return None
    if isinstance(want, torch.Tensor | np.ndarray):
        if not isinstance(got, torch.Tensor | np.ndarray):
            return f"expected a tensor{where}, got {type(got).__name__}"
        g = torch.as_tensor(np.asarray(got) if isinstance(got, np.ndarray) else got.detach())
        w = torch.as_tensor(np.asarray(want) if isinstance(want, np.ndarray) else want.detach())
        if tuple(g.shape) != tuple(w.shape):
            return f"wrong shape{where}: expected {tuple(w.shape)}, got {tuple(g.shape)}"
        if w.dtype == torch.bool or not w.is_floating_point():
            bad = g != w
        else:
            g, w = g.double(), w.double()
            if not torch.isfinite(g).all() and torch.isfinite(w).all():
                return f"non-finite values (NaN or inf){where}"
            bad = ~torch.isclose(g, w, atol=atol, rtol=rtol, equal_nan=True)
        if bool(bad.any()):
            idx = tuple(int(i) for i in torch.nonzero(bad)[0])
            return (
                f"{int(bad.sum())} of {bad.numel()} values differ{where}; first at index {idx}: "
                f"expected {w[idx].item():.6g}, got {g[idx].item():.6g}"
            )
        return None
    if isinstance(want, float | int) and not isinstance(want, bool):
        if not isinstance(got, float | int | np.floating | np.integer) and not (
            isinstance(got, torch.Tensor) and got.numel() == 1
        ):
            return f"expected a number{where}, got {type(got).__name__}"
        if abs(float(got) - want) > atol + rtol * abs(want):
            return f"expected {want:.6g}{where}, got {float(got):.6g}"
        return None
    return None if got == want else f"expected {want!r}{where}, got {got!r}"


def run_cases(
    exercise: str,
    func: Callable,
    reference: Callable,
    cases: Sequence[Case],
    atol: float = 1e-6,
    rtol: float = 1e-5,
    hint: str = "",
    compare: Callable | None = None,
) -> None:
    """Run ``func`` and ``reference`` on every case; raise :class:`ExerciseFailed` on the
    first case where they differ, print a short success line otherwise.

    exercise: the exercise's number and name, e.g. ``"Exercise 0.1 (quat_mul)"``.
    hint: one sentence added to a failure message (a common cause of that mistake).
    compare: ``compare(got, want)`` -> None when they agree, else (what differs, the expected
        value, the value obtained) in words; default: values within ``atol`` and ``rtol``.
    """
    if not callable(func):
        raise TypeError(f"{exercise}: pass your function itself, got {type(func).__name__}.")
    for case in cases:
        want = reference(*_copy(case.args), **_copy(case.kwargs))
        try:
            got = func(*_copy(case.args), **_copy(case.kwargs))
        except NotImplementedError:
            raise
        except Exception as err:
            raise ExerciseFailed(
                f"{exercise}: your function raised {type(err).__name__} on the case "
                f"'{case.name}': {err}"
            ) from err
        if compare is None:
            msg = _compare(got, want, atol, rtol)
            difference = (msg, _describe(want), _describe(got)) if msg else None
        else:
            difference = compare(got, want)
        if difference:
            msg, expected, obtained = difference
            lines = [
                f"{exercise}: wrong answer on the case '{case.name}': {msg}.",
                f"  expected: {expected}",
                f"  got:      {obtained}",
            ]
            if hint:
                lines.append(f"  hint: {hint}")
            raise ExerciseFailed("\n".join(lines))
    print(f"{exercise}: all {len(cases)} cases pass.")


def _copy(x):
    """Fresh copies of the inputs, so a function that writes into its arguments cannot
    change what the reference sees."""
    if isinstance(x, torch.Tensor):
        return x.clone()
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, tuple):
        return tuple(_copy(v) for v in x)
    if isinstance(x, list):
        return [_copy(v) for v in x]
    if isinstance(x, dict):
        return {k: _copy(v) for k, v in x.items()}
    return x


def yours_or_reference(func: Callable, check: Callable) -> Callable:
    """``func`` once it passes ``check``, else the reference the check compares with
    (``check.reference``), with a line that says so: the cells after an exercise run on the
    learner's own function when it is right, and on the package's until then, never on a
    wrong answer."""
    reference = getattr(check, "reference", None)
    if reference is None:
        raise ValueError(f"{getattr(check, '__name__', check)} has no reference to fall back on.")
    name = getattr(func, "__name__", repr(func))
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            check(func)
    except NotImplementedError:
        print(f"{name} is still a stub: the cells below use the reference until it passes.")
        return reference
    except ExerciseFailed:
        print(f"{name} does not pass its check yet: the cells below use the reference.")
        return reference
    print(f"the cells below use your {name}.")
    return func
