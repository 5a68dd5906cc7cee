"""The consumer layer in Dr.Jit: ``W`` streams side by side, lane ``j`` the
host stream seeded ``seeds[j]``, value for value.

Every lane class is a PyTree (``DRJIT_STRUCT``, like Dr.Jit's own
``PCG32``), so a ``Lanes`` object can be the state of a symbolic
``dr.while_loop`` and a compiled loop over steps draws from it. Dr.Jit
rebuilds such objects with ``type(obj)()`` and copies only the fields named
in ``DRJIT_STRUCT``, so every field is listed there, the constant ones in a
plain Python object (``meta``) that Dr.Jit passes through untouched. The
field types are declared as ``object`` because the backend (LLVM or CUDA)
is the Mitsuba variant's, chosen at run time; Dr.Jit traverses the values.

Three kinds:

* in-register (``rand``, ``drand48``, ``mother``, ``pcg32``): the whole
  state is a few Dr.Jit words per lane; ``capacity`` is ``math.inf``.
* points (``halton``, ``hammersley``): a uint32 index per lane; the values
  come from :mod:`.points_jit`. The sequences are deterministic, so every
  lane is the one stream (the seeds are ignored, as in ``create``).
* host-buffered (``mt19937``: 624 words per lane are too much state;
  ``truerandom`` and ``pi_powers``: made on the host): each lane reads a
  block of its own host stream (``pi_powers``: one shared block, read at
  each lane's own position); ``capacity`` values remain before ``refill()``
  must load the next block. Reading past it is a :class:`GeneratorError`
  (eagerly at once; inside a symbolic loop, where no exception can be
  raised, the read is clamped and the error comes at the next eager use,
  ``capacity`` or ``refill``).
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from ._jit import backend
from .bitsource import as_seed_array
from .errors import GeneratorError, check_int
from .points_jit import divide_exactly, halton_value, hammersley_value, radical_inverse, to_float32
from .radical_inverse import MAX_DIM, MAX_INDEX
from . import drand48 as _drand48, mother as _mother, rand as _rand
from .mother import MotherBits
from .pcg32 import seed_state as pcg32_state

DEFAULT_DEVICE_ENTRIES = 1 << 24      # default block: at most this many buffered values in all


class Meta:
    """The constant part of a Lanes object (passed through by Dr.Jit)."""

    def __init__(self, name: str, width: int, **extra):
        self.name = name
        self.width = width
        self.__dict__.update(extra)


class Lanes:
    """Base class: ``width``, ``next_float64``, ``next_float32``,
    ``next_uint32``, ``next_points``, ``capacity``, ``refill``."""

    DRJIT_STRUCT = {"meta": object}

    def __init__(self):
        self.meta = None

    @property
    def name(self) -> str:
        return self.meta.name

    @property
    def width(self) -> int:
        return self.meta.width

    def next_float64(self):
        raise NotImplementedError

    def _settle(self) -> None:
        """After an eager step, schedule the new state for evaluation with the
        next kernel, so repeated eager draws do not grow the lazy graph (the
        caveat of Dr.Jit's PCG32); inside a symbolic loop the loop does it."""
        if not dr.flag(dr.JitFlag.SymbolicScope):
            dr.schedule(self)

    def next_float32(self):
        """The next value rounded to float32 (``mi.Float``), never rounded up to 1."""
        return to_float32(self.next_float64())

    def next_uint32(self):
        raise GeneratorError(f"generator {self.name!r} has no raw integer output (next_uint32)")

    def next_points(self, dim: int) -> list:
        """The next point of every lane as ``dim`` Float64 arrays: consecutive
        values (Halton, Hammersley: their own ``dim``-dimensional point)."""
        dim = check_int(dim, "dim", 1)
        return [self.next_float64() for _ in range(dim)]

    @property
    def capacity(self):
        return math.inf

    def refill(self) -> None:
        """Load each lane's next block (host-buffered generators); else nothing."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, width={self.width})"


# ===================================================================== in-register
class RandLanes(Lanes):
    DRJIT_STRUCT = {"x": object, "meta": object}     # x: UInt32 LCG state per lane

    def _step(self):
        self.x = self.x * _rand.MULTIPLIER + _rand.INCREMENT          # wraps mod 2**32
        self._settle()
        return (self.x >> 16) & _rand.RAND_MAX

    def next_uint32(self):
        return self._step()

    def next_float64(self):
        return divide_exactly(backend().Float64(self._step()), float(_rand.RAND_MAX))


class Drand48Lanes(Lanes):
    DRJIT_STRUCT = {"x": object, "meta": object}     # x: UInt64 holding the 48-bit state

    def _step(self):
        self.x = (self.x * _drand48.MULTIPLIER + _drand48.INCREMENT) & _drand48.MASK48
        self._settle()
        return self.x

    def next_uint32(self):
        return backend().UInt32(self._step() >> 16)          # mrand48's 32 bits

    def next_float64(self):
        return backend().Float64(self._step()) * 2.0**-48


class MotherLanes(Lanes):
    # x1 (newest) .. x4: UInt32 history; carry: UInt32
    DRJIT_STRUCT = {"x1": object, "x2": object, "x3": object, "x4": object, "carry": object, "meta": object}

    def next_uint32(self):
        m = backend()
        a1, a2, a3, a4 = _mother.COEFFICIENTS
        s = (m.UInt64(self.x4) * a4 + m.UInt64(self.x3) * a3 + m.UInt64(self.x2) * a2
             + m.UInt64(self.x1) * a1 + m.UInt64(self.carry))                 # < 2**63
        self.x4, self.x3, self.x2 = self.x3, self.x2, self.x1
        self.x1 = m.UInt32(s & 0xFFFFFFFF)
        self.carry = m.UInt32(s >> 32)
        self._settle()
        return self.x1

    def next_float64(self):
        return backend().Float64(self.next_uint32()) * 2.0**-32


class PCG32Lanes(Lanes):
    DRJIT_STRUCT = {"rng": object, "meta": object}   # rng: Dr.Jit's PCG32, one state per lane

    def next_uint32(self):
        u = self.rng.next_uint32()
        self._settle()
        return u

    def next_float64(self):
        return backend().Float64(self.next_uint32() >> 9) * 2.0**-23      # = next_float32, exactly

    def next_float32(self):
        f = self.rng.next_float32()
        self._settle()
        return f



# ===================================================================== points
class PointsLanes(Lanes):
    """Halton / Hammersley: lane ``j`` holds the index of its next point."""

    DRJIT_STRUCT = {"index": object, "meta": object}  # index: UInt32 of the next point

    def _advance(self):
        if self.meta.name == "hammersley":
            nxt = self.index + 1
            self.index = dr.select(nxt >= self.meta.m, 0, nxt)     # the set of m points repeats
        else:
            self.index = self.index + 1
        self._settle()

    def next_float64(self):
        value = (radical_inverse(2, self.index) if self.meta.name == "halton"
                 else hammersley_value(self.index, 0, self.meta.m))
        self._advance()
        return value

    def next_points(self, dim: int) -> list:
        dim = check_int(dim, "dim", 1, MAX_DIM + 1)
        if self.meta.name == "halton":
            point = [halton_value(self.index, d) for d in range(dim)]
        else:
            point = [hammersley_value(self.index, d, self.meta.m) for d in range(dim)]
        self._advance()
        return point

    @property
    def capacity(self):
        if self.meta.name == "hammersley":
            return math.inf
        return MAX_INDEX - int(dr.max(self.index)[0]) + 1       # uint32 indices end at 2**32 - 1


# ===================================================================== host-buffered
class _Feed:
    """Host side of buffered lanes: the bit source, the host values not yet
    on the device, and the device block.

    Row ``r`` of the block holds host positions ``[base[r], base[r] + stride)``
    of stream ``r``; lane ``j`` reads row ``row[j]`` at its ``pos[j]``. Random
    generators have one row per lane; ``pi_powers`` one row shared by all.
    """

    def __init__(self, source, rows: int, lane_row: np.ndarray, block: int, raw: bool):
        self.source = source           # BitSource of width `rows`
        self.raw = raw                 # the block holds uint32 outputs (else float64 values)
        self.block = block
        self.lane_row = lane_row       # (W,) row of each lane
        self.host = np.empty((rows, 0), dtype=np.uint32 if raw else np.float64)
        self.h0 = 0                    # host position of column 0 of self.host
        self.base = np.zeros(rows, dtype=np.int64)
        self.stride = 0                # values per row on the device
        self.device = None             # flat UInt32 / Float64 array, rows * stride
        self.max_pos = 0               # largest lane pos, when known on the host (None: unknown)

    def load(self, pos: np.ndarray):
        """Move the block to the lanes' positions ``base[row] + pos`` and
        return the new per-lane pos."""
        p = self.base[self.lane_row] + pos                      # host position of each lane
        rows = self.host.shape[0]
        base = np.full(rows, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(base, self.lane_row, p)
        offset = p - base[self.lane_row]
        # keep host columns from min(base) on, and draw up to max(p) + block
        lo = int(base.min())
        self.host = self.host[:, lo - self.h0:]
        self.h0 = lo
        want = int(offset.max()) + self.block + int((base - lo).max())
        more = want - self.host.shape[1]
        avail = self.source.available()
        if avail is not None:
            more = min(more, avail)
        if more > 0:
            fresh = self.source.raw(more) if self.raw else self.source.values(more)
            self.host = np.concatenate([self.host, fresh], axis=1)
        self.stride = min(int(offset.max()) + self.block, self.host.shape[1] - int((base - lo).max()))
        cols = (base - lo)[:, None] + np.arange(self.stride)[None, :]
        block = np.take_along_axis(self.host, cols, axis=1) if self.stride > 0 else np.zeros((rows, 0), self.host.dtype)
        m = backend()
        self.device = (m.UInt32 if self.raw else m.Float64)(block.reshape(-1))
        self.base = base
        self.max_pos = int(offset.max())
        return offset


class BufferedLanes(Lanes):
    DRJIT_STRUCT = {"pos": object, "meta": object}   # pos: UInt32 read position of each lane in its row

    def _read(self):
        feed = self.meta.feed
        if dr.flag(dr.JitFlag.SymbolicScope):
            feed.max_pos = None                       # unknown until read back
        else:
            self._check(need=1)
            feed.max_pos += 1
        m = backend()
        last = max(feed.stride - 1, 0)
        index = self.meta.row_start + dr.minimum(self.pos, last)   # clamped: see the module docstring
        value = dr.gather(m.UInt32 if feed.raw else m.Float64, feed.device, index)
        self.pos = self.pos + 1
        self._settle()
        return value

    def _max_pos(self) -> int:
        feed = self.meta.feed
        if feed.max_pos is None:
            feed.max_pos = int(dr.max(self.pos)[0])
        return feed.max_pos

    def _limit_text(self) -> str:
        feed = self.meta.feed
        avail = feed.source.available()
        why = f"; the host stream has {avail} more values" if avail is not None else ""
        return f"block={feed.stride} values per lane{why}"

    def _check(self, need: int = 0) -> None:
        feed = self.meta.feed
        if self._max_pos() > feed.stride:
            raise GeneratorError(f"lanes of {self.name!r} read past their block ({self._limit_text()}) inside a "
                                 f"symbolic loop: those values were wrong; call refill() before, or use a larger block")
        if self._max_pos() + need > feed.stride:
            raise GeneratorError(f"lanes of {self.name!r} are empty ({self._limit_text()}): call refill()"
                                 + (" (no more values: the stream is exhausted)" if feed.source.available() == 0 else ""))

    def next_uint32(self):
        if not self.meta.feed.raw:
            return super().next_uint32()
        return self._read()

    def next_float64(self):
        value = self._read()
        return backend().Float64(value) * 2.0**-32 if self.meta.feed.raw else value

    @property
    def capacity(self) -> int:
        self._check()
        return self.meta.feed.stride - self._max_pos()

    def refill(self) -> None:
        self._check()
        feed = self.meta.feed
        pos = self.pos.numpy().astype(np.int64)
        self.pos = backend().UInt32(feed.load(pos))
        self.meta.row_start = backend().UInt32(feed.lane_row * feed.stride)


# ===================================================================== construction
def _check_seeds(seeds, bits: int) -> np.ndarray:
    """The lanes' seeds, validated, as a uint64 array."""
    try:
        seeds = np.asarray(seeds).reshape(-1) if isinstance(seeds, np.ndarray) else list(seeds)
    except TypeError:
        raise GeneratorError(f"seeds must be a sequence of integers, got {type(seeds).__name__}") from None
    if len(seeds) == 0:
        raise GeneratorError("seeds must hold at least one seed (one per lane)")
    return as_seed_array(seeds, bits)


def make_lanes(name: str, seeds, spec, block: int | None, params: dict) -> Lanes:
    m = backend()
    seeds = _check_seeds(seeds, spec.seed_bits)
    width = len(seeds)
    meta = Meta(name, width)

    def new(cls, **fields):
        obj = cls()
        for k, v in fields.items():
            setattr(obj, k, v)
        obj.meta = meta
        return obj

    if name == "rand":
        return new(RandLanes, x=m.UInt32(seeds.astype(np.uint32)))
    if name == "drand48":
        return new(Drand48Lanes, x=m.UInt64(_drand48.seed_state(seeds)))
    if name == "mother":
        state = np.array(MotherBits(seeds).words, dtype=np.uint32)     # seeded, 19 steps discarded
        cols = [m.UInt32(state[:, k]) for k in range(5)]
        return new(MotherLanes, x1=cols[0], x2=cols[1], x3=cols[2], x4=cols[3], carry=cols[4])
    if name == "pcg32":
        state, inc = pcg32_state(seeds)      # TEA + PCG32.seed, as independent
        rng = m.PCG32()
        rng.state, rng.inc = m.UInt64(state), m.UInt64(inc)
        return new(PCG32Lanes, rng=rng)
    if name in ("halton", "hammersley"):
        if name == "hammersley":
            meta.m = check_int(params.get("m", 10000), "m", 1, MAX_INDEX + 1)
        start = 1 if name == "halton" else 0
        return new(PointsLanes, index=dr.full(m.UInt32, start, width))

    # host-buffered
    from .registry import build

    if block is None:
        block = max(64, min(4096, DEFAULT_DEVICE_ENTRIES // width))
    block = check_int(block, "block", 1)
    if name == "pi_powers":
        source, rows, lane_row, raw = build(name, seeds[:1], params), 1, np.zeros(width, dtype=np.int64), False
    else:
        if name == "truerandom" and params.get("path") is not None and params.get("segment") is None and width > 1:
            raise GeneratorError("segment: truerandom lanes reading a file need segment= (values per seed), "
                                 "so that each lane reads its own part of the file")
        source, rows, lane_row, raw = build(name, seeds, params), width, np.arange(width, dtype=np.int64), True
    meta.feed = _Feed(source, rows, lane_row, block, raw)
    lanes = new(BufferedLanes, pos=dr.zeros(m.UInt32, width))
    meta.row_start = None
    lanes.refill()
    return lanes
