r"""
.. _sampler-generators:

Generator samplers (one per generator: :monosp:`rand`, :monosp:`pcg32`, ...)
----------------------------------------------------------------------------

Every generator of :func:`si_mitsuba.generators.names` as a Mitsuba sampler of
the same name, so Mitsuba's own integrators (``path``, ``volpath``, ``prb``,
...) and the ``stochastic_iteration`` integrator can draw from the sequences
the study compares.

.. pluginparameters::

 * - seed
   - |int|
   - Seed offset, in [0, 2^32) (Default: 0, as Mitsuba's ``independent``).
     Seeded generators: the stream of lane ``j`` is seeded
     ``seed + s*W + j``. Deterministic ones: the point index starts at
     ``seed`` (see below).

 * - sample_count
   - |int|
   - Number of samples per pixel, at least 1 (Default: 4)

 * - block
   - |int|
   - ``mt19937``, ``truerandom``, ``pi_powers`` only: values each lane can
     draw in one pass of a render (Default: 256; ``pi_powers``: 64)

 * - m
   - |int|
   - ``hammersley`` only: the size of the point set (Default: :data:`si_mitsuba.generators.HAMMERSLEY_M`)

 * - path
   - |string|
   - ``truerandom`` only: a file of true random bytes (found like Mitsuba's
     other file names); without it the bytes
     come from ``os.urandom`` and a render is not reproducible. Lane
     seeded ``q`` reads the file's values ``[q*block, (q+1)*block)`` (4
     bytes each), so the file must hold ``(seed + (s+1)*W) * block * 4``
     bytes; a shorter file is an error, never a wrap-around. (Default: none)

**What a lane draws.** Mitsuba seeds a sampler with ``seed(s, W)`` before a
render (``s``: the render's seed, ``W``: the wavefront size, pixels times
samples per pixel in one pass); every lane of the wavefront is one sample.

* Seeded generators (``rand``, ``drand48``, ``mt19937``, ``mother``,
  ``truerandom``, ``pcg32``): lane ``j`` draws the stream seeded ``seed + s*W
  + j``, the one :func:`si_mitsuba.generators.create` gives for that seed, so
  successive renders (``s = 0, 1, ...``) never reuse a stream. ``next_1d``
  takes the lane's next value, ``next_2d`` its next two (consecutive values of
  the stream: the paper's point is that a consumer of k-tuples sees the
  generator's consecutive tuples). ``advance()`` leaves the streams where they
  are: they continue. A seed past the generator's range (``2^32``;
  ``pcg32``: ``2^64``) is an error. With ``seed = 0`` and ``s = 0``,
  ``pcg32`` is exactly Mitsuba's ``independent`` seeded 0 (bitwise the same
  images, multi-pass renders included). For the LCGs (``rand``,
  ``drand48``) neighbouring seeds are offsets on one cycle, so neighbouring
  lanes (the samples of one pixel, and neighbouring pixels) are correlated:
  faithful to how a C program seeds them, not a bug.
* ``halton`` and ``hammersley``: lane ``j`` is the point of number
  ``p = seed + (s + k)*W + j``, ``k`` the number of ``advance()`` calls since
  seeding (Halton index ``p + 1``, as Halton points start at 1; Hammersley
  point ``p mod m``), so a 1-lane wavefront takes point ``k`` at step ``k``.
  ``next_1d`` / ``next_2d`` walk that point's coordinates: Halton bases 2, 3,
  5, 7, ...; Hammersley ``(p/m, phi_2, phi_3, ...)``. They offer 64 (Halton)
  and 65 (Hammersley) coordinates: Mitsuba's ``path`` uses 2 + 6 per bounce,
  so ``max_depth`` up to 10 fits; a lane asking for more is an error.
* ``pi_powers``: the one stream of fractional parts of ``pi^n``, cut into
  blocks: the lane of point number ``p`` (as for Halton) reads the values
  ``p*block .. p*block + block - 1`` (``n = p*block + 1, ...``) in order. The
  stream is exact only up to :data:`si_mitsuba.generators.PI_POWERS_MAX`
  values, so ``(seed + (s+k+1)*W) * block`` must stay below it:
  a small image (8 x 8 pixels at 4 samples per pixel with ``block`` 64 need
  16384 values). The values are computed exactly on first use (the cost
  grows faster than quadratically in the length) and cached on disk by the
  generators. A
  one-lane consumer that calls ``advance()`` every step (as the
  ``stochastic_iteration`` integrator does) should set ``block`` to the values
  a step draws: with ``block`` 1, step ``k`` takes value ``k + 1`` of the
  stream, so the steps read the stream itself.

Values are float32: the float64 value of the stream rounded to nearest,
never rounded up to 1 from below (:func:`si_mitsuba.generators.to_float32`);
``rand`` (``rand()/32767``) can give exactly 0 and 1, as in the paper.
``pcg32`` gives Dr.Jit's ``next_float32`` (23 random bits). A draw masked off
(``active`` false) leaves that lane's stream or coordinate where it was, as
Mitsuba's ``independent`` does.

**Limits and errors.** The state per lane is small: a few words for the
in-register generators, a point index and a coordinate counter for the
deterministic ones. ``mt19937`` (624 words of state), ``truerandom`` and
``pi_powers`` read a block of values per lane, made on the host before the
render: ``W * block * 4`` bytes. A lane that draws more than ``block`` values
in one pass (or more coordinates than a point has) cannot be stopped inside
the compiled loop: past it the lane gets filler values (Mitsuba's
``sample_tea_float32`` of its lane and draw count), only so that the loop
stays finite, as a repeated value could keep a path alive for ever. The
error, a :class:`SamplerError` naming the sampler, the limit and the
parameter to raise, comes at the sampler's next ``seed`` or ``advance()``
(``mi.render`` reseeds the sensor's sampler after every render, so
``mi.render`` itself fails: a RuntimeError of Dr.Jit's custom-operation
wrapper whose cause is the SamplerError), or at once when the draw is eager
(eager masked draws from a block count for every lane).
:meth:`GeneratorSampler.check` raises it on demand. The guard costs one
masked atomic per draw, no second evaluation of the render. Between passes of
a multi-pass render (``samples_per_pass``), ``advance()`` refills the blocks
where the streams stand, once more than half of a block is used or less than
twice the last pass's use is left. Bad parameters (a negative seed, a string
where an integer belongs, an unknown parameter, ``sample_count < 1``,
``block < 1``, a missing or too short ``truerandom`` file) are errors when the
sampler is made or seeded.

**State.** ``sampler.state`` is the sampler's position as a dict, in the
manner of numpy's bit generators: ``generator``, ``params`` (``seed``,
``sample_count`` and the generator's own: ``block``, ``m``, ``path``),
``seeded``, ``reproducible`` and, once seeded, ``render_seed``,
``wavefront_size``, ``advances`` and the lanes' position (``lanes.*``: the
words of each lane, or the read positions, blocks and host buffers and the
bit source's state; ``point``, ``dim``: the point numbers and coordinate
counters; ``guard``: the limit and what went past it). Values are JSON-able,
or numpy arrays at the top level. ``sampler.state = s`` on a sampler of the
same generator and parameters restores that position exactly: the next
values are those the sampler that gave ``s`` would have given, bit for bit.
A state of another generator or other parameters is refused (a
GeneratorError naming what differs). ``truerandom`` from ``os.urandom``
restores its position (the values of the block already drawn) but not its
later values: its state says ``reproducible: False``.

``clone()`` copies the sampler with its state (the copy continues the same
streams, independently of the original: the ``mi.ad`` integrators render
with a clone); ``fork()`` makes an unseeded sampler of the same parameters.

What it leaves out: scalar variants (the samplers are vectorised over the
wavefront); the ``stratified``-style sample splitting of Mitsuba's
low-discrepancy samplers (the study wants the raw sequences).

.. tabs::

    .. code-tab:: xml

        <sensor type="perspective">
            <sampler type="mother">
                <integer name="seed" value="3"/>
                <integer name="sample_count" value="4"/>
            </sampler>
        </sensor>

    .. code-tab:: python

        'sampler': {'type': 'mt19937', 'seed': 3, 'sample_count': 4, 'block': 512}
"""

