"""The consumer layer on the host: one stream of one generator.

A :class:`Stream` turns its bit source's outputs into the uniform values and
points of docs/design.md section 4: a ``dim``-dimensional consumer takes
consecutive ``dim``-tuples of the 1D stream (the paper's point: stochastic
iteration uses consecutive tuples), except Halton and Hammersley, whose
points are ``dim``-dimensional by construction.

``state`` and ``advance(n)`` are those of the bit source (numpy's
``PCG64.state`` and ``advance``): setting a state taken earlier makes the
stream give the same values again, bit for bit.
"""

from __future__ import annotations

import numpy as np

from .bitsource import BitSource
from .errors import check_count, check_int


class Stream:
    """One stream: ``uniform(n)``, ``points(n, dim)``, ``raw(n)``."""

    def __init__(self, name: str, source: BitSource, seed: int | None):
        self.name = name
        self.seed = seed  # None for the deterministic sequences
        self.source = source  # one state (width 1)

    def uniform(self, n: int) -> np.ndarray:
        """The next ``n`` values of the stream, float64 of shape ``(n,)``."""
        return self.source.values(check_count(n))[0]

    def points(self, n: int, dim: int) -> np.ndarray:
        """The next ``n`` points, float64 of shape ``(n, dim)``."""
        n, dim = check_count(n), check_int(dim, "dim", 1)
        native = self.source.native_points(n, dim)
        if native is not None:
            return native
        return self.uniform(n * dim).reshape(n, dim)

    def raw(self, n: int) -> np.ndarray:
        """The next ``n`` raw integer outputs (GeneratorError if the generator has none)."""
        return self.source.raw(check_count(n))[0]

    @property
    def state(self) -> dict:
        """The bit source's state (a dict; see :attr:`.bitsource.BitSource.state`)."""
        return self.source.state

    @state.setter
    def state(self, state: dict) -> None:
        self.source.state = state

    def advance(self, n: int) -> Stream:
        """Jump ``n`` values ahead, as if ``uniform(n)`` had been drawn."""
        self.source.advance(check_count(n))
        return self

    def __repr__(self) -> str:
        return f"Stream({self.name!r}, seed={self.seed})"
