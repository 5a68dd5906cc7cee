"""Which Dr.Jit backend the lanes live on: the one of the Mitsuba variant
when Mitsuba is loaded with a variant set (``cuda_*`` -> ``drjit.cuda.ad``,
else ``drjit.llvm.ad``), so lanes mix with ``mi.Float`` / ``mi.UInt32``;
without Mitsuba, ``drjit.llvm.ad`` (works on every machine); and the two
float helpers every lanes class shares."""

from __future__ import annotations

import sys
from types import ModuleType

import drjit as dr

ONE_MINUS_EPS32 = 1.0 - 2.0**-24  # the largest float32 below 1


def backend() -> ModuleType:
    mi = sys.modules.get("mitsuba")
    variant = None
    if mi is not None:
        try:
            variant = mi.variant()
        except Exception:  # no variant chosen yet
            variant = None
    if variant and variant.startswith("cuda"):
        import drjit.cuda.ad as m
    else:
        import drjit.llvm.ad as m
    return m


def to_float32(x64):
    """A float64 array in [0, 1] as float32, rounded to nearest but never
    rounded up to 1.0 from a value below 1 (a value that is exactly 1, as
    ``rand`` can give, stays 1)."""
    m = backend()
    f = m.Float32(x64)
    return dr.select(x64 < 1.0, dr.minimum(f, ONE_MINUS_EPS32), f)


def divide_exactly(x, constant: float):
    """``x / constant``, correctly rounded. Dr.Jit turns a division by a
    literal into a multiplication by its reciprocal (off by an ulp for some
    ``x``); an opaque divisor keeps the IEEE division."""
    return x / dr.opaque(type(x), constant)