from __future__ import annotations

import copy
import os

import drjit as dr
import mitsuba as mi
import numpy as np

from si_mitsuba import generators as G
from si_mitsuba.generators import _state
from si_mitsuba.generators.errors import check_int
from si_mitsuba.generators.radical_inverse import MAX_INDEX

_KEEP_WAVEFRONT = 2**32 - 1  # Mitsuba's "wavefront size not given": seed() keeps the last one
_BLOCK = 256  # mt19937, truerandom: default values per lane and pass (path uses
# 2 + 6 per bounce; a fixed default keeps a file's layout image-independent)
_PI_POWERS_BLOCK = 64  # pi_powers: default values per point
_PI_CHUNK = 4096  # pi_powers values are fetched in whole chunks of this many


class SamplerError(G.GeneratorError):
    """A bad parameter or a limit of a generator sampler (a ValueError)."""


# ------------------------------------------------------------ helpers
def _host_int(value, what: str) -> int:
    """A Python int from an int or a width-1 Dr.Jit integer array."""
    if dr.is_array_v(value):
        if dr.width(value) != 1:
            raise SamplerError(f"{what} must be one value, got an array of width {dr.width(value)}")
        value = value[0]
    return check_int(value, what, 0)


def _all_active(active) -> bool:
    """True when the mask is a plain or literal ``True`` (no select needed)."""
    if isinstance(active, bool):
        return active
    return dr.is_array_v(active) and active.state == dr.VarState.Literal and dr.width(active) == 1 and bool(active[0])


