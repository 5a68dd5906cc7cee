"""The bit-source layer: the state of one algorithm and its raw integer steps.

As in numpy's ``BitGenerator`` / ``Generator`` split, a bit source knows its
recurrence and nothing about its consumers; :class:`~.stream.Stream` (host)
and :mod:`.lanes` (Dr.Jit) consume it. A bit source holds ``K`` independent
states side by side (one per seed, vectorised over the first axis), so a
block of values for many lanes is one numpy computation; a host stream is
the case ``K = 1``.
"""

from __future__ import annotations

import numpy as np

from .errors import GeneratorError, check_count


class BitSource:
    """Base class. Subclasses set ``name`` and implement :meth:`raw` and
    :meth:`to_unit` (random generators) or override :meth:`values`
    (the deterministic sequences, which have no integer output)."""

    name = "?"
    deterministic = False   # one stream; the seed is ignored
    has_raw = True          # an integer output exists (next_uint32 in lanes)

    def __init__(self, width: int):
        self.width = width

    def raw(self, n: int) -> np.ndarray:
        """The next ``n`` raw integer outputs of every state, shape ``(K, n)``."""
        raise GeneratorError(f"generator {self.name!r} has no raw integer output")

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        """The published mapping of raw outputs to float64 values in [0, 1]."""
        raise NotImplementedError

    def values(self, n: int) -> np.ndarray:
        """The next ``n`` uniform values of every state, shape ``(K, n)``."""
        return self.to_unit(self.raw(check_count(n)))

    def available(self) -> int | None:
        """How many more values every state can still give (``None``: no limit)."""
        return None

    def native_points(self, n: int, dim: int) -> np.ndarray | None:
        """Points that are ``dim``-dimensional by construction (Halton,
        Hammersley), or ``None``: the consumer then takes consecutive tuples."""
        return None


def as_seed_array(seeds, bits: int) -> np.ndarray:
    """Validated seeds as a uint64 array (``check_seed`` on each).

    An unsigned numpy integer array is checked in one vectorised step: a
    sampler seeds a whole wavefront (10^6 lanes) on every render, and a
    Python check per lane would cost more than the render itself."""
    from .errors import check_seed

    if isinstance(seeds, np.ndarray) and seeds.dtype.kind == "u" and seeds.ndim == 1:
        if seeds.size and bits < 64 and int(seeds.max()) >= (1 << bits):
            check_seed(int(seeds.max()), bits)               # raises with the usual message
        return seeds.astype(np.uint64)
    return np.array([check_seed(s, bits) for s in seeds], dtype=np.uint64)
