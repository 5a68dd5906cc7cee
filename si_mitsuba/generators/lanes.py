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

This module holds the machinery every lanes class shares; each generator's
own class lives beside its bit source and is named by its registry entry
(:mod:`.registry`). Three kinds:

* in-register (``rand``, ``drand48``, ``mother``, ``pcg32``, in their
  modules): the whole state is a few Dr.Jit words per lane, read from the
  host bit source at construction; ``capacity`` is ``math.inf``.
* points (``halton``, ``hammersley``, in :mod:`.points_jit`): a uint32 index
  per lane. The sequences are deterministic, so every lane is the one stream
  (the seeds are ignored, as in ``create``).
* host-buffered (:class:`BufferedLanes`, here (``mt19937``: 624 words per lane are too much state;
  ``truerandom`` and ``pi_powers``: made on the host): each lane reads a
  block of its own host stream (``pi_powers``: one shared block, read at
  each lane's own position); ``capacity`` values remain before ``refill()``
  must load the next block. Reading past it is a :class:`GeneratorError`
  (eagerly at once; inside a symbolic loop, where no exception can be
  raised, the read is clamped and the error comes at the next eager use,
  ``capacity`` or ``refill``).

Every lanes object has a ``state`` (getter and setter, see :mod:`._state`):
the words of each lane, or for the host-buffered ones the read positions,
the device block, the host values not yet on the device and the bit
source's own state, so a restored object continues bit for bit.
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from . import _state
from ._jit import backend, to_float32
from .bitsource import as_seed_array
from .errors import GeneratorError, check_int

DEFAULT_DEVICE_ENTRIES = 1 << 24  # default block: at most this many buffered values in all


class Meta:
    """The constant part of a Lanes object (passed through by Dr.Jit)."""

    def __init__(self, name: str, width: int, params: dict, **extra):
        self.name = name
        self.width = width
        self.params = params  # the generator's parameters, defaults filled in
        self.__dict__.update(extra)


class Lanes:
    """Base class: ``width``, ``next_float64``, ``next_float32``,
    ``next_uint32``, ``next_points``, ``capacity``, ``refill``."""

    DRJIT_STRUCT = {"meta": object}
    LANE_BYTES = 8  # device bytes of one lane's state (for the memory estimate)

    def __init__(self):
        self.meta = None

    # ------------------------------------------------------------ construction
    @classmethod
    def create(cls, spec, seeds: np.ndarray, block: int | None, params: dict) -> Lanes:
        """Lanes for the validated ``seeds`` (in-register kinds: the words of
        the host bit source, so a lane starts where ``create`` starts)."""
        return cls._new(spec, len(seeds), params, **cls.from_source(spec.build(seeds, params)))

    @classmethod
    def _new(cls, spec, width: int, params: dict, **fields) -> Lanes:
        obj = cls()
        for k, v in fields.items():
            setattr(obj, k, v)
        obj.meta = Meta(spec.name, width, params)
        return obj

    @classmethod
    def from_source(cls, source) -> dict:
        """The Dr.Jit fields of lanes starting where ``source`` stands."""
        raise NotImplementedError

    @classmethod
    def nbytes(cls, spec, width: int, block: int | None) -> int:
        """An estimate of the bytes ``width`` lanes take while being made:
        the seeds, the host bit source and the device words."""
        return width * (8 + spec.source.STATE_BYTES + cls.LANE_BYTES)

    # ------------------------------------------------------------ state
    def _words(self) -> dict:
        """The Dr.Jit arrays that hold the lanes' position, by state key."""
        return {k: getattr(self, k) for k in self.DRJIT_STRUCT if k != "meta"}

    def _set_words(self, words: dict) -> None:
        for k, v in words.items():
            setattr(self, k, v)

    def _identity(self) -> dict:
        return {"generator": self.name, "params": self.meta.params, "width": self.width}

    @property
    def state(self) -> dict:
        """``generator``, ``params``, ``width``, ``reproducible`` and the words
        of every lane (numpy arrays)."""
        dr.eval(self)
        out = {**self._identity(), "reproducible": True}
        out.update({k: v.numpy().copy() for k, v in self._words().items()})
        return out

    @state.setter
    def state(self, state: dict) -> None:
        who = f"{self.name} lanes"
        _state.check_match(self._identity(), state, ("generator", "params", "width"), who)
        words = self._words()
        self._set_words({k: type(v)(_state.array(state, k, v.numpy(), who)) for k, v in words.items()})
        self._settle()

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


# ------------------------------------------------------------ host-buffered
class _Feed:
    """Host side of buffered lanes: the bit source, the host values not yet
    on the device, and the device block.

    Row ``r`` of the block holds host positions ``[base[r], base[r] + stride)``
    of stream ``r``; lane ``j`` reads row ``row[j]`` at its ``pos[j]``. Random
    generators have one row per lane; ``pi_powers`` one row shared by all.
    """

    def __init__(self, source, rows: int, lane_row: np.ndarray, block: int, raw: bool):
        self.source = source  # BitSource of width `rows`
        self.raw = raw  # the block holds uint32 outputs (else float64 values)
        self.block = block
        self.lane_row = lane_row  # (W,) row of each lane
        self.host = np.empty((rows, 0), dtype=np.uint32 if raw else np.float64)
        self.h0 = 0  # host position of column 0 of self.host
        self.base = np.zeros(rows, dtype=np.int64)
        self.stride = 0  # values per row on the device
        self.device = None  # flat UInt32 / Float64 array, rows * stride
        self.max_pos = 0  # largest lane pos, when known on the host (None: unknown)

    def load(self, pos: np.ndarray):
        """Move the block to the lanes' positions ``base[row] + pos`` and
        return the new per-lane pos."""
        p = self.base[self.lane_row] + pos  # host position of each lane
        rows = self.host.shape[0]
        base = np.full(rows, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(base, self.lane_row, p)
        offset = p - base[self.lane_row]
        # keep host columns from min(base) on, and draw up to max(p) + block
        lo = int(base.min())
        self.host = self.host[:, lo - self.h0 :]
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

    def state(self, max_pos: int) -> dict:
        """The host buffer, the device block and the source's state (nested)."""
        block = self.device.numpy().copy() if self.device is not None else np.zeros(0, self.host.dtype)
        return {
            "host": self.host.copy(),
            "h0": self.h0,
            "base": self.base.copy(),
            "stride": self.stride,
            "block": block,
            "max_pos": max_pos,
            **_state.nest("source", self.source.state),
        }

    def restored(self, state: dict, who: str) -> dict:
        """The attributes a ``state`` of :meth:`state` gives back (checked, not yet set)."""
        host = np.asarray(state.get("host", np.zeros(0)))
        if host.ndim != 2 or host.shape[0] != self.host.shape[0]:
            raise GeneratorError(
                f"{who}: state entry 'host' must have {self.host.shape[0]} rows, got shape {host.shape}"
            )
        stride = _state.integer(state, "stride", who)
        block = np.asarray(state.get("block", np.zeros(0)))
        if block.shape != (self.host.shape[0] * stride,):
            raise GeneratorError(
                f"{who}: state entry 'block' must hold rows x stride = "
                f"{self.host.shape[0] * stride} values, got shape {block.shape}"
            )
        m = backend()
        return {
            "host": host.astype(self.host.dtype),
            "h0": _state.integer(state, "h0", who),
            "base": _state.array(state, "base", self.base, who),
            "stride": stride,
            "device": (m.UInt32 if self.raw else m.Float64)(block.astype(self.host.dtype)),
            "max_pos": _state.integer(state, "max_pos", who),
        }


class BufferedLanes(Lanes):
    """Lanes reading blocks of host streams (``mt19937``, ``truerandom``;
    ``pi_powers``, deterministic: one row that every lane reads)."""

    DRJIT_STRUCT = {"pos": object, "meta": object}  # pos: UInt32 read position of each lane in its row
    LANE_BYTES = 4

    @classmethod
    def create(cls, spec, seeds: np.ndarray, block: int | None, params: dict) -> Lanes:
        width = len(seeds)
        block = check_int(default_block(width) if block is None else block, "block", 1)
        if spec.deterministic:  # one stream: one row, read by every lane at its own position
            source, rows, lane_row = spec.build(seeds[:1], params), 1, np.zeros(width, dtype=np.int64)
        else:
            source, rows, lane_row = spec.build(seeds, params), width, np.arange(width, dtype=np.int64)
        lanes = cls._new(spec, width, params, pos=dr.zeros(backend().UInt32, width))
        lanes.meta.feed = _Feed(source, rows, lane_row, block, source.has_raw)
        lanes.meta.row_start = None
        lanes.refill()
        return lanes

    @classmethod
    def nbytes(cls, spec, width: int, block: int | None) -> int:
        # the host buffer, its gathered copy and the device block, 8 bytes a value at most
        block = check_int(default_block(width) if block is None else block, "block", 1)
        rows = 1 if spec.deterministic else width
        return super().nbytes(spec, rows, block) + 8 * 3 * width * block

    def _read(self):
        feed = self.meta.feed
        if dr.flag(dr.JitFlag.SymbolicScope):
            feed.max_pos = None  # unknown until read back
        else:
            self._check(need=1)
            feed.max_pos += 1
        m = backend()
        last = max(feed.stride - 1, 0)
        index = self.meta.row_start + dr.minimum(self.pos, last)  # clamped: see the module docstring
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
            raise GeneratorError(
                f"lanes of {self.name!r} read past their block ({self._limit_text()}) inside a "
                f"symbolic loop: those values were wrong; call refill() before, or use a larger block"
            )
        if self._max_pos() + need > feed.stride:
            exhausted = " (no more values: the stream is exhausted)" if feed.source.available() == 0 else ""
            raise GeneratorError(f"lanes of {self.name!r} are empty ({self._limit_text()}): call refill(){exhausted}")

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

    @property
    def state(self) -> dict:
        out = super().state
        out["reproducible"] = self.meta.feed.source.reproducible
        out.update(self.meta.feed.state(self._max_pos()))
        return out

    @state.setter
    def state(self, state: dict) -> None:
        who, feed = f"{self.name} lanes", self.meta.feed
        _state.check_match(self._identity(), state, ("generator", "params", "width"), who)
        restored = feed.restored(state, who)  # checked before anything changes
        Lanes.state.fset(self, state)
        feed.source.state = _state.unnest("source", state)
        feed.__dict__.update(restored)
        self.meta.row_start = backend().UInt32(feed.lane_row * feed.stride)


# ------------------------------------------------------------ construction
def default_block(width: int) -> int:
    """Values per lane a host-buffered generator loads at a time by default."""
    return max(64, min(4096, DEFAULT_DEVICE_ENTRIES // width))


def check_seeds(seeds, bits: int) -> np.ndarray:
    """The lanes' seeds, validated, as a uint64 array."""
    try:
        seeds = np.asarray(seeds).reshape(-1) if isinstance(seeds, np.ndarray) else list(seeds)
    except TypeError:
        raise GeneratorError(f"seeds must be a sequence of integers, got {type(seeds).__name__}") from None
    if len(seeds) == 0:
        raise GeneratorError("seeds must hold at least one seed (one per lane)")
    return as_seed_array(seeds, bits)
