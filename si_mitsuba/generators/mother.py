"""``mother``: Marsaglia's mother-of-all multiply-with-carry generator, in the
lag-4 form of Agner Fog's randomc library (docs/design.md section 4).

State ``x1..x4`` (``x1`` newest) and ``carry``. One step::

    S = 2111111111*x4 + 1492*x3 + 1776*x2 + 5115*x1 + carry     (< 2**63)
    x4, x3, x2 = x3, x2, x1;  x1 = S mod 2**32;  carry = S >> 32

output ``x1``, value ``x1 / 2**32``. Seeding from a 32-bit seed: ``s = seed``,
then five times ``s = (s * 29943829 - 1) mod 2**32``, giving ``x1, x2, x3,
x4, carry`` in that order; then 19 steps are discarded.

The step is not affine (the carry), so there is no jump table: a few streams
step in plain Python integers, many streams step together in numpy, and
``advance(n)`` generates the ``n`` values and discards them (cost linear in
``n``). :class:`MotherLanes` is the same step in Dr.Jit.
"""

from __future__ import annotations

import numpy as np

from ._jit import backend
from .bitsource import BitSource, as_seed_array
from .lanes import Lanes

COEFFICIENTS = (5115, 1776, 1492, 2111111111)  # multipliers of x1, x2, x3, x4
SEED_MULTIPLIER = 29943829
DISCARD = 19
SEED_BITS = 32
_NUMPY_FROM = 16  # this many streams or more: step them in numpy


def seed_state(seeds: np.ndarray) -> np.ndarray:
    """``(K, 5)`` uint64 rows ``[x1, x2, x3, x4, carry]`` from the seeds
    (before the 19 discarded steps)."""
    s = np.asarray(seeds, dtype=np.uint64)
    words = []
    for _ in range(5):
        s = (s * np.uint64(SEED_MULTIPLIER) - np.uint64(1)) & np.uint64(0xFFFFFFFF)
        words.append(s)
    return np.stack(words, axis=1)


def _steps_python(word: list[int], n: int, out) -> None:
    """``n`` steps of one state ``[x1, x2, x3, x4, carry]`` (updated in place);
    outputs into ``out`` (or discarded when ``out`` is None)."""
    a1, a2, a3, a4 = COEFFICIENTS
    x1, x2, x3, x4, c = word
    for k in range(n):
        s = a4 * x4 + a3 * x3 + a2 * x2 + a1 * x1 + c
        x4, x3, x2, x1, c = x3, x2, x1, s & 0xFFFFFFFF, s >> 32
        if out is not None:
            out[k] = x1
    word[:] = [x1, x2, x3, x4, c]


def _steps_numpy(state: np.ndarray, n: int) -> np.ndarray:
    """``n`` steps of every row of ``state`` (``(K, 5)`` uint64, in place)."""
    a = [np.uint64(v) for v in COEFFICIENTS]
    x1, x2, x3, x4, c = (state[:, i].copy() for i in range(5))
    out = np.empty((state.shape[0], n), dtype=np.uint32)
    low, shift = np.uint64(0xFFFFFFFF), np.uint64(32)
    for k in range(n):
        s = a[3] * x4 + a[2] * x3 + a[1] * x2 + a[0] * x1 + c
        x4, x3, x2, x1, c = x3, x2, x1, s & low, s >> shift
        out[:, k] = x1
    state[:] = np.stack([x1, x2, x3, x4, c], axis=1)
    return out


class MotherBits(BitSource):
    name = "mother"
    STATE = ("words",)

    def __init__(self, seeds):
        seeds = as_seed_array(seeds, SEED_BITS)
        state = seed_state(seeds)
        _steps_numpy(state, DISCARD)
        self.words = state.tolist()  # per stream [x1, x2, x3, x4, carry]
        super().__init__(len(self.words))

    def raw(self, n: int) -> np.ndarray:
        if self.width >= _NUMPY_FROM:
            state = np.array(self.words, dtype=np.uint64)
            out = _steps_numpy(state, n)
            self.words = state.tolist()
            return out
        out = np.empty((self.width, n), dtype=np.uint32)
        for w, row in zip(self.words, out):
            buf = [0] * n
            _steps_python(w, n, buf)
            row[:] = buf
        return out

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        return raw * 2.0**-32


class MotherLanes(Lanes):
    # x1 (newest) .. x4: UInt32 history; carry: UInt32
    DRJIT_STRUCT = {"x1": object, "x2": object, "x3": object, "x4": object, "carry": object, "meta": object}
    LANE_BYTES = 20

    @classmethod
    def from_source(cls, source: MotherBits) -> dict:
        state = np.array(source.words, dtype=np.uint32)  # seeded, 19 steps discarded
        return {k: backend().UInt32(state[:, i]) for i, k in enumerate(("x1", "x2", "x3", "x4", "carry"))}

    def next_uint32(self):
        m = backend()
        a1, a2, a3, a4 = COEFFICIENTS
        s = (
            m.UInt64(self.x4) * a4
            + m.UInt64(self.x3) * a3
            + m.UInt64(self.x2) * a2
            + m.UInt64(self.x1) * a1
            + m.UInt64(self.carry)
        )  # < 2**63
        self.x4, self.x3, self.x2 = self.x3, self.x2, self.x1
        self.x1 = m.UInt32(s & 0xFFFFFFFF)
        self.carry = m.UInt32(s >> 32)
        self._settle()
        return self.x1

    def next_float64(self):
        return backend().Float64(self.next_uint32()) * 2.0**-32
