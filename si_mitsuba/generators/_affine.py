"""Jump tables for affine recurrences ``x <- a x + c (mod 2**64)``, shared by
the linear congruential bit sources (rand, drand48, pcg32).

With ``A_k = a**k`` and ``G_k = 1 + a + ... + a**(k-1)`` (both mod 2**64),
``k`` steps from ``x`` give ``A_k x + c G_k``. numpy's uint64 arithmetic wraps
modulo 2**64, so a block of ``k = 1..B`` consecutive states is two vector
multiply-adds instead of ``B`` dependent steps; a modulus ``2**m`` with
``m <= 64`` is a mask afterwards, because ``2**m`` divides ``2**64``.
"""

from __future__ import annotations

from functools import cache

import numpy as np

MASK64 = (1 << 64) - 1
BLOCK = 4096  # states computed per vector step


@cache
def jump_tables(a: int, block: int = BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """``(A, G)``, uint64 arrays of length ``block + 1`` with ``A[k] = a**k``
    and ``G[k] = sum_{i<k} a**i`` (mod 2**64), ``k = 0 .. block``."""
    A = np.empty(block + 1, dtype=np.uint64)
    G = np.empty(block + 1, dtype=np.uint64)
    ak, gk = 1, 0
    for k in range(block + 1):
        A[k], G[k] = ak, gk
        gk = (gk + ak) & MASK64
        ak = (ak * a) & MASK64
    A.flags.writeable = False
    G.flags.writeable = False
    return A, G


def affine_states(x0: np.ndarray, c: np.ndarray | int, a: int, n: int, mask: int = MASK64) -> np.ndarray:
    """States ``x_1 .. x_n`` after ``x0`` (shape ``(K,)``) as a ``(K, n)`` uint64
    array, for ``x <- (a x + c) mod (mask + 1)``; ``c`` a scalar or shape ``(K,)``."""
    x = np.asarray(x0, dtype=np.uint64).reshape(-1, 1)
    c = np.asarray(c, dtype=np.uint64).reshape(-1, 1) if np.ndim(c) else np.uint64(c)
    out = np.empty((x.shape[0], n), dtype=np.uint64)
    A, G = jump_tables(a)
    done = 0
    while done < n:
        m = min(BLOCK, n - done)
        block = (A[1 : m + 1] * x + c * G[1 : m + 1]) & np.uint64(mask)
        out[:, done : done + m] = block
        x = block[:, -1:]
        done += m
    return out


def jump(a: int, n: int) -> tuple[int, int]:
    """``(A_n, G_n)`` (mod 2**64) for any ``n >= 0``, by squaring: with
    ``(A_k, G_k)`` known, ``A_2k = A_k**2`` and ``G_2k = G_k (1 + A_k)``, and
    one more step is ``A_{k+1} = a A_k``, ``G_{k+1} = a G_k + 1``; ``n`` steps
    from ``x`` are then ``A_n x + c G_n`` (Brown's jump-ahead)."""
    A, G = 1, 0
    for bit in bin(n)[2:] if n else "":
        A, G = (A * A) & MASK64, (G * (1 + A)) & MASK64
        if bit == "1":
            A, G = (a * A) & MASK64, (a * G + 1) & MASK64
    return A, G


def affine_jump(x: np.ndarray, c: np.ndarray | int, a: int, n: int, mask: int = MASK64) -> np.ndarray:
    """The states ``n`` steps after ``x`` (uint64 array), for ``x <- (a x + c) mod (mask + 1)``."""
    A, G = jump(a, n)
    x = np.asarray(x, dtype=np.uint64)
    c = np.asarray(c, dtype=np.uint64)
    return (np.uint64(A) * x + c * np.uint64(G)) & np.uint64(mask)
