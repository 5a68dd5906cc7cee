"""The generators' error type and the argument checks that raise it, so
every generator reports a bad argument in the same words (the checks are
the package's own, :mod:`si_mitsuba.checks`, raising :class:`GeneratorError`)."""

from __future__ import annotations

from ..checks import check_int as _check_int
from ..errors import GeneratorError

__all__ = ["GeneratorError", "check_int", "check_seed", "check_count"]


def check_int(value, name: str, lo: int, hi: int | None = None) -> int:
    """``value`` as a Python int in ``[lo, hi)`` (``hi=None``: no upper bound)."""
    return _check_int(value, name, lo, hi, error=GeneratorError)


def check_seed(seed, bits: int) -> int:
    """A seed of a seeded generator: an integer in ``[0, 2**bits)``."""
    return check_int(seed, "seed", 0, 1 << bits)


def check_count(n, name: str = "n") -> int:
    """A number of values or points: a non-negative integer."""
    return check_int(n, name, 0)
