"""``rand``: the linear congruential generator of the paper (the Microsoft C
runtime's ``rand``).

``x <- (214013 x + 2531011) mod 2**32``, output ``(x >> 16) & 0x7FFF``
(``RAND_MAX = 32767``), value ``rand() / 32767.0``: both 0 and 1 are
reachable, as in the paper. ``srand(seed)`` sets ``x_0 = seed``, so streams
seeded ``s, s+1, ...`` are offsets on one cycle of length 2**32 and
neighbouring seeds give correlated streams: that is what a C program seeding
``srand(seed + trial)`` gets, faithful to the paper, not a defect here.

The recurrence is affine, so ``advance(n)`` jumps in closed form
(:func:`._affine.jump`). :class:`RandLanes` is the same recurrence in Dr.Jit.
"""

from __future__ import annotations

import numpy as np

from ._affine import affine_jump, affine_states
from ._jit import backend, divide_exactly
from .bitsource import BitSource, as_seed_array
from .errors import check_count
from .lanes import Lanes

MULTIPLIER = 214013
INCREMENT = 2531011
RAND_MAX = 32767
SEED_BITS = 32


def output(x: np.ndarray) -> np.ndarray:
    """The 15-bit output of a state: ``(x >> 16) & 0x7FFF``."""
    return ((x >> np.uint64(16)) & np.uint64(RAND_MAX)).astype(np.uint32)


MASK32 = 0xFFFFFFFF


class RandBits(BitSource):
    name = "rand"
    STATE = ("x",)

    def __init__(self, seeds):
        self.x = as_seed_array(seeds, SEED_BITS)  # the LCG state, one per stream (uint64)
        super().__init__(len(self.x))

    def raw(self, n: int) -> np.ndarray:
        states = affine_states(self.x, INCREMENT, MULTIPLIER, n, mask=MASK32)
        if n:
            self.x = states[:, -1].copy()
        return output(states)

    def advance(self, n: int) -> RandBits:
        self.x = affine_jump(self.x, INCREMENT, MULTIPLIER, check_count(n), mask=MASK32)
        return self

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        return raw / float(RAND_MAX)


class RandLanes(Lanes):
    DRJIT_STRUCT = {"x": object, "meta": object}  # x: UInt32 LCG state per lane
    LANE_BYTES = 4

    @classmethod
    def from_source(cls, source: RandBits) -> dict:
        return {"x": backend().UInt32(source.x.astype(np.uint32))}

    def _step(self):
        self.x = self.x * MULTIPLIER + INCREMENT  # wraps mod 2**32
        self._settle()
        return (self.x >> 16) & RAND_MAX

    def next_uint32(self):
        return self._step()

    def next_float64(self):
        return divide_exactly(backend().Float64(self._step()), float(RAND_MAX))
