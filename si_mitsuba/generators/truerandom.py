"""``truerandom``: bytes from the operating system, or from a file of true
random bytes.

Without ``path``: ``os.urandom``, the kernel's cryptographically secure
generator (ChaCha20 on Linux), seeded and reseeded from hardware entropy
(interrupt timing, RDRAND where present). It is *not* a physical source
itself, and it is not reproducible: the seed is ignored.

With ``path``: the bytes of that file (for example a download from a
quantum random number service), read as it is, so a run is reproducible. A
file too short for the run is a :class:`GeneratorError` saying how many
values it holds and how many were asked; it never wraps around. The seed is
ignored unless ``segment`` is given: then the stream seeded ``s`` reads the
values ``[s * segment, (s + 1) * segment)`` of the file, so streams of
different seeds never share a byte.

Either way four bytes, little-endian, make one ``uint32`` ``u``, and the value
is ``u / 2**32``.

The state of a file stream is its position in the file, and ``advance(n)``
moves it (past the end: a GeneratorError). The state of ``os.urandom`` has
no position and says ``reproducible: False``; ``advance(n)`` does nothing,
because its future values do not depend on how many were drawn.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .bitsource import BitSource, as_seed_array
from .errors import GeneratorError, check_count, check_int

BYTES_PER_VALUE = 4
SEED_BITS = 32


class TrueRandomBits(BitSource):
    name = "truerandom"

    def __init__(self, seeds, path: str | os.PathLike | None = None, segment: int | None = None):
        seeds = as_seed_array(seeds, SEED_BITS).tolist()
        super().__init__(len(seeds))
        self.path = None if path is None else Path(path)
        self.segment = segment
        if self.path is None:
            if segment is not None:
                raise GeneratorError("segment applies only to a file: give path= as well")
            self.reproducible = False
            return
        if segment is None and self.width > 1:
            raise GeneratorError(
                "segment: truerandom lanes reading a file need segment= (values per seed), "
                "so that each lane reads its own part of the file"
            )
        self.STATE = ("position",)
        if not self.path.is_file():
            raise GeneratorError(f"path: no such file {str(self.path)!r}")
        self.total = self.path.stat().st_size // BYTES_PER_VALUE  # whole values in the file
        if segment is None:
            self.start = np.zeros(self.width, dtype=np.int64)
            self.end = np.full(self.width, self.total, dtype=np.int64)
        else:
            segment = check_int(segment, "segment", 1)
            self.start = np.array(seeds, dtype=np.int64) * segment
            self.end = self.start + segment
        self.position = self.start.copy()  # next value index in the file, per stream

    def available(self) -> int | None:
        if self.path is None:
            return None
        return max(0, int(np.min(np.minimum(self.end, self.total) - self.position)))

    def params(self) -> dict:
        return {"path": None if self.path is None else str(self.path), "segment": self.segment}

    def advance(self, n: int) -> TrueRandomBits:
        n = check_count(n)
        if self.path is not None:
            self._check_held(self.position + n)
            self.position = self.position + n
        return self

    def _check_held(self, want: np.ndarray) -> None:
        """Raise unless every stream holds values up to ``want`` (exclusive)."""
        short = want > np.minimum(self.end, self.total)
        if short.any():
            j = int(np.argmax(short))
            held = int(min(self.end[j], self.total) - self.start[j])
            raise GeneratorError(
                f"path: {str(self.path)!r} holds {held} values (4 bytes each) for this stream "
                f"(file: {self.total} values, stream from value {int(self.start[j])}); "
                f"{int(want[j] - self.start[j])} were asked"
            )

    def raw(self, n: int) -> np.ndarray:
        if self.path is None:
            raw = np.frombuffer(os.urandom(BYTES_PER_VALUE * n * self.width), dtype="<u4")
            return raw.reshape(self.width, n).astype(np.uint32)
        want = self.position + n
        self._check_held(want)
        out = np.empty((self.width, n), dtype=np.uint32)
        with open(self.path, "rb") as f:
            for j in range(self.width):
                f.seek(int(self.position[j]) * BYTES_PER_VALUE)
                out[j] = np.frombuffer(f.read(BYTES_PER_VALUE * n), dtype="<u4")
        self.position = want
        return out

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        return raw * 2.0**-32
