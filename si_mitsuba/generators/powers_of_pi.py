"""``pi_powers``: the fractional parts of ``pi**n``, ``n = 1, 2, ...``, exact.

Franklin's theorem makes ``{xi**n}`` infinite-uniform for almost every
``xi > 1``; whether ``xi = pi`` is one of them is unknown (the paper's
``QMC iteration (pi^n)``). In double precision the sequence is worthless
beyond a few dozen terms (``math.pi**25`` has the fractional part
0.76171875, the true one is 0.7645490099281244; from ``n = 32`` on every
double ``pi**n`` is an integer), so here it is computed with integers only:

1. ``pi`` to ``F + 32`` bits by Machin's formula
   ``pi = 16 atan(1/5) - 4 atan(1/239)`` in fixed point, giving ``P`` with
   ``|P - pi 2**F| <= 2``.
2. Fixed-point powers ``Q_n = floor(Q_{n-1} P / 2**F)``, with a rigorous
   integer bound ``E_n >= |Q_n - pi**n 2**F|`` carried along
   (``E_n = ceil(E_{n-1} 355/113) + 2 floor((Q_{n-1} + E_{n-1}) / 2**F) + 3``,
   from ``|P - p| <= 2`` and ``355/113 > pi + 2**(1-F)``). The values come in
   segments of :data:`SEGMENT`; segment ``[a, b]`` runs at
   ``F = ceil(b log2 pi) + 2 ceil(log2(b+1)) + 53 + 40`` bits and starts from
   integer bounds ``lo <= pi**a 2**F <= hi`` by binary powering
   (``Q_a = lo``, ``E_a = hi - lo``).
3. The value is ``frac(Q_n / 2**F)`` rounded to double, accepted only if
   both ends of ``[Q_n - E_n, Q_n + E_n]`` have the same integer part and
   round to the same double: then it is the correctly rounded fractional
   part of ``pi**n``. A segment with an undecided value is recomputed with
   64 more bits (never a float fallback).

The cost grows a little faster than quadratically in ``N`` (``N``
multiplications of ``~2F``-bit by ``F``-bit integers, ``F ~ 1.65 n``); see
:data:`MAX_LENGTH`.
Results are cached on disk (``$SI_MITSUBA_CACHE`` or
``~/.cache/si_mitsuba``, file ``pi_powers_<N>.npy``, written atomically:
:mod:`si_mitsuba.files`), so
only the first run pays. The sequence is deterministic: the seed is ignored.
Its state is the number of values consumed, so ``advance(n)`` adds ``n`` to
it. Its lanes are :class:`~.lanes.BufferedLanes` (one block every lane reads).
"""

from __future__ import annotations

import math

import numpy as np

from ..files import load_cached, store_cached
from .bitsource import BitSource
from .errors import GeneratorError, check_count

MAX_LENGTH = 50_000  # the longest stream offered (the cost grows faster than quadratically; then cached)
GUARD_BITS = 40
SEGMENT = 1000  # values computed at one precision
_FIRST_CHUNK = 10_000  # a stream computes at least this many values at once (cheap, cached)


