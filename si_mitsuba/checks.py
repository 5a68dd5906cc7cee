"""The argument checks of the whole package, so every layer refuses bad
input by the same rules and in the same words.

Each check returns the value in its canonical Python type (``int``,
``float``, ``bool``, ``str``) or raises :class:`~si_mitsuba.errors.ParameterError`
(or the subclass passed as ``error``) naming the parameter. ``name`` is what
the message calls the value, e.g. ``"stochastic_iteration: parameter 'lines'"``.

:func:`check_allocation` is the one guard against sizes that do not fit:
every size a user sets is turned into a byte estimate by its owner and
checked here before anything is allocated.
"""

from __future__ import annotations

import math
import numbers
import os

import numpy as np

from .errors import ParameterError, ResourceError


def check_int(
    value, name: str, lo: int | None = None, hi: int | None = None, *, error: type[Exception] = ParameterError
) -> int:
    """``value`` as a Python int in ``[lo, hi)`` (``None``: no bound).
    Booleans and floats are refused, also ``2.0``: a count is an integer."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise error(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    value = int(value)
    if (lo is not None and value < lo) or (hi is not None and value >= hi):
        if hi is None:
            bound = f">= {lo}"
        elif lo is None:
            bound = f"< {hi}"
        else:
            bound = f"in [{lo}, {hi})"
        raise error(f"{name} must be an integer {bound}, got {value}")
    return value


def check_float(
    value,
    name: str,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    error: type[Exception] = ParameterError,
) -> float:
    """``value`` as a finite Python float in the interval ``lo .. hi``
    (closed unless ``lo_open`` / ``hi_open``; ``None``: no bound)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise error(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    value = float(value)
    bad = not math.isfinite(value)
    if lo is not None:
        bad = bad or (value <= lo if lo_open else value < lo)
    if hi is not None:
        bad = bad or (value >= hi if hi_open else value > hi)
    if bad:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        interval = f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{right}"
        raise error(f"{name} must be a finite number in {interval}, got {value!r}")
    return value


def check_bool(value, name: str, *, error: type[Exception] = ParameterError) -> bool:
    """A real boolean, or the strings ``"true"`` / ``"false"`` exactly (as
    Mitsuba's XML writes them); anything else is refused: ``bool("false")``
    is True, which is why a plain ``bool()`` is never used on a setting."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str) and value in ("true", "false"):
        return value == "true"
    raise error(f"{name} must be a boolean (true or false), got {value!r}")


def check_choice(value, name: str, choices, *, error: type[Exception] = ParameterError) -> str:
    """One of ``choices`` (strings), exactly."""
    if not isinstance(value, str) or value not in choices:
        raise error(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


# ------------------------------------------------------------ memory guard

MEMORY_LIMIT_ENV = "SI_MITSUBA_MEMORY_LIMIT"
"""Environment variable: the byte limit of :func:`check_allocation` (an
integer, or with a suffix K, M, G); default half of the memory available."""


def memory_limit() -> int:
    """The most bytes one allocation may take: ``$SI_MITSUBA_MEMORY_LIMIT``,
    else half of the memory the system reports available (the rest is for
    Dr.Jit's temporaries, the scene and other processes)."""
    text = os.environ.get(MEMORY_LIMIT_ENV)
    if text:
        scale = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(text[-1].upper(), 1)
        digits = text[:-1] if scale != 1 else text
        try:
            return int(float(digits) * scale)
        except ValueError:
            raise ParameterError(
                f"{MEMORY_LIMIT_ENV}={text!r} is not a byte count (an integer, optionally with K, M or G)"
            ) from None
    available = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if available is None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            available = 8 << 30
    return available // 2


def check_allocation(nbytes: float, what: str, parameter: str, limit: int | None = None) -> None:
    """Refuse an allocation of ``nbytes`` (an estimate, before allocating)
    when it exceeds ``limit`` (default :func:`memory_limit`): the error says
    ``what`` would be allocated, the estimate, the limit and the
    ``parameter`` to lower."""
    limit = memory_limit() if limit is None else int(limit)
    if not math.isfinite(nbytes) or nbytes > limit:
        raise ResourceError(
            f"{what} would need about {_size(nbytes)}, more than the limit of {_size(limit)} "
            f"(half the available memory, or ${MEMORY_LIMIT_ENV}); lower {parameter}"
        )


def _size(nbytes: float) -> str:
    if not math.isfinite(nbytes):
        return "an unbounded amount"
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if nbytes >= scale:
            return f"{nbytes / scale:.1f} {unit}"
    return f"{int(nbytes)} bytes"


# ------------------------------------------------------------ array size guard

MAX_ENTRIES = 2**32
"""Dr.Jit's limit: an array holds fewer than 2^32 entries."""


def check_entries(count: int, what: str, parameter: str, limit: int = MAX_ENTRIES) -> None:
    """Refuse an array of ``count`` entries that Dr.Jit cannot make (at
    least ``limit``, default :data:`MAX_ENTRIES`), before making it: the
    error says ``what`` it would hold, the count, the limit and the
    ``parameter`` to lower."""
    if count >= limit:
        raise ResourceError(
            f"{what} would need an array of {count} entries, more than Dr.Jit's limit of {limit - 1}; lower {parameter}"
        )
