"""The code passes ruff's linter and formatter, with the configuration of
pyproject.toml ([tool.ruff]) and the ruff version pinned in its test extra."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("si_mitsuba", "plugins", "experiments", "benchmarks", "scenes", "tests")


def _ruff() -> str:
    try:
        from ruff import find_ruff_bin
    except ImportError:
        pytest.skip("ruff is not installed: scripts/setup.sh installs it with the test extra, pip install -e '.[test]'")
    return find_ruff_bin()


def _pinned() -> str:
    text = (ROOT / "pyproject.toml").read_text()
    match = re.search(r'"ruff==([^"]+)"', text)
    assert match, "pyproject.toml's test extra pins no ruff version"
    return match.group(1)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [_ruff(), *args, "--no-cache", *FOLDERS], cwd=ROOT, capture_output=True, text=True, check=False
    )


def test_ruff_is_the_pinned_version():
    out = subprocess.run([_ruff(), "--version"], capture_output=True, text=True, check=True).stdout
    pinned = _pinned()
    assert out.split()[-1] == pinned, (
        f"{out.strip()} is installed, pyproject.toml pins {pinned}: rerun scripts/setup.sh"
    )


def test_ruff_check():
    result = _run("check", "--output-format", "concise")
    assert result.returncode == 0, (
        "ruff check finds violations (`ruff check --fix` repairs those marked [*]):\n" + result.stdout + result.stderr
    )


def test_ruff_format():
    result = _run("format", "--check")
    assert result.returncode == 0, (
        "ruff format would change these files (`ruff format --diff` shows how, `ruff format` does it):\n"
        + result.stdout
        + result.stderr
    )
