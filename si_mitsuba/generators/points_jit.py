"""Radical inverse, Halton and Hammersley coordinates as Dr.Jit functions, for
the sampler plugins (the host versions are in :mod:`.radical_inverse`).

``radical_inverse(base, index)`` is exact in float64: the mirrored digits
are accumulated as integers ``N / base**K`` in uint64 (both below 2**53 for
a uint32 index and ``base < 2**16``) and divided once, so the value is the
correctly rounded one, bit for bit the host value. The ``*_f32`` variants
round that to float32 and clamp it below 1 (a value just under 1 would
otherwise round up to 1.0).

``base``, ``dim`` and ``m`` are Python integers (they shape the kernel);
``index`` is a UInt32 array (or anything it converts from).
"""

from __future__ import annotations

import math

import drjit as dr

from ._jit import backend
from .errors import check_int
from .radical_inverse import MAX_DIM, MAX_INDEX, PRIMES

ONE_MINUS_EPS32 = 1.0 - 2.0**-24     # the largest float32 below 1


def _index(index):
    m = backend()
    return index if isinstance(index, m.UInt32) else m.UInt32(index)


def to_float32(x64):
    """A float64 array in [0, 1] as float32, rounded to nearest but never
    rounded up to 1.0 from a value below 1 (a value that is exactly 1, as
    ``rand`` can give, stays 1)."""
    m = backend()
    f = m.Float32(x64)
    return dr.select(x64 < 1.0, dr.minimum(f, ONE_MINUS_EPS32), f)


def divide_exactly(x, constant: float):
    """``x / constant``, correctly rounded. Dr.Jit turns a division by a
    literal into a multiplication by its reciprocal (off by an ulp for some
    ``x``); an opaque divisor keeps the IEEE division."""
    return x / dr.opaque(type(x), constant)


def _reverse_bits(i):
    """The 32 bits of a UInt32 array in reverse order (swap halves, bytes, ...)."""
    i = (i << 16) | (i >> 16)
    i = ((i & 0x00FF00FF) << 8) | ((i & 0xFF00FF00) >> 8)
    i = ((i & 0x0F0F0F0F) << 4) | ((i & 0xF0F0F0F0) >> 4)
    i = ((i & 0x33333333) << 2) | ((i & 0xCCCCCCCC) >> 2)
    return ((i & 0x55555555) << 1) | ((i & 0xAAAAAAAA) >> 1)


def radical_inverse(base: int, index):
    """``phi_base(index)`` as Float64, for a UInt32 ``index`` (exact)."""
    m = backend()
    base = check_int(base, "base", 2, 1 << 16)
    i = _index(index)
    if base == 2:
        # the mirrored bits of a uint32 over 2**32: exact in float64
        return m.Float64(_reverse_bits(i)) * 2.0**-32
    digits = math.ceil(32 / math.log2(base))         # base-b digits of the largest uint32
    num = m.UInt64(0)
    den = m.UInt64(1)
    for _ in range(digits):
        live = i > 0                                 # digits beyond the leading one add nothing
        num = dr.select(live, num * base + m.UInt64(i % base), num)
        den = dr.select(live, den * base, den)
        i = i // base
    return m.Float64(num) / m.Float64(den)


def halton_value(index, dim: int):
    """Coordinate ``dim`` (0-based; base = the ``dim+1``-th prime) of Halton point ``index``."""
    return radical_inverse(PRIMES[check_int(dim, "dim", 0, MAX_DIM)], index)


def hammersley_value(index, dim: int, m: int = 10000):
    """Coordinate ``dim`` of Hammersley point ``index mod m`` of ``m``: ``i/m``
    for ``dim = 0``, ``phi_{prime(dim-1)}(i)`` after."""
    mod = backend()
    dim = check_int(dim, "dim", 0, MAX_DIM + 1)
    m = check_int(m, "m", 1, MAX_INDEX + 1)
    i = _index(index) % m
    if dim == 0:
        return divide_exactly(mod.Float64(i), float(m))
    return radical_inverse(PRIMES[dim - 1], i)


def radical_inverse_f32(base: int, index):
    return to_float32(radical_inverse(base, index))


def halton_value_f32(index, dim: int):
    return to_float32(halton_value(index, dim))


def hammersley_value_f32(index, dim: int, m: int = 10000):
    return to_float32(hammersley_value(index, dim, m))