def _integer(props, key: str, default, lo: int, who: str):
    """Integer parameter ``key`` of ``props`` (``default`` if absent), at least ``lo``."""
    if key not in props:
        return default
    try:
        return check_int(props.get(key), key, lo)
    except G.GeneratorError as e:
        raise SamplerError(f"{who} sampler: parameter {e}") from None


class _Guard:
    """The per-lane limit of a sampler (values of a block, coordinates of a
    point) and what went past it.

    A plain object, so Dr.Jit's loop traversal leaves it alone: ``over`` is a
    one-word device buffer that draws inside a compiled loop write to (a side
    effect, executed with the render's own kernel, so reading it later costs
    no second evaluation of the loop).
    """

    def __init__(self, limit: int, over=None, bound=0):
        self.limit = limit
        self.over = dr.zeros(mi.UInt32, 1) if over is None else mi.UInt32(over)
        dr.make_opaque(self.over)  # largest per-lane count past the limit (0: none)
        self.bound = bound  # upper bound of every lane's count from eager draws;
        # None once a draw was traced inside a loop

    def copy(self) -> _Guard:
        return _Guard(self.limit, self.over, self.bound)

    @property
    def state(self) -> dict:
        return {"limit": self.limit, "over": int(self.over[0]), "bound": self.bound}

    @staticmethod
    def restored(state: dict, who: str) -> _Guard:
        bound = state.get("bound")
        return _Guard(
            _state.integer(state, "limit", who),
            [_state.integer(state, "over", who)],
            None if bound is None else _state.integer(state, "bound", who),
        )


class _Family:
    """Deferred limit checks shared by a sampler and its clones and forks.

    A draw inside a compiled loop cannot raise. A sampler with a limit notes
    itself here when it draws, and the next ``seed`` of any member checks them
    all: ``mi.render`` reseeds the sensor's sampler after every render, while
    the ``mi.ad`` integrators render with a clone of it.
    """

    def __init__(self):
        self.pending = []  # samplers that drew under a limit since their last check

    def note(self, sampler) -> None:
        if not any(s is sampler for s in self.pending):
            self.pending.append(sampler)

    def check(self) -> None:
        pending, self.pending = self.pending, []
        for s in pending:
            s._check_limits()


