"""The bit-source layer: the state of one algorithm and its raw integer steps.

As in numpy's ``BitGenerator`` / ``Generator`` split, a bit source knows its
recurrence and nothing about its consumers; :class:`~.stream.Stream` (host)
and :mod:`.lanes` (Dr.Jit) consume it. A bit source holds ``K`` independent
states side by side (one per seed, vectorised over the first axis), so a
block of values for many lanes is one numpy computation; a host stream is
the case ``K = 1``.

Like numpy's bit generators, every bit source has a ``state`` (getter and
setter, a dict: see :mod:`._state`) and ``advance(n)``, which jumps ``n``
values ahead in every state: in closed form where the recurrence allows it
(the affine LCGs, the index of a sequence, the position in a file), else by
generating the values and discarding them (``mt19937``, ``mother``: cost
linear in ``n``).
"""

from __future__ import annotations

import copy

import numpy as np

from . import _state
from .errors import GeneratorError, check_count

_ADVANCE_VALUES = 1 << 22  # values generated at a time by the default advance(), over all states


class BitSource:
    """Base class. Subclasses set ``name`` and implement :meth:`raw` and
    :meth:`to_unit` (random generators) or override :meth:`values`
    (the deterministic sequences, which have no integer output)."""

    name = "?"
    deterministic = False  # one stream; the seed is ignored
    has_raw = True  # an integer output exists (next_uint32 in lanes)
    reproducible = True  # a restored state gives the same values again
    STATE: tuple[str, ...] = ()  # the attributes that hold the position (arrays, ints, lists)
    STATE_BYTES = 16  # host bytes of one state (for the memory estimate of lanes)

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

    # ------------------------------------------------------------ state
    def params(self) -> dict:
        """The construction parameters (a state made with others is foreign)."""
        return {}

    def _identity(self) -> dict:
        return {"generator": self.name, "params": self.params(), "width": self.width}

    @property
    def state(self) -> dict:
        """The position of every state: ``generator``, ``params``, ``width``,
        ``reproducible`` and one entry per attribute of ``STATE``."""
        out = {**self._identity(), "reproducible": self.reproducible}
        for key in self.STATE:
            value = getattr(self, key)
            out[key] = value.copy() if isinstance(value, np.ndarray) else copy.deepcopy(value)
        return out

    @state.setter
    def state(self, state: dict) -> None:
        who = f"{self.name} bit source"
        _state.check_match(self._identity(), state, ("generator", "params", "width"), who)
        restored = {}
        for key in self.STATE:
            value = getattr(self, key)
            if isinstance(value, np.ndarray):
                restored[key] = _state.array(state, key, value, who)
            elif isinstance(value, int):
                restored[key] = _state.integer(state, key, who)
            else:  # a list of lists of words
                restored[key] = _state.array(state, key, np.array(value, dtype=np.uint64), who).tolist()
        self.__dict__.update(restored)  # all or nothing

    def advance(self, n: int) -> BitSource:
        """Jump ``n`` values ahead in every state. Here by generating and
        discarding them, in blocks; sources with a closed-form jump override it."""
        n = check_count(n)
        step = max(1, _ADVANCE_VALUES // self.width)
        while n:
            m = min(n, step)
            self.raw(m) if self.has_raw else self.values(m)
            n -= m
        return self


def as_seed_array(seeds, bits: int) -> np.ndarray:
    """Validated seeds as a uint64 array (``check_seed`` on each).

    An unsigned numpy integer array is checked in one vectorised step: a
    sampler seeds a whole wavefront (10^6 lanes) on every render, and a
    Python check per lane would cost more than the render itself."""
    from .errors import check_seed

    if isinstance(seeds, np.ndarray) and seeds.dtype.kind == "u" and seeds.ndim == 1:
        if seeds.size and bits < 64 and int(seeds.max()) >= (1 << bits):
            check_seed(int(seeds.max()), bits)  # raises with the usual message
        return seeds.astype(np.uint64)
    return np.array([check_seed(s, bits) for s in seeds], dtype=np.uint64)
