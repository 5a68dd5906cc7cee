"""``drand48``: the 48-bit linear congruential generator of POSIX.

``x <- (0x5DEECE66D x + 0xB) mod 2**48``, value ``x / 2**48`` (the state
after the step; exact in float64). ``srand48(seed)`` sets
``x_0 = ((seed mod 2**32) << 16) | 0x330E``; streams seeded ``s, s+1, ...``
are offsets on one cycle (correlated neighbours, as in C).

Raw output: the 48-bit state (host); as a 32-bit integer (lanes'
``next_uint32``) its high 32 bits ``x >> 16``, the bits of ``mrand48``.

The recurrence is affine, so ``advance(n)`` jumps in closed form
(:func:`._affine.jump`). :class:`Drand48Lanes` is the same recurrence in Dr.Jit.
"""

from __future__ import annotations

import numpy as np

from ._affine import affine_jump, affine_states
from ._jit import backend
from .bitsource import BitSource, as_seed_array
from .errors import check_count
from .lanes import Lanes

MULTIPLIER = 0x5DEECE66D
INCREMENT = 0xB
MASK48 = (1 << 48) - 1
SEED_LOW = 0x330E
SEED_BITS = 32


def seed_state(seed):
    """``srand48(seed)``: the initial 48-bit state (an int, or elementwise on a uint64 array)."""
    if isinstance(seed, np.ndarray):
        return ((seed.astype(np.uint64) & np.uint64(0xFFFFFFFF)) << np.uint64(16)) | np.uint64(SEED_LOW)
    return ((seed & 0xFFFFFFFF) << 16) | SEED_LOW


class Drand48Bits(BitSource):
    name = "drand48"
    STATE = ("x",)

    def __init__(self, seeds):
        seeds = as_seed_array(seeds, SEED_BITS)
        self.x = np.array([seed_state(int(s)) for s in seeds], dtype=np.uint64)  # the 48-bit states
        super().__init__(len(self.x))

    def raw(self, n: int) -> np.ndarray:
        """The next ``n`` 48-bit states (uint64)."""
        states = affine_states(self.x, INCREMENT, MULTIPLIER, n, mask=MASK48)
        if n:
            self.x = states[:, -1].copy()
        return states

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        return raw.astype(np.float64) * 2.0**-48  # exact: 48 bits fit a double

    def advance(self, n: int) -> Drand48Bits:
        self.x = affine_jump(self.x, INCREMENT, MULTIPLIER, check_count(n), mask=MASK48)
        return self


class Drand48Lanes(Lanes):
    DRJIT_STRUCT = {"x": object, "meta": object}  # x: UInt64 holding the 48-bit state

    @classmethod
    def from_source(cls, source: Drand48Bits) -> dict:
        return {"x": backend().UInt64(source.x)}

    def _step(self):
        self.x = (self.x * MULTIPLIER + INCREMENT) & MASK48
        self._settle()
        return self.x

    def next_uint32(self):
        return backend().UInt32(self._step() >> 16)  # mrand48's 32 bits

    def next_float64(self):
        return backend().Float64(self._step()) * 2.0**-48