# ------------------------------------------------------------ pi in fixed point
def _atan_inverse(x: int, scale_bits: int) -> int:
    """``atan(1/x) * 2**scale_bits`` by its Taylor series, truncating each
    term (error below 2 per term)."""
    power = (1 << scale_bits) // x
    total, k, x2, sign = 0, 1, x * x, 1
    while power:
        total += sign * (power // k)
        power //= x2
        k += 2
        sign = -sign
    return total


def pi_fixed(bits: int) -> int:
    """``P`` with ``|P - pi * 2**bits| <= 2`` (Machin's formula, 32 guard bits)."""
    work = bits + 32
    pi_work = 16 * _atan_inverse(5, work) - 4 * _atan_inverse(239, work)
    return pi_work >> 32


# ------------------------------------------------------------ the powers
def frac_bits_for(last: int) -> int:
    """Fractional bits that decide the values up to ``n = last`` (almost always)."""
    return math.ceil(last * math.log2(math.pi)) + 2 * math.ceil(math.log2(last + 1)) + 53 + GUARD_BITS


def _power_bounds(P: int, k: int, frac_bits: int) -> tuple[int, int]:
    """Integers ``lo <= pi**k 2**frac_bits <= hi``, by binary powering of the
    bounds ``P - 2 <= pi 2**frac_bits <= P + 2`` (floor for ``lo``, ceiling for ``hi``)."""
    one = 1 << frac_bits
    lo, hi, base_lo, base_hi = one, one, P - 2, P + 2
    while k:
        if k & 1:
            lo, hi = (lo * base_lo) >> frac_bits, -((-hi * base_hi) >> frac_bits)
        k >>= 1
        if k:
            base_lo, base_hi = (base_lo * base_lo) >> frac_bits, -((-base_hi * base_hi) >> frac_bits)
    return lo, hi


def _segment(first: int, count: int, frac_bits: int, P: int) -> np.ndarray | None:
    """Values ``n = first .. first+count-1`` at ``frac_bits`` fractional bits
    (``P``: pi to those bits), or ``None`` if one cannot be decided there."""
    mask = (1 << frac_bits) - 1
    one = 1 << frac_bits
    out = np.empty(count, dtype=np.float64)
    lo, hi = _power_bounds(P, first, frac_bits)
    Q, E = lo, hi - lo  # pi**first and its error bound, in units of 2**-frac_bits
    for k in range(count):
        lo, hi = Q - E, Q + E
        if lo >> frac_bits != hi >> frac_bits:
            return None  # an integer lies inside the error interval
        value = (lo & mask) / one  # int / int: correctly rounded in CPython
        if value != (hi & mask) / one:
            return None  # the interval straddles a rounding boundary
        out[k] = value
        E = (E * 355 + 112) // 113 + 2 * ((Q + E) >> frac_bits) + 3
        Q = (Q * P) >> frac_bits
    return out


def compute_pi_powers(count: int) -> np.ndarray:
    """The first ``count`` values, computed now (no cache).

    In segments of :data:`SEGMENT` values, each at the precision its last
    value needs (the early values do not pay for the late ones' bits), each
    started by binary powering; a segment with an undecided value is redone
    with 64 more bits.
    """
    count = check_count(count, "count")
    out = np.empty(count, dtype=np.float64)
    pi_bits, P_top = 0, 0
    for first in range(1, count + 1, SEGMENT):
        size = min(SEGMENT, count - first + 1)
        frac_bits = frac_bits_for(first + size - 1)
        while True:
            if frac_bits > pi_bits:  # pi once to the most bits needed, shifted down per segment
                pi_bits = max(frac_bits, frac_bits_for(count)) + 64
                P_top = pi_fixed(pi_bits)
            # floor of the shifted P is still within 2 of pi 2**frac_bits
            values = _segment(first, size, frac_bits, P_top >> (pi_bits - frac_bits))
            if values is not None:
                break
            frac_bits += 64
        out[first - 1 : first - 1 + size] = values
    return out


# ------------------------------------------------------------ the cache
CACHE_STEM = "pi_powers"
"""The cache's name of the values (:mod:`si_mitsuba.files`: ``pi_powers_<N>.npy``)."""


def pi_powers(count: int) -> np.ndarray:
    """The first ``count`` values (``count <= MAX_LENGTH``), from the disk
    cache where a long enough file exists, else computed and cached."""
    count = check_count(count, "count")
    if count > MAX_LENGTH:
        raise GeneratorError(
            f"pi_powers: {count} values asked, but at most MAX_LENGTH = {MAX_LENGTH} "
            f"are offered (exact integer arithmetic; the cost grows ~quadratically)"
        )
    values = load_cached(CACHE_STEM, count)
    if values is None:
        values = compute_pi_powers(count)
        store_cached(CACHE_STEM, values)
    return values


class PiPowersSource(BitSource):
    name = "pi_powers"
    deterministic = True
    has_raw = False
    STATE = ("position",)

    def __init__(self):
        super().__init__(1)
        self.position = 0  # values consumed
        self.computed = np.empty(0)  # the prefix known so far

    def _check_end(self, n: int) -> int:
        end = self.position + n
        if end > MAX_LENGTH:
            raise GeneratorError(
                f"pi_powers: the stream would pass MAX_LENGTH = {MAX_LENGTH} values "
                f"({self.position} used, {n} more asked)"
            )
        return end

    def advance(self, n: int) -> PiPowersSource:
        self.position = self._check_end(check_count(n))
        return self

    def available(self) -> int:
        return MAX_LENGTH - self.position

    def values(self, n: int) -> np.ndarray:
        n = check_count(n)
        end = self._check_end(n)
        if end > len(self.computed):
            # a cheap first chunk, then straight to the whole length (cached once, so never paid twice)
            self.computed = pi_powers(min(MAX_LENGTH, _FIRST_CHUNK) if end <= _FIRST_CHUNK else MAX_LENGTH)
        out = self.computed[self.position : end].reshape(1, n)
        self.position = end
        return out.copy()
