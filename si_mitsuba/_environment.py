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


try:
    from .errors import SiMitsubaError
except ImportError:  # run as a script (scripts/setup.sh): errors.py by its path, importing nothing else
    import importlib.util

    _spec = importlib.util.spec_from_file_location(
        "_si_mitsuba_errors", os.path.join(os.path.dirname(__file__), "errors.py")
    )
    _errors = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_errors)
    SiMitsubaError = _errors.SiMitsubaError


class SetupError(SiMitsubaError, RuntimeError):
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


def check_libllvm(path: str) -> int:
    """The major version of the libLLVM at ``path`` (one the user names), or
    a :class:`SetupError` naming the path when it does not exist, is not a
    shared library, is not libLLVM, or is older than :data:`MIN_LLVM`
    (Dr.Jit would abort the process at its first kernel). The version is
    the library's own answer (``LLVMGetVersion``, LLVM 16's C API; an older
    libLLVM lacks it), not its file name."""
    import ctypes

    where = f"DRJIT_LIBLLVM_PATH={path!r}"
    if not os.path.exists(path):
        raise SetupError(f"{where} does not exist. " + LLVM_HELP)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise SetupError(f"{where} cannot be read ({e}). " + LLVM_HELP) from None
    if magic not in (b"\x7fELF", b"\xcf\xfa\xed\xfe", b"\xca\xfe\xba\xbe"):
        raise SetupError(f"{where} is not a shared library (it starts with {magic!r}). " + LLVM_HELP)
    try:
        lib = ctypes.CDLL(path)
    except OSError as e:
        raise SetupError(f"{where} cannot be loaded ({e}). " + LLVM_HELP) from None
    if not hasattr(lib, "LLVMGetVersion"):
        if hasattr(lib, "LLVMContextCreate"):
            named = _llvm_version(os.path.realpath(path)) or _llvm_version(path)
            version = f"libLLVM {named}," if named else "a libLLVM"
            raise SetupError(
                f"{where} is {version} older than {MIN_LLVM} (it lacks LLVMGetVersion): Dr.Jit would abort "
                "at its first kernel. " + LLVM_HELP
            )
        raise SetupError(f"{where} is a shared library but not libLLVM (no LLVM C API). " + LLVM_HELP)
    major, minor, patch = (ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint())
    lib.LLVMGetVersion(ctypes.byref(major), ctypes.byref(minor), ctypes.byref(patch))
    if major.value < MIN_LLVM:
        raise SetupError(f"{where} is libLLVM {major.value}.{minor.value}, older than {MIN_LLVM}. " + LLVM_HELP)
    return major.value


def configure_libllvm() -> str | None:
    """Set DRJIT_LIBLLVM_PATH to a good libLLVM unless the user chose one
    (then checked: :func:`check_libllvm`)."""
    chosen = os.environ.get("DRJIT_LIBLLVM_PATH")
    if chosen:
        check_libllvm(chosen)
        return chosen
    path = find_libllvm()
    if path is not None:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")
"""The variants si_mitsuba runs on: RGB (the patches carry three channels) and AD (the adjoint)."""


def _no_llvm(llvm_path: str | None) -> SetupError:
    if llvm_path:
        return SetupError(f"Dr.Jit's LLVM backend did not load from DRJIT_LIBLLVM_PATH={llvm_path!r}. " + LLVM_HELP)
    return SetupError(LLVM_HELP)


def choose_variant(llvm_path: str | None) -> str:
    """SI_MITSUBA_VARIANT if set (one of :data:`SUPPORTED_VARIANTS`, its
    backend available), else cuda_ad_rgb where CUDA works, else llvm_ad_rgb."""
    import drjit as dr
    import mitsuba as mi

    wanted = os.environ.get("SI_MITSUBA_VARIANT")
    if wanted:
        if wanted not in SUPPORTED_VARIANTS:
            known = "" if wanted in mi.variants() else " (nor a Mitsuba variant of this installation)"
            raise SetupError(
                f"SI_MITSUBA_VARIANT={wanted!r} is not supported{known}: si_mitsuba runs on llvm_ad_rgb (the "
                "CPU) and cuda_ad_rgb (a GPU) only; the patches carry RGB and the adjoint needs AD, so no "
                "scalar, mono, spectral or polarized variant. Use llvm_ad_rgb, or leave it unset"
            )
        if wanted not in mi.variants():
            raise SetupError(
                f"SI_MITSUBA_VARIANT={wanted!r} is not a Mitsuba variant of this "
                f"installation; choose one of {mi.variants()}"
            )
        if wanted.startswith("cuda_") and not dr.has_backend(dr.JitBackend.CUDA):
            raise SetupError(
                f"SI_MITSUBA_VARIANT={wanted!r}: CUDA is not available on this machine (no GPU or no CUDA "
                "driver that Dr.Jit can load); use llvm_ad_rgb, or leave SI_MITSUBA_VARIANT unset"
            )
        if wanted.startswith("llvm_") and (llvm_path is None or not dr.has_backend(dr.JitBackend.LLVM)):
            raise _no_llvm(llvm_path)
        return wanted
    if dr.has_backend(dr.JitBackend.CUDA):
        return "cuda_ad_rgb"
    if llvm_path is None or not dr.has_backend(dr.JitBackend.LLVM):
        raise _no_llvm(llvm_path)
    return "llvm_ad_rgb"


if __name__ == "__main__":  # scripts/setup.sh: python3 si_mitsuba/_environment.py PATH checks a user's libLLVM
    import sys

    try:
        print(check_libllvm(sys.argv[1]))
    except SetupError as e:
        print(e, file=sys.stderr)
        sys.exit(1)