# ------------------------------------------------------------ the shared sampler
class GeneratorSampler(mi.Sampler):
    """What every generator sampler shares: parameters, Mitsuba's seeding
    protocol, masking, the limit guard, ``clone`` and ``fork``.

    A subclass implements ``_start(first, W)`` (state for the lanes whose
    streams or points are numbered ``first .. first+W-1``), ``_values(n,
    uniform)`` (the next ``n`` values of every lane as mi.Float, advancing the
    state; ``uniform``: no mask, every lane draws),
    ``_state()`` / ``_set_state()`` (the Dr.Jit state, one PyTree: what a
    masked draw keeps), ``_params()`` / ``_position()`` / ``_restore()`` (the
    public :attr:`state`), and, where a lane can run out, ``_count()``
    (per-lane draws against ``self._guard``) and ``_over_text(count)``.
    """

    generator = "?"  # the generator's name (set on each named class, else given to the constructor)

    def __init__(self, props: mi.Properties, generator: str | None = None):
        super().__init__(props)  # seed and sample_count: uint32, checked by Mitsuba
        if generator is not None:
            self.generator = generator
        self._props = mi.Properties(props)  # for clone() and fork()
        self.base_seed = props.get("seed", 0)
        if self.sample_count() < 1:
            raise SamplerError(f"{self.generator} sampler: sample_count must be at least 1, got {self.sample_count()}")
        self._read_params(props)
        self._family = _Family()
        self._guard = None  # _Guard where a lane can run out, else None
        self._in_base = False  # inside _base(): an override re-entered from Mitsuba's base class
        self._render_seed = None  # s of the last seed(s, W); None: not seeded
        self._advances = 0  # k: advance() calls since seeding

    def _read_params(self, props) -> None:
        """The generator's own parameters (none by default)."""

    def _params(self) -> dict:
        """The generator's own parameters, for :attr:`state` (none by default)."""
        return {}

    # ------------------------------------------------------------ state
    def _identity(self) -> dict:
        return {
            "generator": self.generator,
            "params": {"seed": self.base_seed, "sample_count": self.sample_count(), **self._params()},
        }

    @property
    def state(self) -> dict:
        """The sampler's position (see the module docstring, **State**)."""
        out = {**self._identity(), "seeded": self._render_seed is not None, "reproducible": True}
        if self._render_seed is not None:
            out.update(
                render_seed=self._render_seed,
                wavefront_size=self.wavefront_size(),
                advances=self._advances,
                **self._position(),
            )
        return out

    @state.setter
    def state(self, state: dict) -> None:
        who = f"{self.generator} sampler"
        _state.check_match(self._identity(), state, ("generator", "params"), who)
        if not state.get("seeded", False):
            self._render_seed = None
            return
        s = _state.integer(state, "render_seed", who)
        W = _state.integer(state, "wavefront_size", who, 1)
        k = _state.integer(state, "advances", who)
        self._base("seed", 0, W)  # the wavefront size only
        self._render_seed, self._advances = s, k
        try:
            self._restore(state, self.base_seed + s * W, W)
        except Exception:
            self._render_seed = None  # no half-restored state to draw from
            raise
        dr.make_opaque(self._state())

    def _position(self) -> dict:
        """The family's part of :attr:`state`."""
        raise NotImplementedError

    def _restore(self, state: dict, first: int, W: int) -> None:
        """Set the position of :meth:`_position` for the lanes ``first .. first+W-1``."""
        raise NotImplementedError

    # ------------------------------------------------------------ Mitsuba protocol
    def _base(self, method: str, *args) -> None:
        """Mitsuba's base-class ``method``. Called from the override, it
        re-enters the override once (through the C++ trampoline): that inner
        call must do the base class's part only."""
        self._in_base = True
        try:
            getattr(super(), method)(*args)
        finally:
            self._in_base = False

    def seed(self, seed, wavefront_size: int = _KEEP_WAVEFRONT) -> None:
        if self._in_base:
            return super().seed(seed, wavefront_size)
        self._family.check()  # errors of earlier draws come first
        self._base("seed", seed, wavefront_size)
        s, W = _host_int(seed, "seed (the render seed s)"), self.wavefront_size()
        self._render_seed, self._advances = s, 0
        try:
            self._start(self.base_seed + s * W, W)
        except Exception:
            self._render_seed = None  # no half-seeded state to draw from
            raise
        # in memory, not literals: a literal state (one lane) would be folded
        # into each kernel, and every draw would compile a kernel of its own
        dr.make_opaque(self._state())

    def advance(self) -> None:
        if self._in_base:
            return super().advance()
        self._base("advance")
        if self._render_seed is not None:
            self._family.check()  # a new pass starts from a sound state
            self._advances += 1
            self._advanced()

    def _advanced(self) -> None:
        """Seeded streams continue across advance(): nothing by default."""

    def schedule_state(self) -> None:
        if self._in_base:
            return super().schedule_state()
        self._base("schedule_state")
        if self._render_seed is not None:
            dr.schedule(self._state())

    def next_1d(self, active=True):
        return self._draw(1, active)[0]

    def next_2d(self, active=True):
        u, v = self._draw(2, active)
        return mi.Point2f(u, v)

    def check(self) -> None:
        """Raise now a limit error pending on this sampler, its clones or forks
        (reading it back evaluates a pending render)."""
        self._family.check()

    # ------------------------------------------------------------ drawing
    def _draw(self, n: int, active) -> list:
        if self._render_seed is None:
            raise SamplerError(f"{self.generator} sampler: not seeded; call seed(seed, wavefront_size) first")
        guard = self._guard
        if guard is not None:
            count = self._count()  # per-lane draws before this one
            self._before_draw(guard, count, n, active)
        uniform = _all_active(active)
        if uniform:
            values = self._values(n, uniform)
        else:
            before = dr.copy(self._state())
            values = self._values(n, uniform)
            self._set_state(dr.select(active, self._state(), before))
        if guard is not None:
            values = self._guarded(guard, count, n, active, values)
        if not dr.flag(dr.JitFlag.SymbolicScope):
            # evaluate the new state with the next kernel, so that repeated eager
            # draws reuse one compiled kernel instead of growing the lazy graph
            dr.schedule(self._state())
        return values

    def _before_draw(self, guard: _Guard, count, n: int, active) -> None:
        """Eager draws raise before a lane goes past the limit; traced ones defer."""
        self._family.note(self)
        if dr.flag(dr.JitFlag.SymbolicScope):
            guard.bound = None
            return
        if guard.bound is not None:
            guard.bound += n
            if guard.bound <= guard.limit:
                return  # no lane can be past it: no read-back
        self._check_limits()
        most = int(dr.max(dr.select(active, count + n, 0))[0])
        if most > guard.limit:
            raise SamplerError(self._over_text(most))

    def _guarded(self, guard: _Guard, count, n: int, active, values) -> list:
        """Past the limit a lane gets a hashed filler value, only so that the
        integrator's loop stays finite (a repeated value could keep a path
        alive for ever); the guard records it, and the error follows."""
        ids = self._lane_ids()
        out = [
            dr.select(count + i < guard.limit, v, mi.sample_tea_float32(ids, count + i)) for i, v in enumerate(values)
        ]
        past = mi.Bool(active) & (count + n > guard.limit)
        dr.scatter_reduce(dr.ReduceOp.Max, guard.over, count + n, 0, past)
        return out

    def _check_limits(self) -> None:
        if self._guard is not None:
            most = int(self._guard.over[0])
            if most > 0:
                raise SamplerError(self._over_text(most) + " (the render's values past the limit were wrong)")

    def _lane_ids(self):
        return dr.arange(mi.UInt32, self.wavefront_size())

    # ------------------------------------------------------------ copies
    def _sibling(self) -> GeneratorSampler:
        """An unseeded sampler of the same class and parameters, in the same family."""
        other = type(self)(mi.Properties(self._props), self.generator)
        other.set_sample_count(self.sample_count())
        other._family = self._family
        return other

    def fork(self) -> GeneratorSampler:
        return self._sibling()

    def clone(self) -> GeneratorSampler:
        other = self._sibling()
        if self._render_seed is not None:
            other._base("seed", 0, self.wavefront_size())  # the wavefront size only
            other._render_seed, other._advances = self._render_seed, self._advances
            other._guard = None if self._guard is None else self._guard.copy()
            other._copy_from(self)
        return other

    def _copy_from(self, other) -> None:
        self._set_state(dr.copy(other._state()))

    def to_string(self) -> str:
        seeded = f"s={self._render_seed}, W={self.wavefront_size()}" if self._render_seed is not None else "not seeded"
        return (
            f"{type(self).__name__}[generator={self.generator!r}, seed={self.base_seed}, "
            f"sample_count={self.sample_count()}, {seeded}]"
        )


