"""Files: atomic writes and the package's disk cache (the bottom layer; it
imports nothing of si_mitsuba).

Atomic writes: every file is written to a temporary name in the same folder
and renamed into place (an atomic step on POSIX file systems), so an
interrupted run never leaves a file that looks complete. The temporary file
is created by :func:`tempfile.mkstemp` with mode 0600; before the rename it
is given the mode an ordinary ``open`` would give it (0666 less the
process's umask).

The disk cache: one folder (``$SI_MITSUBA_CACHE`` or
``~/.cache/si_mitsuba``) of numpy arrays, each named ``<stem>_<length>.npy``
(e.g. ``pi_powers_50000.npy``, the first 50000 powers of pi): an array of a
given length serves every request for at most that many values.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

# ------------------------------------------------------------ atomic files

_UMASK_LOCK = threading.Lock()


def file_mode() -> int:
    """The mode ``open`` gives a new file: 0666 less the process's umask
    (read and restored at once: the umask can only be read by setting it)."""
    with _UMASK_LOCK:
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


def atomic_write(path: Path | str, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, give it the
    umask's mode (:func:`file_mode`), then rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        write(tmp)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# ------------------------------------------------------------ the disk cache


def cache_dir() -> Path:
    """The cache folder: ``$SI_MITSUBA_CACHE``, else ``~/.cache/si_mitsuba``."""
    return Path(os.environ.get("SI_MITSUBA_CACHE") or Path.home() / ".cache" / "si_mitsuba")


def cache_file(stem: str, length: int) -> Path:
    """The cache's file of ``length`` values of ``stem``."""
    return cache_dir() / f"{stem}_{int(length)}.npy"


def cached_lengths(stem: str) -> list[int]:
    """The lengths of ``stem``'s cached files, increasing (empty without any)."""
    folder = cache_dir()
    if not folder.is_dir():
        return []
    pattern = re.compile(rf"{re.escape(stem)}_(\d+)\.npy$")
    return sorted(int(m.group(1)) for p in folder.iterdir() if (m := pattern.match(p.name)))


def load_cached(stem: str, count: int) -> np.ndarray | None:
    """The first ``count`` values of ``stem`` from the shortest readable
    cached file that holds them, or ``None`` (an unreadable file is passed over)."""
    for length in cached_lengths(stem):
        if length >= count:
            try:
                values = np.load(cache_file(stem, length))
            except (OSError, ValueError):
                continue
            if values.shape == (length,):
                return values[:count].copy()
    return None


def store_cached(stem: str, values: np.ndarray) -> bool:
    """Write the 1-D ``values`` of ``stem`` into the cache, atomically;
    ``False`` where the folder cannot be written (a read-only home: computed
    again next time)."""
    try:
        atomic_write(cache_file(stem, len(values)), lambda tmp: np.save(tmp, values))
    except OSError:
        return False
    return True


def longest_cached(stem: str, limit_bytes: int) -> tuple[int, bytes] | None:
    """``(length, bytes)`` of ``stem``'s longest cached file (to ship to
    another machine's cache), or ``None`` where there is none, it cannot be
    read, or it is larger than ``limit_bytes``."""
    lengths = cached_lengths(stem)
    if not lengths:
        return None
    path = cache_file(stem, lengths[-1])
    try:
        if path.stat().st_size > limit_bytes:
            return None
        return lengths[-1], path.read_bytes()
    except OSError:
        return None
