"""``mt19937``: the Mersenne twister MT19937 (Matsumoto and Nishimura 1998).

``init_genrand(seed)`` seeding, ``genrand_int32()`` output (tempered), value
``genrand_int32() / 2**32`` (in [0, 1), exact in float64). Streams seeded
``s, s+1, ...`` are what a C program calling ``init_genrand(seed + trial)``
gets. Own implementation; the test compares it with numpy's legacy-seeded
``MT19937`` (``numpy.random.RandomState(seed)``).

The twist is vectorised: the 624 new words fall into four runs whose inputs
are all known when the run starts (words ``i+1`` and ``i+397`` are old for
``i < 227``, and the new words computed by the previous run after that), so
each run is one numpy expression over all ``K`` states at once.

There is no cheap jump (it would take a polynomial in GF(2) of degree
19937), so ``advance(n)`` generates the ``n`` values and discards them (cost
linear in ``n``). The 624 words of a state are too many for Dr.Jit
registers: its lanes are :class:`~.lanes.BufferedLanes`, fed from here.
"""

from __future__ import annotations

import numpy as np

from .bitsource import BitSource, as_seed_array

N, M = 624, 397
MATRIX_A = np.uint32(0x9908B0DF)
UPPER = np.uint32(0x80000000)
LOWER = np.uint32(0x7FFFFFFF)
ONE = np.uint32(1)
SEED_BITS = 32


def init_genrand(seeds: np.ndarray) -> np.ndarray:
    """The ``(K, 624)`` uint32 state words of ``init_genrand(seed)`` for each seed."""
    mt = np.empty((len(seeds), N), dtype=np.uint32)
    mt[:, 0] = seeds.astype(np.uint32)
    prev = mt[:, 0].astype(np.uint64)
    for i in range(1, N):
        prev = (np.uint64(1812433253) * (prev ^ (prev >> np.uint64(30))) + np.uint64(i)) & np.uint64(0xFFFFFFFF)
        mt[:, i] = prev
    return mt


def _mix(upper_from: np.ndarray, lower_from: np.ndarray, far: np.ndarray) -> np.ndarray:
    y = (upper_from & UPPER) | (lower_from & LOWER)
    return far ^ (y >> ONE) ^ ((y & ONE) * MATRIX_A)  # MATRIX_A where y is odd


def twist(mt: np.ndarray) -> None:
    """Generate the next 624 words of every state in place."""
    # i = 0 .. 226: words i, i+1 and i+397 are all still old
    mt[:, 0 : N - M] = _mix(mt[:, 0 : N - M], mt[:, 1 : N - M + 1], mt[:, M:N])
    # i = 227 .. 453 and 454 .. 622: word i+397-624 = i-227 is new (from the run before)
    for lo, hi in ((N - M, 2 * (N - M)), (2 * (N - M), N - 1)):
        mt[:, lo:hi] = _mix(mt[:, lo:hi], mt[:, lo + 1 : hi + 1], mt[:, lo - (N - M) : hi - (N - M)])
    # i = 623: its neighbour is the new word 0
    mt[:, N - 1] = _mix(mt[:, N - 1], mt[:, 0], mt[:, M - 1])


def temper(y: np.ndarray) -> np.ndarray:
    y = y ^ (y >> np.uint32(11))
    y = y ^ ((y << np.uint32(7)) & np.uint32(0x9D2C5680))
    y = y ^ ((y << np.uint32(15)) & np.uint32(0xEFC60000))
    return y ^ (y >> np.uint32(18))


class MT19937Bits(BitSource):
    name = "mt19937"
    STATE = ("mt", "index")
    STATE_BYTES = 2 * N * 4  # the words, and as much again for the twist's temporaries

    def __init__(self, seeds):
        self.mt = init_genrand(as_seed_array(seeds, SEED_BITS))  # (K, 624) state words
        self.index = N  # next word to output; N: twist first
        super().__init__(self.mt.shape[0])

    def raw(self, n: int) -> np.ndarray:
        out = np.empty((self.width, n), dtype=np.uint32)
        done = 0
        while done < n:
            if self.index == N:
                twist(self.mt)
                self.index = 0
            m = min(N - self.index, n - done)
            out[:, done : done + m] = temper(self.mt[:, self.index : self.index + m])
            self.index += m
            done += m
        return out

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        return raw * 2.0**-32
