"""Radical inverse, Halton and Hammersley coordinates as Dr.Jit functions, and
the Halton and Hammersley lanes (the host versions are in :mod:`.radical_inverse`).

``radical_inverse(base, index)`` is exact in float64: the mirrored digits
are accumulated as integers ``N / base**K`` in uint64 (both below 2**53 for
a uint32 index and ``base < 2**16``) and divided once, so the value is the
correctly rounded one, bit for bit the host value. The ``*_f32`` variants
round that to float32 and clamp it below 1 (a value just under 1 would
otherwise round up to 1.0).

``base``, ``dim`` and ``m`` are Python integers (they shape the kernel);
``index`` is a UInt32 array (or anything it converts from).

:class:`HaltonLanes` and :class:`HammersleyLanes` hold the index of each
lane's next point; their :meth:`~PointsLanes.value` is also what the point
samplers of the plugins evaluate.
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from ._jit import backend, divide_exactly, to_float32
from .errors import check_int
from .lanes import Lanes
from .radical_inverse import HAMMERSLEY_M, MAX_DIM, MAX_INDEX, PRIMES


def _index(index):
    m = backend()
    return index if isinstance(index, m.UInt32) else m.UInt32(index)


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
    digits = math.ceil(32 / math.log2(base))  # base-b digits of the largest uint32
    num = m.UInt64(0)
    den = m.UInt64(1)
    for _ in range(digits):
        live = i > 0  # digits beyond the leading one add nothing
        num = dr.select(live, num * base + m.UInt64(i % base), num)
        den = dr.select(live, den * base, den)
        i = i // base
    return m.Float64(num) / m.Float64(den)


def halton_value(index, dim: int):
    """Coordinate ``dim`` (0-based; base = the ``dim+1``-th prime) of Halton point ``index``."""
    return radical_inverse(PRIMES[check_int(dim, "dim", 0, MAX_DIM)], index)


def hammersley_value(index, dim: int, m: int = HAMMERSLEY_M):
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


def hammersley_value_f32(index, dim: int, m: int = HAMMERSLEY_M):
    return to_float32(hammersley_value(index, dim, m))


# ------------------------------------------------------------ lanes
class PointsLanes(Lanes):
    """Lane ``j`` holds the index of its next point; ``next_float64`` takes
    the point's first coordinate, ``next_points`` the whole point."""

    DRJIT_STRUCT = {"index": object, "meta": object}  # index: UInt32 of the next point
    LANE_BYTES = 4
    FIRST_INDEX = 0  # the index of point number 0
    DIMENSIONS = MAX_DIM  # coordinates a point offers

    @classmethod
    def create(cls, spec, seeds: np.ndarray, block: int | None, params: dict) -> Lanes:
        spec.build(seeds, params)  # the parameters are checked as for a host stream
        return cls._new(spec, len(seeds), params, index=dr.full(backend().UInt32, cls.FIRST_INDEX, len(seeds)))

    @staticmethod
    def value(index, dim: int, params: dict):
        """Coordinate ``dim`` (a Python int) of the points of ``index`` (Float64)."""
        raise NotImplementedError

    def _next_index(self):
        return self.index + 1

    def _advance(self):
        self.index = self._next_index()
        self._settle()

    def next_float64(self):
        value = self.value(self.index, 0, self.meta.params)
        self._advance()
        return value

    def next_points(self, dim: int) -> list:
        dim = check_int(dim, "dim", 1, MAX_DIM + 1)
        point = [self.value(self.index, d, self.meta.params) for d in range(dim)]
        self._advance()
        return point


class HaltonLanes(PointsLanes):
    FIRST_INDEX = 1  # Halton indices start at 1

    @staticmethod
    def value(index, dim: int, params: dict):
        return halton_value(index, dim)

    @property
    def capacity(self):
        return MAX_INDEX - int(dr.max(self.index)[0]) + 1  # uint32 indices end at 2**32 - 1


class HammersleyLanes(PointsLanes):
    DIMENSIONS = MAX_DIM + 1  # p/m, then one radical inverse per prime

    @staticmethod
    def value(index, dim: int, params: dict):
        return hammersley_value(index, dim, params["m"])

    def _next_index(self):
        nxt = self.index + 1
        return dr.select(nxt >= self.meta.params["m"], 0, nxt)  # the set of m points repeats
