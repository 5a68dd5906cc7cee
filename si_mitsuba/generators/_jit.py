"""Which Dr.Jit backend the lanes live on: the one of the Mitsuba variant
when Mitsuba is loaded with a variant set (``cuda_*`` -> ``drjit.cuda.ad``,
else ``drjit.llvm.ad``), so lanes mix with ``mi.Float`` / ``mi.UInt32``;
without Mitsuba, ``drjit.llvm.ad`` (works on every machine)."""

from __future__ import annotations

import sys
from types import ModuleType


def backend() -> ModuleType:
    mi = sys.modules.get("mitsuba")
    variant = None
    if mi is not None:
        try:
            variant = mi.variant()
        except Exception:        # no variant chosen yet
            variant = None
    if variant and variant.startswith("cuda"):
        import drjit.cuda.ad as m
    else:
        import drjit.llvm.ad as m
    return m