# ------------------------------------------------------------ sampler families
class StreamSampler(GeneratorSampler):
    """Seeded generators: lane ``j`` draws the stream seeded ``seed + s*W + j``
    (:func:`si_mitsuba.generators.lanes`)."""

    def _lane_params(self) -> dict:
        return {}

    def _start(self, first: int, W: int) -> None:
        try:
            if first + W > 2**64:
                raise G.GeneratorError(f"seed must be below 2**64, got {first + W - 1}")
            seeds = np.arange(W, dtype=np.uint64) + np.uint64(first)
            self._lanes = G.lanes(self.generator, seeds, **self._lane_params())
        except G.GeneratorError as e:
            raise SamplerError(
                f"{self.generator} sampler: lane seeds seed + s*W + j = {first} .. {first + W - 1} "
                f"(seed={self.base_seed}, s={self._render_seed}, W={W}): {e}"
            ) from e

    def _values(self, n: int, uniform: bool) -> list:
        return [self._lanes.next_float32() for _ in range(n)]

    def _state(self):
        return self._lanes

    def _set_state(self, state) -> None:
        self._lanes = state

    def _position(self) -> dict:
        lanes = self._lanes.state
        return {"reproducible": lanes["reproducible"], **_state.nest("lanes", lanes)}

    def _restore(self, state: dict, first: int, W: int) -> None:
        self._start(first, W)
        self._lanes.state = _state.unnest("lanes", state)


