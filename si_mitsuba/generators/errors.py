"""The one error type of the generators package and the argument checks that
raise it, so every generator reports a bad argument in the same words."""

from __future__ import annotations

import numbers

import numpy as np


class GeneratorError(ValueError):
    """A bad argument to a generator: the message names the argument and why."""


def check_int(value, name: str, lo: int, hi: int | None = None) -> int:
    """``value`` as a Python int in ``[lo, hi)`` (``hi=None``: no upper bound)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise GeneratorError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    value = int(value)
    if value < lo or (hi is not None and value >= hi):
        bound = f"[{lo}, {hi})" if hi is not None else f">= {lo}"
        raise GeneratorError(f"{name} must be an integer in {bound}, got {value}")
    return value


def check_seed(seed, bits: int) -> int:
    """A seed of a seeded generator: an integer in ``[0, 2**bits)``."""
    return check_int(seed, "seed", 0, 1 << bits)


def check_count(n, name: str = "n") -> int:
    """A number of values or points: a non-negative integer."""
    return check_int(n, name, 0)
