"""The names of the generators and how to build their bit sources."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .bitsource import BitSource
from .drand48 import Drand48Bits
from .errors import GeneratorError
from .mother import MotherBits
from .mt19937 import MT19937Bits
from .pcg32 import PCG32Bits
from .powers_of_pi import PiPowersSource
from .radical_inverse import HaltonSource, HammersleySource
from .rand import RandBits
from .truerandom import TrueRandomBits


@dataclass(frozen=True)
class Spec:
    build: Callable[..., BitSource]    # seeds (list), **params -> source; deterministic: **params only
    deterministic: bool = False
    seed_bits: int = 32
    params: tuple[str, ...] = ()       # keyword parameters it accepts


SPECS: dict[str, Spec] = {
    "rand": Spec(RandBits),
    "drand48": Spec(Drand48Bits),
    "mt19937": Spec(MT19937Bits),
    "mother": Spec(MotherBits),
    "truerandom": Spec(TrueRandomBits, params=("path", "segment")),
    "halton": Spec(HaltonSource, deterministic=True),
    "hammersley": Spec(HammersleySource, deterministic=True, params=("m",)),
    "pi_powers": Spec(PiPowersSource, deterministic=True),
    "pcg32": Spec(PCG32Bits, seed_bits=64),
}


def spec(name) -> Spec:
    if not isinstance(name, str) or name not in SPECS:
        raise GeneratorError(f"name: unknown generator {name!r}; valid names: {', '.join(SPECS)}")
    return SPECS[name]


def check_params(name: str, params: dict, extra: tuple[str, ...] = ()) -> None:
    allowed = spec(name).params + extra
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise GeneratorError(f"{', '.join(unknown)}: not a parameter of generator {name!r} "
                             f"(it takes {', '.join(allowed) if allowed else 'no parameters'})")


def build(name: str, seeds: list, params: dict) -> BitSource:
    """The bit source for ``seeds`` (ignored by the deterministic sequences)."""
    s = spec(name)
    if s.deterministic:
        from .bitsource import as_seed_array

        as_seed_array(seeds, s.seed_bits)     # still a bad seed is an error, though it is unused
        return s.build(**params)
    return s.build(seeds, **params)