class BufferedStreamSampler(StreamSampler):
    """``mt19937`` and ``truerandom``: each lane reads a block of its stream,
    made on the host (``block`` values per lane and pass)."""

    def _read_params(self, props) -> None:
        self.block = _integer(props, "block", _BLOCK, 1, self.generator)

    def _lane_params(self) -> dict:
        return {"block": self.block}

    def _params(self) -> dict:
        return {"block": self.block}

    def _position(self) -> dict:
        return {
            **super()._position(),
            "drawn": self._drawn.numpy().copy(),
            "used_before": self._used_before,
            "guard": self._guard.state,
        }

    def _restore(self, state: dict, first: int, W: int) -> None:
        who = f"{self.generator} sampler"
        super()._restore(state, first, W)
        self._drawn = mi.UInt32(np.asarray(state["drawn"], dtype=np.uint32))
        self._used_before = _state.integer(state, "used_before", who)
        self._guard = _Guard.restored(state["guard"], who)

    def _start(self, first: int, W: int) -> None:
        super()._start(first, W)
        self._fresh_block()

    def _fresh_block(self) -> None:
        self._drawn = dr.opaque(mi.UInt32, 0, self._lanes.width)  # values drawn from this block
        self._guard = _Guard(self._lanes.capacity)  # known on the host here
        self._used_before = 0  # most values a lane had drawn at the last advance()

    def _values(self, n: int, uniform: bool) -> list:
        self._drawn = self._drawn + n
        try:
            return super()._values(n, uniform)
        except G.GeneratorError as e:
            # the lanes count eager draws on the host, masked-off lanes included
            raise SamplerError(
                f"{self.generator} sampler: the lanes' block of {self._guard.limit} values is "
                f"used up by eager draws (masked ones count for every lane); raise the "
                f"sampler's block parameter ({e})"
            ) from e

    def _count(self):
        return self._drawn

    def _state(self):
        return (self._lanes, self._drawn)

    def _set_state(self, state) -> None:
        self._lanes, self._drawn = state

    def _over_text(self, most: int) -> str:
        return (
            f"{self.generator} sampler: a lane drew {most} values in one pass, more than its block of "
            f"{self._guard.limit} (W={self._lanes.width} lanes); raise the sampler's block parameter, e.g. "
            f'<integer name="block" value="{max(2 * self._guard.limit, most)}"/> (memory: W x block x 4 '
            f"bytes), or render fewer bounces or fewer samples per pass"
        )

    def _copy_from(self, other) -> None:
        # the host side of the lanes (the bit source, the block) must not be
        # shared: a refill of one would move the other's block
        self._lanes = copy.deepcopy(other._lanes)
        self._drawn = mi.UInt32(other._drawn)
        self._used_before = other._used_before

    def _advanced(self) -> None:
        # Between passes (or steps): a fresh block, starting where each lane's
        # stream stands, once more than half of this one is used or less than
        # twice the last pass's use is left. Refilling costs a host generation
        # of W x block values, too much for a one-lane consumer at every step.
        guard = self._guard
        used = guard.bound if guard.bound is not None else int(dr.max(self._drawn)[0])
        last, self._used_before = used - self._used_before, used
        if used <= guard.limit // 2 and guard.limit - used >= 2 * last:
            return
        try:
            self._lanes.refill()
        except G.GeneratorError as e:
            raise SamplerError(f"{self.generator} sampler, advance(): {e}") from e
        self._fresh_block()


class FileStreamSampler(BufferedStreamSampler):
    """Blocks of a file of bytes ``path``, or of ``os.urandom`` (lane seeded
    ``q`` reads the file's values ``[q*block, (q+1)*block)``)."""

    def _read_params(self, props) -> None:
        super()._read_params(props)
        self.path = None
        if "path" in props:
            path = props.get("path")
            if not isinstance(path, str):
                raise SamplerError(
                    f"{self.generator} sampler: parameter path must be a string (a file name), got {path!r}"
                )
            self.path = str(mi.file_resolver().resolve(path))
            if not os.path.isfile(self.path):
                raise SamplerError(f"{self.generator} sampler: parameter path: no such file {path!r}")

    def _params(self) -> dict:
        return {**super()._params(), "path": self.path}

    def _lane_params(self) -> dict:
        params = super()._lane_params()
        if self.path is not None:
            params.update(path=self.path, segment=self.block)
        return params

    def _start(self, first: int, W: int) -> None:
        super()._start(first, W)
        if self._guard.limit < self.block:  # the lanes got what the file has: too little
            held = os.path.getsize(self.path) // 4
            raise SamplerError(
                f"{self.generator} sampler: parameter path: {self.path!r} is too short: lanes seeded {first} .. "
                f"{first + W - 1} (seed={self.base_seed} + s={self._render_seed} x W={W} + j) read its values "
                f"[seed x block, (seed+1) x block) with block={self.block}, up to value {(first + W) * self.block}, "
                f"but the file holds {held} values (4 bytes each); it is never read twice"
            )


