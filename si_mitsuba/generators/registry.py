"""The generators, one entry each: everything the package needs to know of a
generator is its entry here.

An entry names the host bit source (:mod:`.bitsource`), the Dr.Jit lanes
class (:mod:`.lanes`), the sampler family of the Mitsuba plugins
(``plugins/samplers.py``: ``"stream"`` in-register lanes, ``"buffered"``
host-made blocks, ``"file"`` blocks of a file or of ``os.urandom``,
``"points"`` the points of a low-discrepancy set, ``"blocks"`` consecutive
blocks of one deterministic stream), whether it is deterministic (one
stream, the seed ignored), the bits of its seeds, and its keyword
parameters with their defaults. Adding a generator is its module (bit
source and lanes class) and one line here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from .bitsource import BitSource, as_seed_array
from .drand48 import Drand48Bits, Drand48Lanes
from .errors import GeneratorError
from .lanes import BufferedLanes, Lanes
from .mother import MotherBits, MotherLanes
from .mt19937 import MT19937Bits
from .pcg32 import PCG32Bits, PCG32Lanes
from .points_jit import HaltonLanes, HammersleyLanes
from .powers_of_pi import PiPowersSource
from .radical_inverse import HAMMERSLEY_M, HaltonSource, HammersleySource
from .rand import RandBits, RandLanes
from .truerandom import TrueRandomBits


@dataclass(frozen=True)
class Spec:
    name: str
    source: type[BitSource]  # seeds (list), **params -> source; deterministic: **params only
    lanes: type[Lanes]
    sampler: str  # the sampler family of plugins/samplers.py
    deterministic: bool = False
    seed_bits: int = 32
    params: Mapping[str, object] = field(default_factory=dict)  # keyword parameters and defaults

    def __post_init__(self):
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))

    def with_defaults(self, params: dict) -> dict:
        """``params`` checked against this entry, the missing ones at their defaults."""
        check_params(self.name, params)
        return {**self.params, **params}

    def build(self, seeds, params: dict) -> BitSource:
        """The bit source for ``seeds`` (checked, though ignored by the deterministic sequences)."""
        params = self.with_defaults(params)
        if self.deterministic:
            as_seed_array(seeds, self.seed_bits)  # still a bad seed is an error, though it is unused
            return self.source(**params)
        return self.source(seeds, **params)


_ENTRIES = (
    Spec("rand", RandBits, RandLanes, "stream"),
    Spec("drand48", Drand48Bits, Drand48Lanes, "stream"),
    Spec("mt19937", MT19937Bits, BufferedLanes, "buffered"),
    Spec("mother", MotherBits, MotherLanes, "stream"),
    Spec("truerandom", TrueRandomBits, BufferedLanes, "file", params={"path": None, "segment": None}),
    Spec("halton", HaltonSource, HaltonLanes, "points", deterministic=True),
    Spec("hammersley", HammersleySource, HammersleyLanes, "points", deterministic=True, params={"m": HAMMERSLEY_M}),
    Spec("pi_powers", PiPowersSource, BufferedLanes, "blocks", deterministic=True),
    Spec("pcg32", PCG32Bits, PCG32Lanes, "stream", seed_bits=64),
)

#: The entries by name, in the order of docs/design.md section 4
SPECS: dict[str, Spec] = {s.name: s for s in _ENTRIES}


def spec(name) -> Spec:
    if not isinstance(name, str) or name not in SPECS:
        raise GeneratorError(f"name: unknown generator {name!r}; valid names: {', '.join(SPECS)}")
    return SPECS[name]


def check_params(name: str, params: dict, extra: tuple[str, ...] = ()) -> None:
    allowed = tuple(spec(name).params) + extra
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise GeneratorError(
            f"{', '.join(unknown)}: not a parameter of generator {name!r} "
            f"(it takes {', '.join(allowed) if allowed else 'no parameters'})"
        )


def build(name: str, seeds: list, params: dict) -> BitSource:
    """The bit source of generator ``name`` for ``seeds``."""
    return spec(name).build(seeds, params)
