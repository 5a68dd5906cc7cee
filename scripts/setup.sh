#!/usr/bin/env bash
# Make this checkout runnable on a fresh machine: a virtual environment in
# .venv with the package (editable) and its test tools, and a libLLVM >= 16
# for Dr.Jit's CPU backend. Idempotent: a second run only checks.
# Sourced by scripts/main.sh and scripts/test.sh; exports DRJIT_LIBLLVM_PATH.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

say() { printf '[setup] %s\n' "$*" >&2; }

# --- libLLVM >= 16 --------------------------------------------------------
find_llvm() {
    local best="" bestv=0 f v
    for f in /usr/lib/*-linux-gnu/libLLVM*.so* /usr/lib64/libLLVM*.so* /usr/lib/libLLVM*.so* \
             /usr/local/lib/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so*; do
        [ -e "$f" ] || continue
        v=$(basename "$f" | sed -n 's/^libLLVM[-.]\([0-9][0-9]*\).*/\1/p')
        [ -n "$v" ] || continue
        if [ "$v" -ge 16 ] && [ "$v" -gt "$bestv" ]; then best="$f"; bestv="$v"; fi
    done
    printf '%s' "$best"
}

if [ -n "${DRJIT_LIBLLVM_PATH:-}" ]; then
    # the library's own version (LLVM 15 would abort at the first kernel), as si_mitsuba checks it at import
    "${PYTHON:-python3}" "$root/si_mitsuba/_environment.py" "$DRJIT_LIBLLVM_PATH" >/dev/null ||
        { say "DRJIT_LIBLLVM_PATH=$DRJIT_LIBLLVM_PATH is refused (above); unset it to let the set-up find one"; exit 1; }
else
    llvm="$(find_llvm)"
    if [ -z "$llvm" ]; then
        if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
            say "no libLLVM >= 16 found; installing Debian's libllvm19"
            export DEBIAN_FRONTEND=noninteractive
            apt-get update -qq >/dev/null
            apt-get install -y -qq libllvm19 >/dev/null
            llvm="$(find_llvm)"
        fi
    fi
    if [ -z "$llvm" ]; then
        say "Dr.Jit's CPU backend needs libLLVM 16 or newer (LLVM 15 aborts with 'Cannot select ... fminimum')."
        say "Install one (Debian/Ubuntu: sudo apt-get install libllvm19) or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= 16."
        exit 1
    fi
    export DRJIT_LIBLLVM_PATH="$llvm"
fi

# --- virtual environment -------------------------------------------------
py="${PYTHON:-python3}"
stamp=.venv/.si-mitsuba-installed
if [ ! -x .venv/bin/python ]; then
    say "creating .venv"
    "$py" -m venv .venv
fi
# A .venv that is another checkout's environment (a link to it): installing here would silently
# re-point that checkout's editable install to this one. Refuse, naming both.
owner="$(.venv/bin/python -I -c 'import importlib.util as u, os
s = u.find_spec("si_mitsuba")
print(os.path.dirname(os.path.dirname(s.origin)) if s and s.origin else "")' 2>/dev/null || true)"
if [ -n "$owner" ] && [ -d "$owner" ] && [ "$(cd "$owner" && pwd -P)" != "$(pwd -P)" ]; then
    say ".venv ($(readlink -f .venv)) is the environment of another checkout: its editable si_mitsuba is"
    say "$owner, and this checkout is $root. Installing here would re-point that checkout's environment"
    say "to this one. Give this checkout its own environment (rm .venv, the link, and run again), or run from $owner."
    exit 1
fi
if [ ! -e "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    say "installing si-mitsuba and its dependencies into .venv"
    .venv/bin/python -m pip install -q --upgrade pip >/dev/null
    .venv/bin/python -m pip install -q -e ".[test]"
    touch "$stamp"
fi
export PATH="$root/.venv/bin:$PATH"
