"""``rand``: the linear congruential generator of the paper (the Microsoft C
runtime's ``rand``).

``x <- (214013 x + 2531011) mod 2**32``, output ``(x >> 16) & 0x7FFF``
(``RAND_MAX = 32767``), value ``rand() / 32767.0``: both 0 and 1 are
reachable, as in the paper. ``srand(seed)`` sets ``x_0 = seed``, so streams
seeded ``s, s+1, ...`` are offsets on one cycle of length 2**32 and
neighbouring seeds give correlated streams: that is what a C program seeding
``srand(seed + trial)`` gets, faithful to the paper, not a defect here.
"""

from __future__ import annotations

import numpy as np

from ._affine import affine_states
from .bitsource import BitSource, as_seed_array

MULTIPLIER = 214013
INCREMENT = 2531011
RAND_MAX = 32767
SEED_BITS = 32


def output(x: np.ndarray) -> np.ndarray:
    """The 15-bit output of a state: ``(x >> 16) & 0x7FFF``."""
    return ((x >> np.uint64(16)) & np.uint64(RAND_MAX)).astype(np.uint32)


class RandBits(BitSource):
    name = "rand"

    def __init__(self, seeds):
        self.state = as_seed_array(seeds, SEED_BITS)     # x, one per stream
        super().__init__(len(self.state))

    def raw(self, n: int) -> np.ndarray:
        states = affine_states(self.state, INCREMENT, MULTIPLIER, n, mask=0xFFFFFFFF)
        if n:
            self.state = states[:, -1].copy()
        return output(states)

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        return raw / float(RAND_MAX)
