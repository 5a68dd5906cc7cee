"""Find a usable libLLVM and choose the Mitsuba variant, before Mitsuba loads.

Dr.Jit's LLVM backend needs libLLVM 16 or newer: with Debian's LLVM 15 it
aborts the process ("Cannot select ... fminimum"), which no ``try`` can catch.
So the library is chosen here, by version, before ``drjit`` is imported, and
handed to Dr.Jit through ``DRJIT_LIBLLVM_PATH`` (which a user may also set).
"""

from __future__ import annotations

import glob
import os
import re

MIN_LLVM = 16

_SEARCH_DIRS = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
    "/opt/homebrew/opt/llvm/lib",
    "/usr/local/opt/llvm/lib",
)

LLVM_HELP = (
    f"si_mitsuba needs libLLVM {MIN_LLVM} or newer for Dr.Jit's LLVM (CPU) backend "
    "(LLVM 15 aborts with 'Cannot select ... fminimum'). Install one, e.g. "
    "on Debian/Ubuntu `apt-get install libllvm19` (scripts/setup.sh does this "
    "when run as root), or point DRJIT_LIBLLVM_PATH at a libLLVM.so of "
    f"version {MIN_LLVM} or newer."
)


class SetupError(RuntimeError):
    """The machine lacks something si_mitsuba needs; the message says what."""


def _llvm_version(path: str) -> int | None:
    m = re.search(r"libLLVM[-.](\d+)", os.path.basename(path))
    if m is None:
        m = re.search(r"llvm-?(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm() -> str | None:
    """The newest libLLVM of version >= MIN_LLVM on this machine, or None."""
    found = []
    for d in _SEARCH_DIRS + tuple(glob.glob("/usr/lib/llvm-*/lib")):
        for path in glob.glob(os.path.join(d, "libLLVM*.so*")) + glob.glob(os.path.join(d, "libLLVM*.dylib")):
            v = _llvm_version(path)
            if v is not None and v >= MIN_LLVM:
                found.append((v, path))
    return max(found)[1] if found else None


def configure_libllvm() -> str | None:
    """Set DRJIT_LIBLLVM_PATH to a good libLLVM unless the user chose one."""
    chosen = os.environ.get("DRJIT_LIBLLVM_PATH")
    if chosen:
        if not os.path.exists(chosen):
            raise SetupError(f"DRJIT_LIBLLVM_PATH={chosen!r} does not exist. " + LLVM_HELP)
        return chosen
    path = find_libllvm()
    if path is not None:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


def choose_variant(llvm_path: str | None) -> str:
    """SI_MITSUBA_VARIANT if set, else cuda_ad_rgb where CUDA works, else llvm_ad_rgb."""
    import drjit as dr
    import mitsuba as mi

    wanted = os.environ.get("SI_MITSUBA_VARIANT")
    if wanted:
        if wanted not in mi.variants():
            raise SetupError(
                f"SI_MITSUBA_VARIANT={wanted!r} is not a Mitsuba variant of this "
                f"installation; choose one of {mi.variants()}"
            )
        if wanted.startswith("scalar_"):
            raise SetupError(
                f"SI_MITSUBA_VARIANT={wanted!r}: scalar variants are not supported; use llvm_ad_rgb or cuda_ad_rgb"
            )
        if wanted.startswith("llvm_") and llvm_path is None:
            raise SetupError(LLVM_HELP)
        return wanted
    if dr.has_backend(dr.JitBackend.CUDA):
        return "cuda_ad_rgb"
    if llvm_path is None or not dr.has_backend(dr.JitBackend.LLVM):
        raise SetupError(LLVM_HELP)
    return "llvm_ad_rgb"
