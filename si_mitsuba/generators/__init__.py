"""The uniform sequences of the study, exact to their published definitions.

Structured like ``numpy.random``: a *bit source* per algorithm (state and raw
integer steps, one small module each: :mod:`.rand`, :mod:`.drand48`,
:mod:`.mt19937`, :mod:`.mother`, :mod:`.truerandom`, :mod:`.pcg32`,
:mod:`.radical_inverse` (Halton, Hammersley), :mod:`.powers_of_pi`) and its
consumers: :class:`~.stream.Stream` on the host (numpy) and the lanes in
Dr.Jit (:mod:`.lanes`, each generator's class beside its bit source). One
entry of :mod:`.registry` per generator names all its pieces. Definitions
and check values: ``docs/generators.md`` and ``docs/design.md`` section 4.

>>> from si_mitsuba import generators as G
>>> s = G.create("rand", seed=1)
>>> s.uniform(2)                      # rand()/32767: 41/32767, 18467/32767
array([0.00125126, 0.56358531])
>>> L = G.lanes("mt19937", [1, 2, 3])  # three streams side by side in Dr.Jit
>>> L.next_float64()                  # == create("mt19937", seed).uniform(1) per lane

Independent streams are the same generator seeded ``seed, seed+1, ...``, as a
C program calling ``srand(seed + trial)`` would have them. For the LCGs
(``rand``, ``drand48``) these are offsets on one cycle, so neighbouring seeds
give correlated streams: faithful to the paper, not a bug. ``pcg32`` seeds
are the lanes of Mitsuba's ``independent`` sampler (see :mod:`.pcg32`). The
deterministic sequences (``halton``, ``hammersley``, ``pi_powers``) have one
stream: their seed is ignored. ``truerandom`` without a file is not
reproducible (see :mod:`.truerandom`).

Streams, bit sources and lanes have a ``state`` (getter and setter, a dict
as numpy's bit generators have) and streams and bit sources ``advance(n)``.
"""

from __future__ import annotations

from ..checks import check_allocation as _check_allocation
from .errors import GeneratorError
from .lanes import BufferedLanes, Lanes
from .lanes import check_seeds as _check_seeds
from .pcg32 import pcg32_seed
from .points_jit import (
    halton_value,
    halton_value_f32,
    hammersley_value,
    hammersley_value_f32,
    radical_inverse,
    radical_inverse_f32,
    to_float32,
)
from .powers_of_pi import MAX_LENGTH as PI_POWERS_MAX
from .powers_of_pi import pi_powers
from .radical_inverse import HAMMERSLEY_M
from .registry import SPECS as _SPECS
from .registry import Spec, spec
from .stream import Stream

__all__ = [
    "names",
    "is_deterministic",
    "seeded_names",
    "spec",
    "Spec",
    "create",
    "lanes",
    "lanes_nbytes",
    "GeneratorError",
    "Stream",
    "Lanes",
    "BufferedLanes",
    "HAMMERSLEY_M",
    "radical_inverse",
    "halton_value",
    "hammersley_value",
    "radical_inverse_f32",
    "halton_value_f32",
    "hammersley_value_f32",
    "to_float32",
    "pcg32_seed",
    "pi_powers",
    "PI_POWERS_MAX",
]


def names() -> list[str]:
    """The generator names, in the order of docs/design.md section 4."""
    return list(_SPECS)


def is_deterministic(name: str) -> bool:
    """True for the one-stream sequences (halton, hammersley, pi_powers)."""
    return spec(name).deterministic


def seeded_names() -> list[str]:
    """The generators whose seed selects a stream (every name but the deterministic ones)."""
    return [n for n in _SPECS if not _SPECS[n].deterministic]


def create(name: str, seed: int = 1, **params) -> Stream:
    """One host stream of generator ``name``.

    ``seed``: an integer in ``[0, 2**32)`` (``pcg32``: ``[0, 2**64)``, see
    :func:`pcg32_seed`); the deterministic sequences ignore it (a bad one is
    still an error). ``params``: those of the registry entry
    (``spec(name).params``, with their defaults): ``hammersley`` ``m``
    (:data:`HAMMERSLEY_M`); ``truerandom`` ``path=None`` (a file of bytes) and
    ``segment=None`` (values per seed in that file).
    """
    s = spec(name)
    source = s.build([seed], params)
    return Stream(name, source, None if s.deterministic else int(seed))


def lanes(name: str, seeds, block: int | None = None, **params) -> Lanes:
    """``len(seeds)`` streams side by side in Dr.Jit; lane ``j`` equals
    ``create(name, seeds[j], **params)`` value for value.

    ``block``: values per lane loaded at a time by the host-buffered
    generators (``mt19937``, ``truerandom``, ``pi_powers``); default
    ``min(4096, 2**24 // width)`` but at least 64. Ignored by the others.
    The lanes' memory is checked before anything is allocated
    (:func:`si_mitsuba.checks.check_allocation`, estimate :func:`lanes_nbytes`).
    """
    s = spec(name)
    params = s.with_defaults(params)
    seeds = _check_seeds(seeds, s.seed_bits)
    _check_allocation(
        s.lanes.nbytes(s, len(seeds), block),
        f"{len(seeds)} lanes of {name}",
        "the number of lanes (seeds)" + (" or block" if issubclass(s.lanes, BufferedLanes) else ""),
    )
    return s.lanes.create(s, seeds, block, params)


def lanes_nbytes(name: str, width: int, block: int | None = None) -> int:
    """An estimate of the bytes ``lanes(name, seeds, block)`` takes for ``width`` seeds."""
    s = spec(name)
    return s.lanes.nbytes(s, width, block)
