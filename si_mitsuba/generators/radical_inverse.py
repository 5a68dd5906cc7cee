"""Radical inverse, Halton and Hammersley on the host (numpy), exact.

``phi_b(i)``: the base-``b`` digits of ``i`` mirrored about the radix point.
It is computed as a ratio of integers ``N / b**K`` (``K`` the number of
digits of ``i``); both are below 2**53 for every index this package accepts
(:data:`MAX_INDEX`) and every base up to the :data:`MAX_DIM`-th prime, so the
one float64 division is the correctly rounded value.

Halton point ``i`` = ``(phi_2(i), phi_3(i), phi_5(i), ...)``, ``i = 1, 2, ...``
(dimension ``d``, counted from 0, uses the ``(d+1)``-th prime). Hammersley
point ``i`` of ``m`` = ``(i/m, phi_2(i), phi_3(i), ...)``, ``i = 0 .. m-1``,
then the set repeats. Their 1D streams are the first coordinates:
``phi_2(1), phi_2(2), ...`` and ``0, 1/m, 2/m, ...``. Both are deterministic:
the seed is ignored. Their state is the index of the next point, so
``advance(n)`` jumps by adding ``n`` to it. The Dr.Jit versions and the
lanes are in :mod:`.points_jit`.
"""

from __future__ import annotations

import numpy as np

from .bitsource import BitSource
from .errors import GeneratorError, check_count, check_int

MAX_DIM = 64  # dimensions offered (bases up to the 64th prime, 311)
MAX_INDEX = (1 << 32) - 1  # indices are uint32, as in the Dr.Jit version
HAMMERSLEY_M = 10000  # the default size of the Hammersley point set


def _first_primes(count: int) -> tuple[int, ...]:
    primes, k = [], 2
    while len(primes) < count:
        if all(k % p for p in primes if p * p <= k):
            primes.append(k)
        k += 1
    return tuple(primes)


PRIMES = _first_primes(MAX_DIM)


def prime(dim: int) -> int:
    """The base of dimension ``dim`` (0-based): 2, 3, 5, ..."""
    return PRIMES[check_int(dim, "dim", 0, MAX_DIM)]


def radical_inverse(base: int, index) -> np.ndarray:
    """``phi_base(index)`` for an integer array ``index`` (float64, correctly rounded)."""
    base = check_int(base, "base", 2, 1 << 16)
    i = np.asarray(index)
    if i.dtype.kind not in "iu" or (i.size and (i.min() < 0 or i.max() > MAX_INDEX)):
        raise GeneratorError(f"index must hold integers in [0, {MAX_INDEX}]")
    i = i.astype(np.int64)
    num = np.zeros_like(i)
    den = np.ones_like(i)
    b = np.int64(base)
    while (i > 0).any():
        live = i > 0
        num = np.where(live, num * b + i % b, num)
        den = np.where(live, den * b, den)
        i = i // b
    return num / den


def halton_points(first: int, n: int, dim: int) -> np.ndarray:
    """Halton points with indices ``first .. first+n-1``, shape ``(n, dim)``."""
    idx = np.arange(first, first + n, dtype=np.int64)
    return np.stack([radical_inverse(prime(d), idx) for d in range(dim)], axis=1).reshape(n, dim)


def hammersley_points(first: int, n: int, dim: int, m: int) -> np.ndarray:
    """Hammersley points (of ``m``) at positions ``first .. first+n-1`` of the
    repeating sequence, shape ``(n, dim)``."""
    idx = np.arange(first, first + n, dtype=np.int64) % m
    cols = [idx / m] + [radical_inverse(prime(d), idx) for d in range(dim - 1)]
    return np.stack(cols, axis=1).reshape(n, dim)


def _check_dim(dim) -> int:
    dim = check_int(dim, "dim", 1)
    if dim > MAX_DIM:
        raise GeneratorError(f"dim must be at most {MAX_DIM} (the bases are the first {MAX_DIM} primes), got {dim}")
    return dim


class HaltonSource(BitSource):
    name = "halton"
    deterministic = True
    has_raw = False

    STATE = ("next_index",)

    def __init__(self):
        super().__init__(1)
        self.next_index = 1  # Halton indices start at 1

    def _reserve(self, n: int) -> None:
        if self.next_index + n - 1 > MAX_INDEX:
            raise GeneratorError(f"halton: index would pass {MAX_INDEX} (uint32 indices)")

    def advance(self, n: int) -> HaltonSource:
        n = check_count(n)
        self._reserve(n)
        self.next_index += n
        return self

    def values(self, n: int) -> np.ndarray:
        return self.native_points(n, 1).reshape(1, -1)

    def native_points(self, n: int, dim: int) -> np.ndarray:
        n, dim = check_count(n), _check_dim(dim)
        self._reserve(n)
        pts = halton_points(self.next_index, n, dim)
        self.next_index += n
        return pts


class HammersleySource(BitSource):
    name = "hammersley"
    deterministic = True
    has_raw = False

    STATE = ("position",)

    def __init__(self, m: int = HAMMERSLEY_M):
        super().__init__(1)
        self.m = check_int(m, "m", 1, MAX_INDEX + 1)
        self.position = 0  # position in the repeating sequence of m points

    def params(self) -> dict:
        return {"m": self.m}

    def advance(self, n: int) -> HammersleySource:
        self.position = (self.position + check_count(n)) % self.m
        return self

    def values(self, n: int) -> np.ndarray:
        return self.native_points(n, 1).reshape(1, -1)

    def native_points(self, n: int, dim: int) -> np.ndarray:
        n, dim = check_count(n), _check_dim(dim)
        pts = hammersley_points(self.position, n, dim, self.m)
        self.position = (self.position + n) % self.m
        return pts
