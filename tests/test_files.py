"""The bottom layer's files (si_mitsuba/files.py): the disk cache read and
written by name and length, and shipped by value into another cache folder
as the cluster's workers get it."""

import ast
import os
from pathlib import Path

import drjit as dr
import numpy as np

import si_mitsuba
from si_mitsuba import files
from si_mitsuba.study import cluster

PACKAGE = Path(si_mitsuba.__file__).parent


def _imports(path: Path) -> set[str]:
    """The modules ``path`` imports (relative imports resolved inside si_mitsuba)."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(parts[: len(parts) - node.level]) if node.level else ""
            found.add(".".join(filter(None, [base, node.module])))
    return found


def test_files_is_the_bottom_layer_and_the_generators_do_not_reach_up():
    assert not {m for m in _imports(PACKAGE / "files.py") if m.startswith("si_mitsuba")}
    for path in (PACKAGE / "generators").glob("*.py"):
        up = {m for m in _imports(path) if m.startswith(("si_mitsuba.study", "si_mitsuba.transport"))}
        assert not up, (path.name, up)


def test_cache_serves_shorter_requests_and_skips_damaged_files(tmp_path, monkeypatch):
    monkeypatch.setenv("SI_MITSUBA_CACHE", str(tmp_path))
    assert files.cached_lengths("x") == [] and files.load_cached("x", 1) is None
    assert files.store_cached("x", np.arange(5.0)) and files.store_cached("x", np.arange(9.0))
    files.cache_file("x", 7).write_bytes(b"not numpy")  # damaged: passed over
    assert files.cached_lengths("x") == [5, 7, 9]
    np.testing.assert_array_equal(files.load_cached("x", 6), np.arange(6.0))
    assert files.load_cached("x", 10) is None
    length, data = files.longest_cached("x", 1 << 20)
    assert length == 9 and data == files.cache_file("x", 9).read_bytes()
    assert files.longest_cached("x", 10) is None  # over the limit


def test_worker_setup_ships_the_cache_by_value(tmp_path, monkeypatch):
    monkeypatch.setenv("SI_MITSUBA_CACHE", str(tmp_path / "client"))
    files.store_cached("pi_powers", np.linspace(0.0, 1.0, 12))
    shipped = cluster._cache_files()
    assert list(shipped) == ["pi_powers"] and shipped["pi_powers"][0] == 12
    monkeypatch.setenv("SI_MITSUBA_CACHE", str(tmp_path / "worker"))
    setup = cluster.worker_setup(dr.thread_count(), si_mitsuba.variant, os.environ.get("DRJIT_LIBLLVM_PATH"), shipped)
    setup()
    np.testing.assert_array_equal(files.load_cached("pi_powers", 12), np.linspace(0.0, 1.0, 12))
