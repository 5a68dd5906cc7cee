"""``pcg32``: Dr.Jit's PCG32 (O'Neill's PCG-XSH-RR 64/32), seeded the way
Mitsuba's ``independent`` sampler seeds it, so a ``pcg32`` stream is what
``independent`` draws.

How a seed maps to a PCG32 state (Mitsuba 3.9 ``PCG32Sampler::seed`` and
Dr.Jit's ``PCG32::seed``):

1. A 64-bit ``seed`` is the pair ``(sampler_seed, lane) = (seed >> 32,
   seed & 0xFFFFFFFF)``: ``sampler_seed`` is the value ``independent`` is
   seeded with (its ``seed`` parameter plus the render seed), ``lane`` the
   index of the sample in its wavefront (:func:`pcg32_seed` builds it).
2. ``v0, v1 = sample_tea_32(sampler_seed, lane)``: four rounds of the Tiny
   Encryption Algorithm (:func:`tea`).
3. ``PCG32.seed(initstate=v0, initseq=v1)``: ``inc = (v1 << 1) | 1``,
   ``state = 0``; one step; ``state += v0``; one step.

So lane ``j`` of ``independent`` seeded ``s`` equals the stream seeded
``(s << 32) + j``, and streams ``seed, seed+1, ...`` are consecutive lanes of
one ``independent`` wavefront (decorrelated by TEA, unlike the LCGs).

Each value uses one 32-bit output ``u``: value ``(u >> 9) * 2**-23``,
exactly Dr.Jit's ``next_float32`` (23 random bits; the float32 that
``independent.next_1d`` returns, here as a float64).

The recurrence is affine, so ``advance(n)`` jumps in closed form
(:func:`._affine.jump`). :class:`PCG32Lanes` holds one Dr.Jit ``PCG32`` per lane.
"""

from __future__ import annotations

import numpy as np

from ._affine import affine_jump, affine_states
from ._jit import backend
from .bitsource import BitSource, as_seed_array
from .errors import check_count, check_int
from .lanes import Lanes

MULTIPLIER = 0x5851F42D4C957F2D
SEED_BITS = 64
TEA_ROUNDS = 4


def pcg32_seed(sampler_seed: int, lane: int) -> int:
    """The ``pcg32`` seed of lane ``lane`` of ``independent`` seeded ``sampler_seed``."""
    return (check_int(sampler_seed, "sampler_seed", 0, 1 << 32) << 32) | check_int(lane, "lane", 0, 1 << 32)


def tea(v0: np.ndarray, v1: np.ndarray, rounds: int = TEA_ROUNDS) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba's ``sample_tea_32``: the Tiny Encryption Algorithm on uint32 arrays."""
    v0, v1 = np.array(v0, dtype=np.uint32), np.array(v1, dtype=np.uint32)
    total = np.uint32(0)
    for _ in range(rounds):
        total = np.uint32((int(total) + 0x9E3779B9) & 0xFFFFFFFF)
        v0 = v0 + (
            ((v1 << np.uint32(4)) + np.uint32(0xA341316C))
            ^ (v1 + total)
            ^ ((v1 >> np.uint32(5)) + np.uint32(0xC8013EA4))
        )
        v1 = v1 + (
            ((v0 << np.uint32(4)) + np.uint32(0xAD90777D))
            ^ (v0 + total)
            ^ ((v0 >> np.uint32(5)) + np.uint32(0x7E95761E))
        )
    return v0, v1


def output(old: np.ndarray) -> np.ndarray:
    """PCG-XSH-RR: the 32-bit output of a state (before its step)."""
    xorshifted = (((old >> np.uint64(18)) ^ old) >> np.uint64(27)).astype(np.uint32)
    rot = (old >> np.uint64(59)).astype(np.uint32)
    return (xorshifted >> rot) | (xorshifted << ((np.uint32(0) - rot) & np.uint32(31)))


def seed_state(seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(state, inc)`` (uint64 arrays) of the PCG32 for each 64-bit seed."""
    v0, v1 = tea((seeds >> np.uint64(32)).astype(np.uint32), (seeds & np.uint64(0xFFFFFFFF)).astype(np.uint32))
    inc = (v1.astype(np.uint64) << np.uint64(1)) | np.uint64(1)
    state = affine_states(np.zeros_like(inc), inc, MULTIPLIER, 1)[:, 0] + v0.astype(np.uint64)
    state = affine_states(state, inc, MULTIPLIER, 1)[:, 0]
    return state, inc


class PCG32Bits(BitSource):
    name = "pcg32"
    STATE = ("x", "inc")

    def __init__(self, seeds):
        self.x, self.inc = seed_state(as_seed_array(seeds, SEED_BITS))  # state and increment per stream
        super().__init__(len(self.x))

    def raw(self, n: int) -> np.ndarray:
        # the output of step k uses the state before it: x_0 .. x_{n-1}
        states = affine_states(self.x, self.inc, MULTIPLIER, n)
        old = np.concatenate([self.x[:, None], states[:, :-1]], axis=1)
        if n:
            self.x = states[:, -1].copy()
        return output(old)

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        return (raw >> np.uint32(9)) * 2.0**-23

    def advance(self, n: int) -> PCG32Bits:
        self.x = affine_jump(self.x, self.inc, MULTIPLIER, check_count(n))
        return self


class PCG32Lanes(Lanes):
    DRJIT_STRUCT = {"rng": object, "meta": object}  # rng: Dr.Jit's PCG32, one state per lane
    LANE_BYTES = 16

    @classmethod
    def from_source(cls, source: PCG32Bits) -> dict:
        m = backend()
        rng = m.PCG32()
        rng.state, rng.inc = m.UInt64(source.x), m.UInt64(source.inc)
        return {"rng": rng}

    def _words(self) -> dict:
        return {"x": self.rng.state, "inc": self.rng.inc}

    def _set_words(self, words: dict) -> None:
        self.rng.state, self.rng.inc = words["x"], words["inc"]

    def next_uint32(self):
        u = self.rng.next_uint32()
        self._settle()
        return u

    def next_float64(self):
        return backend().Float64(self.next_uint32() >> 9) * 2.0**-23  # = next_float32, exactly

    def next_float32(self):
        f = self.rng.next_float32()
        self._settle()
        return f
