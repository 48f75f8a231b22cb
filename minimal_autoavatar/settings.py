"""Run-time settings read from the environment, in one place.

``AUTOAVATAR_FAST=1`` (set by CI) shrinks dataset sizes, iteration counts and
marching-cubes resolutions so that every notebook runs in about a minute. Code
that has a fast and a normal size asks :func:`fast_mode` or :func:`pick`; nothing
else in the package reads the variable.
"""

from __future__ import annotations

import os
from typing import TypeVar

T = TypeVar("T")

FAST_ENV = "AUTOAVATAR_FAST"
FIRST_NOTEBOOK = "00_the_jiggling_body_dataset.ipynb"  # where a newcomer starts (notebooks/)


def fast_mode() -> bool:
    """True when ``AUTOAVATAR_FAST`` is set to 1/true/yes (read on every call, so a
    notebook may set it in its first cell)."""
    value = os.environ.get(FAST_ENV, "").strip().lower()
    if value in ("", "0", "false", "no"):
        return False
    if value in ("1", "true", "yes"):
        return True
    raise ValueError(f"{FAST_ENV}={value!r} is not understood: use 1 (fast) or 0 (normal).")


def pick(normal: T, fast: T) -> T:
    """``fast`` in fast mode, ``normal`` otherwise: ``n_iters = pick(2000, 200)``."""
    return fast if fast_mode() else normal