class PointSampler(GeneratorSampler):
    """Deterministic sequences: lane ``j`` is point ``p = seed + (s+k)*W + j``,
    and ``next_1d`` / ``next_2d`` walk its coordinates, those of the
    generator's lanes class (``value``, ``DIMENSIONS``, ``FIRST_INDEX``)."""

    dimensions = 0  # coordinates a point offers
    coordinate = "coordinate"

    def _read_params(self, props) -> None:
        spec = G.spec(self.generator)
        self.params = {k: _integer(props, k, v, 1, self.generator) for k, v in spec.params.items()}
        try:
            G.create(self.generator, **self.params)  # checked as for a host stream
        except G.GeneratorError as e:
            raise SamplerError(f"{self.generator} sampler: parameter {e}") from None
        self._points = spec.lanes
        self.dimensions = spec.lanes.DIMENSIONS
        self._targets = _by_dimension(self._coordinate_at, self.dimensions)

    def _params(self) -> dict:
        return dict(self.params)

    def _start(self, first: int, W: int) -> None:
        self._first, self._width = first, W
        self._place()

    def _advanced(self) -> None:
        self._place()

    def _place(self) -> None:
        """The lanes' point numbers after ``k`` advances; coordinates restart."""
        first = self._first + self._advances * self._width
        self._reserve(first + self._width - 1)
        self._point = dr.opaque(mi.UInt32, first) + dr.arange(mi.UInt32, self._width)
        self._dim = dr.opaque(mi.UInt32, 0)
        self._host_dim = 0  # the lanes' common coordinate while known on the host
        self._guard = _Guard(self.dimensions)

    def _reserve(self, last: int) -> None:
        """Raise if point number ``last`` is past the sequence's uint32 indices."""
        if last + 1 > MAX_INDEX:
            raise SamplerError(
                f"{self.generator} sampler: point number {last} = seed + (s + k)*W + j (seed={self.base_seed}, "
                f"s={self._render_seed}, k={self._advances}, W={self._width}) is past the uint32 indices "
                f"of the sequence; use a smaller seed or render seed"
            )

    def _values(self, n: int, uniform: bool) -> list:
        dim = self._dim
        if dr.flag(dr.JitFlag.SymbolicScope) or not uniform:
            self._host_dim = None  # from here on the lanes' coordinates may differ
        if self._host_dim is None:
            values = [self._coordinate(self._point, dim + i) for i in range(n)]
        else:  # every lane at the same coordinate, known here
            values = [self._coordinate_at(self._point, self._host_dim + i) for i in range(n)]
            self._host_dim += n
        self._dim = dim + n
        return values

    def _coordinate(self, point, dim):
        """Coordinate ``dim`` (a per-lane UInt32) of the lanes' points."""
        return dr.switch(dr.minimum(dim, self.dimensions - 1), self._targets, point)

    def _coordinate_at(self, point, dim: int):
        """Coordinate ``dim`` (a Python int, below ``dimensions``) of the lanes' points."""
        first = self._points.FIRST_INDEX  # Halton: point p is index p + 1
        return G.to_float32(self._points.value(point + first if first else point, dim, self.params))

    def _count(self):
        return self._dim

    def _lane_ids(self):
        return self._point

    def _state(self):
        return self._dim

    def _set_state(self, state) -> None:
        self._dim = state

    def _position(self) -> dict:
        return {
            "point": self._point.numpy().copy(),
            "dim": self._dim.numpy().copy(),
            "host_dim": self._host_dim,
            "guard": self._guard.state,
        }

    def _restore(self, state: dict, first: int, W: int) -> None:
        who = f"{self.generator} sampler"
        self._start(first, W)  # the points of k advances, checked against the sequence
        point = _state.array(state, "point", self._point.numpy(), who)
        if not np.array_equal(point, self._point.numpy()):
            raise G.GeneratorError(
                f"{who}: state entry 'point' does not match render_seed, wavefront_size and advances"
            )
        self._dim = mi.UInt32(np.asarray(state["dim"], dtype=np.uint32).reshape(-1))
        host_dim = state.get("host_dim")
        self._host_dim = None if host_dim is None else _state.integer(state, "host_dim", who)
        self._guard = _Guard.restored(state["guard"], who)

    def _copy_from(self, other) -> None:
        self._first, self._width = other._first, other._width
        self._point = mi.UInt32(other._point)
        self._dim = mi.UInt32(other._dim)
        self._host_dim = other._host_dim

    def _over_text(self, most: int) -> str:
        return (
            f"{self.generator} sampler: a lane used {most} {self.coordinate}s of its point, but a point "
            f"offers {self.dimensions}; Mitsuba's path uses 2 + 6 per bounce: set the integrator's "
            f"max_depth to at most {max((self.dimensions - 2) // 6, 1)}"
        )


