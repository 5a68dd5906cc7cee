"""The set-up's refusals (si_mitsuba/_environment.py, scripts/setup.sh): a
DRJIT_LIBLLVM_PATH that is not libLLVM 16 or newer, and a variant
si_mitsuba does not run on, refused by name before Dr.Jit could abort."""

import _ctypes
import glob
import os
import shutil
import subprocess
import sys
from pathlib import Path

import drjit as dr
import pytest

from si_mitsuba import _environment as env
from si_mitsuba.errors import SiMitsubaError

ROOT = Path(__file__).resolve().parents[1]
OLD_LLVM = sorted(
    p
    for p in glob.glob("/usr/lib/*-linux-gnu/libLLVM-1[0-5].so*") + glob.glob("/usr/lib/llvm-1[0-5]/lib/libLLVM.so")
    if os.path.isfile(p)
)


def _bad_paths(tmp_path):
    text = tmp_path / "libLLVM-19.so"  # a name that says 19, a file that is not a library
    text.write_text("not a library\n")
    return [
        (str(tmp_path / "missing.so"), "does not exist"),
        (str(text), "is not a shared library (it starts with b'not '"),
        (_ctypes.__file__, "is a shared library but not libLLVM"),
        *[(p, "older than 16 (it lacks LLVMGetVersion): Dr.Jit would abort") for p in OLD_LLVM[:1]],
    ]


def test_a_user_libllvm_path_is_checked_by_its_own_version(tmp_path):
    for path, words in _bad_paths(tmp_path):
        with pytest.raises(env.SetupError) as info:
            env.check_libllvm(path)
        assert f"DRJIT_LIBLLVM_PATH={path!r}" in str(info.value) and words in str(info.value)
        assert isinstance(info.value, SiMitsubaError)
    good = os.environ["DRJIT_LIBLLVM_PATH"]  # the one these tests run with
    assert env.check_libllvm(good) >= env.MIN_LLVM


@pytest.mark.skipif(not OLD_LLVM, reason="no libLLVM older than 16 on this machine")
def test_import_with_an_old_libllvm_is_refused_not_aborted():
    proc = subprocess.run(
        [sys.executable, "-c", "import si_mitsuba"],
        env={**os.environ, "DRJIT_LIBLLVM_PATH": OLD_LLVM[0]},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-1500:])  # not 134 (abort)
    assert f"DRJIT_LIBLLVM_PATH={OLD_LLVM[0]!r}" in proc.stderr and "older than 16" in proc.stderr


def test_setup_sh_and_import_name_a_path_that_is_not_a_library(tmp_path):
    path = tmp_path / "libLLVM.so"
    path.write_text("#!/bin/sh\n")
    run = dict(env={**os.environ, "DRJIT_LIBLLVM_PATH": str(path)}, capture_output=True, text=True, timeout=120)
    proc = subprocess.run([sys.executable, "-c", "import si_mitsuba"], **run)
    assert proc.returncode == 1 and f"DRJIT_LIBLLVM_PATH={str(path)!r} is not a shared library" in proc.stderr
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "setup.sh")], **run)
    assert proc.returncode == 1, proc.stderr
    assert f"DRJIT_LIBLLVM_PATH={str(path)!r} is not a shared library" in proc.stderr
    assert f"DRJIT_LIBLLVM_PATH={path} is refused" in proc.stderr


@pytest.mark.parametrize("variant", ["llvm_ad_spectral", "llvm_ad_mono", "scalar_rgb", "llvm_ad_rgb_typo"])
def test_an_unsupported_variant_is_refused_by_name_with_what_to_use(monkeypatch, variant):
    monkeypatch.setenv("SI_MITSUBA_VARIANT", variant)
    with pytest.raises(env.SetupError) as info:
        env.choose_variant(os.environ["DRJIT_LIBLLVM_PATH"])
    message = str(info.value)
    assert f"SI_MITSUBA_VARIANT={variant!r} is not supported" in message and "Use llvm_ad_rgb" in message


@pytest.mark.skipif(dr.has_backend(dr.JitBackend.CUDA), reason="CUDA works here")
def test_cuda_without_cuda_says_cuda_is_unavailable(monkeypatch):
    monkeypatch.setenv("SI_MITSUBA_VARIANT", "cuda_ad_rgb")
    with pytest.raises(env.SetupError, match="'cuda_ad_rgb': CUDA is not available on this machine .* use llvm_ad_rgb"):
        env.choose_variant(os.environ["DRJIT_LIBLLVM_PATH"])
    monkeypatch.setenv("SI_MITSUBA_VARIANT", "llvm_ad_rgb")
    assert env.choose_variant(os.environ["DRJIT_LIBLLVM_PATH"]) == "llvm_ad_rgb"


@pytest.mark.skipif(sys.prefix == sys.base_prefix, reason="the tests do not run in a virtual environment")
def test_main_sh_refuses_a_venv_linked_to_another_checkouts_environment(tmp_path):
    import importlib.util

    owner = Path(importlib.util.find_spec("si_mitsuba").origin).parents[1]
    other = tmp_path / "second-checkout"  # a second checkout whose .venv links to this one's environment
    for part in ("scripts", "pyproject.toml", "si_mitsuba/_environment.py", "si_mitsuba/errors.py"):
        (other / part).parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if (ROOT / part).is_dir() else shutil.copy2)(ROOT / part, other / part)
    (other / ".venv").symlink_to(sys.prefix)
    proc = subprocess.run(
        ["bash", str(other / "scripts" / "main.sh"), "--only", "scalar_model"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "is the environment of another checkout" in proc.stderr and str(owner) in proc.stderr
    assert str(other) in proc.stderr and "re-point" in proc.stderr
    where = "import importlib.util as u; print(u.find_spec('si_mitsuba').origin)"
    after = subprocess.run([sys.executable, "-I", "-c", where], capture_output=True, text=True, timeout=60, cwd="/")
    assert Path(after.stdout.strip()).parents[1] == owner  # the environment still installs this checkout