def _by_dimension(coordinate, dims: int):
    """``dr.switch`` targets, target ``d`` computing coordinate ``d``: the
    generators take the dimension as a Python int (it shapes the kernel),
    while inside a loop a lane's dimension is known only per lane."""
    return [lambda point, d=d: coordinate(point, d) for d in range(dims)]


class BlockSampler(PointSampler):
    """``pi_powers``: point number ``p`` reads values ``p*block ..`` of the one stream."""

    coordinate = "value"

    def _read_params(self, props) -> None:
        self.dimensions = _integer(props, "block", _PI_POWERS_BLOCK, 1, self.generator)
        self._table = _PiTable()

    def _params(self) -> dict:
        return {"block": self.dimensions}

    def _reserve(self, last: int) -> None:
        need = (last + 1) * self.dimensions
        if need > G.PI_POWERS_MAX:
            raise SamplerError(
                f"pi_powers sampler: points up to number {last} = seed + (s + k)*W + j (seed={self.base_seed}, "
                f"s={self._render_seed}, k={self._advances}, W={self._width}) with block={self.dimensions} need "
                f"{need} values of the stream, but it is exact only up to PI_POWERS_MAX = {G.PI_POWERS_MAX}; "
                f"use a smaller image, fewer samples per pixel, a smaller block or a smaller seed"
            )
        self._table.extend(need)

    def _coordinate(self, point, dim):
        index = point * self.dimensions + dr.minimum(dim, self.dimensions - 1)
        return dr.gather(mi.Float, self._table.values, index)

    def _coordinate_at(self, point, dim: int):
        return self._coordinate(point, dr.opaque(mi.UInt32, dim))

    def _over_text(self, most: int) -> str:
        return (
            f"pi_powers sampler: a lane drew {most} values, more than its block of {self.dimensions}; "
            f'raise the sampler\'s block parameter (<integer name="block" value="{most}"/>; the stream '
            f"then needs W x block values per render) or render fewer bounces"
        )

    def _sibling(self):
        other = super()._sibling()
        other._table = self._table  # one stream: share the values fetched so far
        return other


class _PiTable:
    """The first values of the pi_powers stream as float32 on the device (a
    plain object, so Dr.Jit's loop traversal leaves the table alone)."""

    def __init__(self):
        self.values = mi.Float()
        self.length = 0

    def extend(self, need: int) -> None:
        if need > self.length:
            # whole chunks, so the disk cache of the stream keeps few lengths (no
            # geometric growth: each length is computed afresh, at a cost that
            # grows faster than linearly)
            length = min(G.PI_POWERS_MAX, -(-need // _PI_CHUNK) * _PI_CHUNK)
            self.values = G.to_float32(dr.float64_array_t(mi.Float)(G.pi_powers(length)))
            self.length = length


# ------------------------------------------------------------ the samplers by name
_FAMILIES = {
    "stream": StreamSampler,
    "buffered": BufferedStreamSampler,
    "file": FileStreamSampler,
    "points": PointSampler,
    "blocks": BlockSampler,
}


def _family(name: str) -> type[GeneratorSampler]:
    """The sampler family of generator ``name``, as its registry entry names it."""
    return _FAMILIES[G.spec(name).sampler]


class RandSampler(_family("rand")):
    generator = "rand"


class Drand48Sampler(_family("drand48")):
    generator = "drand48"


class MT19937Sampler(_family("mt19937")):
    generator = "mt19937"


class MotherSampler(_family("mother")):
    generator = "mother"


class TrueRandomSampler(_family("truerandom")):
    generator = "truerandom"


class HaltonSampler(_family("halton")):
    generator = "halton"


class HammersleySampler(_family("hammersley")):
    generator = "hammersley"


class PiPowersSampler(_family("pi_powers")):
    generator = "pi_powers"


class PCG32Sampler(_family("pcg32")):
    generator = "pcg32"


def _sampler_class(name: str) -> type[GeneratorSampler]:
    """The named class of generator ``name`` above, else its family class
    (a generator added by its module and registry line alone)."""
    todo, found = [GeneratorSampler], []
    while todo:
        cls = todo.pop()
        todo += cls.__subclasses__()
        if cls.__dict__.get("generator") == name:
            found.append(cls)
    return found[0] if found else _family(name)


#: The sampler class of each generator name
SAMPLERS = {name: _sampler_class(name) for name in G.names()}

for _name, _cls in SAMPLERS.items():
    mi.register_sampler(_name, lambda props, _cls=_cls, _name=_name: _cls(props, _name))
