"""Stochastic iteration on the patches and the mean of its iterates.

``L_0 = Le`` (or another ``start``, e.g. the ambient start of
:mod:`~si_mitsuba.transport.iteration.start`), ``L_m = Le + T*_m L_{m-1}``; the
estimate after ``M`` steps is the mean of ``L_{k+1} .. L_M`` (``k =
burn_in``, default 0: every iterate, as in the paper; ``burn_in = "auto"``:
``k`` is 0 until the rule of :mod:`~si_mitsuba.transport.iteration.burn_in` restarts
the mean, at most once). The fixed point does not depend on the start. The sum runs in float64 on the Dr.Jit side
(``mi.Array3f64``), so long runs do not stagnate; the iterate itself is
float32. Every array that persists between steps is evaluated each step, so
the lazy graph never grows.

With ``direct`` (the area emission ``Le_area``, for the ``smooth`` display)
each step also applies its own random operator to ``direct`` along the same
lines (the operator's ``apply_pair``): ``D_m = T*_m Le_area``, the direct
light each patch reflects from the area emitters (and the environment), and
keeps the float64 sum of the kept ``D_m`` under the same rules as the mean's
(burn-in, the auto rule's restart, reset, state). ``T*_m`` is linear, so
``mean(L) - Le - mean(D)`` is the indirect part of the mean, and its noise
holds none of the direct part's (the same lines carried both). Without
``direct`` nothing of this runs.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int
from ...errors import ParameterError
from . import burn_in as auto_rule


class Accumulator:
    """One running estimate of the iteration: its latest iterate ``current``
    (float32), the float64 sum ``total`` of its kept iterates, and the auto
    rule's snapshot of that sum. The mean's accumulator iterates ``L_m = Le +
    T*_m L_{m-1}`` (``source`` None: it transports its own iterate); the
    direct part's ``D_m = T*_m Le_area`` (``source``: the area emission,
    ``offset`` None). ``prefix`` names its arrays in a state (``""``:
    ``current``, ``total``; ``"direct_"``: ``direct_current``, ...)."""

    def __init__(self, prefix: str, size: int, offset: mi.Color3f | None, source: mi.Color3f | None = None):
        self.prefix, self.size, self.offset, self.source = prefix, size, offset, source
        self.current = self.total = self.snapshot = None

    def reset(self, first: mi.Color3f) -> None:
        self.current = mi.Color3f(first)
        self.total = dr.zeros(mi.Array3f64, self.size)
        self.snapshot = None

    def transported(self) -> mi.Color3f:
        """What a step transports: the iterate itself, or the fixed source."""
        return self.current if self.source is None else self.source

    def advance(self, transported: mi.Color3f, keep: bool) -> None:
        """The step's iterate from what its operator returned; added to the sum when kept."""
        self.current = transported if self.offset is None else self.offset + transported
        if keep:
            self.total += mi.Array3f64(self.current)

    def kept_mean(self, kept: int) -> mi.Array3f64:
        """``total`` over the ``kept`` iterates, or the latest iterate while none is kept."""
        if kept == 0 or dr.width(self.total) == 0:  # (no patches: nothing to divide)
            return mi.Array3f64(self.current)
        # kept as an opaque value, not a literal: a literal is baked into the
        # kernel, so every render (a new kept) compiled a kernel of its own, a
        # miss on a cold kernel cache (test_steps_reuse_their_compiled_kernels).
        return self.total / dr.opaque(mi.Float64, kept)

    def arrays(self) -> tuple:
        return self.current, self.total

    def take_snapshot(self) -> None:
        self.snapshot = mi.Array3f64(self.total)
        dr.eval(self.snapshot)

    def restart(self) -> None:
        """The sum less its snapshot: the mean restarts at the snapshot's step."""
        self.total = self.total - self.snapshot

    # ------------------------------------------------------------ state
    def state(self, out: dict) -> None:
        out[f"{self.prefix}current"] = _channels(self.current, np.float32)
        out[f"{self.prefix}total"] = _channels(self.total, np.float64)

    def snapshot_state(self, out: dict) -> None:
        key = f"auto_{self.prefix}snapshot"
        out[key] = np.zeros((3, 0)) if self.snapshot is None else _channels(self.snapshot, np.float64)

    def keys(self) -> tuple:
        return f"{self.prefix}current", f"{self.prefix}total"

    def set_state(self, arrays: dict) -> None:
        self.current = _color3f(arrays[f"{self.prefix}current"])
        self.total = _array3f64(arrays[f"{self.prefix}total"])

    def set_snapshot_state(self, state: dict) -> None:
        key = f"auto_{self.prefix}snapshot"
        snap = np.asarray(state.get(key, np.zeros((3, 0))), np.float64)
        if snap.shape != (3, self.size):
            raise ParameterError(
                f"StochasticIteration.set_state: {key} has shape {snap.shape}, this iteration needs (3, {self.size})"
            )
        self.snapshot = _array3f64(snap)
        dr.eval(self.snapshot)


class StochasticIteration:
    """The iterate ``L_m`` and the float64 running sum of the kept iterates.

    ``step(operator, sampler)`` applies ``operator.apply(L, sampler) -> T* L`` once
    and calls ``sampler.advance()`` after it, so each step starts a fresh
    sample of the transport's sequence. ``state()`` and ``set_state()``
    save and restore the iterate, the sum, the step count and the auto
    burn-in's own state.

    ``start``: ``L_0`` (default ``emission``). ``burn_in``: an integer >= 0,
    or ``"auto"``; ``weights``: the entries' weights in the auto rule's
    per-step scalar (the patch areas; default: equal). ``direct``: the area
    emission, whose transport the iteration then keeps apart in a second
    :class:`Accumulator` (module docstring; the operator must carry two
    radiances along one step's lines, ``pairs``).
    """

    def __init__(
        self,
        emission: mi.Color3f,
        burn_in: int | str = 0,
        start: mi.Color3f | None = None,
        weights=None,
        direct: mi.Color3f | None = None,
    ):
        self.auto = isinstance(burn_in, str) and burn_in == "auto"
        self.burn_in = (
            "auto"
            if self.auto
            else check_int(burn_in, "StochasticIteration: burn_in (iterates left out of the mean, or 'auto')", 0)
        )
        self.emission = mi.Color3f(emission)
        self.start = mi.Color3f(self.emission if start is None else start)
        size = dr.width(self.emission)
        if dr.width(self.start) != size:
            raise ParameterError(f"StochasticIteration: start has {dr.width(self.start)} entries, the emission {size}")
        self._weights = _weights(weights, size) if self.auto else None
        self.direct = None if direct is None else mi.Color3f(direct)
        if self.direct is not None and dr.width(self.direct) != size:
            raise ParameterError(
                f"StochasticIteration: direct has {dr.width(self.direct)} entries, the emission {size}"
            )
        # ------------------------------------------------------------ the accumulators
        self._mean = Accumulator("", size, self.emission)
        self.accumulators = [self._mean]
        self._direct = None
        if self.direct is not None:
            self._direct = Accumulator("direct_", size, None, source=self.direct)
            self.accumulators.append(self._direct)
        dr.eval(self.emission, self.start, self.direct)
        self.reset()

    def reset(self) -> None:
        """Back to ``L_0`` (the start) with an empty mean (and, with ``burn_in
        = "auto"``, an undecided rule)."""
        self.iterations = 0
        self._mean.reset(self.start)
        if self._direct is not None:  # D_0: no step has carried the area emission yet
            self._direct.reset(dr.zeros(mi.Color3f, self.size))
        self._mean32 = self._indirect32 = None
        self._reset_auto()
        dr.eval(*self._arrays())

    # The mean's iterate and sum, as attributes (what callers and tests read and set).
    current = property(lambda self: self._mean.current, lambda self, v: setattr(self._mean, "current", v))
    total = property(lambda self: self._mean.total, lambda self, v: setattr(self._mean, "total", v))

    def _arrays(self) -> list:
        """Every accumulator's iterate and sum (what is evaluated each step)."""
        return [x for acc in self.accumulators for x in acc.arrays()]

    @property
    def burn_point(self) -> int:
        """The iterates left out of the mean: ``burn_in``, or with ``"auto"``
        0 until the rule restarts the mean, then the restart step."""
        return (self._auto["restart"] or 0) if self.auto else self.burn_in

    @property
    def kept(self) -> int:
        """The number of iterates in the mean."""
        return max(self.iterations - self.burn_point, 0)

    @property
    def size(self) -> int:
        """Entries of the iterate (patches, then any voxels' direction bins)."""
        return dr.width(self.emission)

    def step(self, operator, sampler: mi.Sampler, count: int = 1) -> None:
        """Take ``count`` steps (an integer >= 0)."""
        count = check_int(count, "StochasticIteration.step: count", 0)
        if len(self.accumulators) > 1 and not operator.pairs:
            raise ParameterError(
                f"StochasticIteration.step: the direct part needs an operator that carries two radiances "
                f"along one step's lines (strategy 'directions'), got {type(operator).__name__}"
            )
        for _ in range(count):
            if len(self.accumulators) == 1:
                transported = [operator.apply(self._mean.transported(), sampler)]
            else:
                transported = operator.apply_pair(*(acc.transported() for acc in self.accumulators), sampler)
            sampler.advance()
            self.iterations += 1
            keep = self.iterations > self.burn_point
            for acc, t in zip(self.accumulators, transported, strict=True):
                acc.advance(t, keep)
            watching = self._watching
            if watching:  # queued before the evaluation: computed in the same kernel as the iterate
                self._pending.append(self._auto_scalar())
            dr.eval(*self._arrays())
            if watching:
                self._auto_step()
        if count:  # the cached float32 means stay valid through a call of no step (a view of the round)
            self._mean32 = self._indirect32 = None

    def mean(self) -> mi.Array3f64:
        """The mean of the kept iterates; before any iterate is kept (no step
        yet, or within the burn-in) the latest iterate stands in for it."""
        return self._mean.kept_mean(self.kept)

    def mean_direct(self) -> mi.Array3f64:
        """The mean of the kept ``D_m = T*_m Le_area`` (module docstring);
        before any iterate is kept the latest ``D_m`` stands in for it (zero
        before the first step). Needs ``direct``."""
        if self._direct is None:
            raise ParameterError(
                "StochasticIteration.mean_direct: this iteration keeps no direct part (made without direct)"
            )
        return self._direct.kept_mean(self.kept)

    def indirect32(self) -> mi.Color3f:
        """The indirect part of the mean, ``mean(L) - Le - mean(D)``, as
        float32 for display (cached until the next step). The difference is
        taken in float64: the mean of a bright patch is mostly its direct
        part. Needs ``direct``."""
        if self._indirect32 is None:
            self._indirect32 = mi.Color3f(self.mean() - mi.Array3f64(self.emission) - self.mean_direct())
            dr.eval(self._indirect32)
        return self._indirect32

    def estimate32(self, reads: str) -> mi.Color3f:
        """The estimate a display reads (its ``reads``): ``"mean"`` or ``"indirect"``."""
        return self.indirect32() if reads == "indirect" else self.mean32()

    def mean_direct_numpy(self) -> np.ndarray:
        """:meth:`mean_direct` as a numpy ``(P, 3)`` float64 array."""
        return _rows(self.mean_direct())

    def mean32(self) -> mi.Color3f:
        """The mean as float32 for display, cached until the next step."""
        if self._mean32 is None:
            self._mean32 = mi.Color3f(self.mean())
            dr.eval(self._mean32)
        return self._mean32

    def mean_numpy(self) -> np.ndarray:
        """The mean as a numpy ``(P, 3)`` float64 array."""
        return _rows(self.mean())

    def current_numpy(self) -> np.ndarray:
        """The latest iterate ``L_m`` as a numpy ``(P, 3)`` float64 array."""
        return _rows(self.current)

    # ------------------------------------------------------------ auto burn-in
    @property
    def auto_state(self) -> dict | None:
        """With ``burn_in = "auto"``: ``{"decision": None | "keep" |
        "restart", "restart": step or None, "decided_at": step or None}``."""
        if not self.auto:
            return None
        return {k: self._auto[k] for k in ("decision", "restart", "decided_at")}

    @property
    def _watching(self) -> bool:
        return self.auto and self._auto["decision"] is None

    def _reset_auto(self) -> None:
        self._auto = {"decision": None, "restart": None, "decided_at": None, "series": [], "snapshot_at": None}
        for acc in self.accumulators:
            acc.snapshot = None
        self._pending = []
        if self.auto and self.size == 0:  # nothing to watch
            self._auto.update(decision=auto_rule.KEEP, decided_at=0)

    def _auto_scalar(self) -> mi.Float:
        """The per-step scalar of the latest iterate, ``sum_i w_i (r + g + b)_i``
        (one entry, left on the device): a scatter-add into a one-entry
        array, reduced within each SIMD packet first, which the step's
        ``dr.eval`` of the iterate computes in the iterate's own kernel (a
        ``dr.sum`` is a kernel and a block reduction of its own)."""
        c = self.current
        s = dr.zeros(mi.Float, 1)
        dr.scatter_reduce(
            dr.ReduceOp.Add, s, self._weights * (c[0] + c[1] + c[2]), mi.UInt32(0), mode=dr.ReduceMode.Local
        )
        return s

    def _auto_step(self) -> None:
        """After a step (its scalar pending, :meth:`_auto_scalar`): at the
        checks the rule; the host reads the scalars only at the checks, so
        there is no sync per step."""
        m = self.iterations
        if auto_rule.is_check_step(m):
            self._flush()
            decision, _ = auto_rule.decide(self._auto["series"])
            if decision != auto_rule.WAIT:
                if decision == auto_rule.RESTART:
                    for acc in self.accumulators:  # the direct part restarts with the mean
                        acc.restart()
                    self._auto["restart"] = self._auto["snapshot_at"]
                    self._mean32 = self._indirect32 = None
                    dr.eval(*self._arrays())
                self._auto.update(decision=decision, decided_at=m, series=[], snapshot_at=None)
                for acc in self.accumulators:
                    acc.snapshot = None
                self._pending = []
                return
        if auto_rule.is_snapshot_step(m):
            for acc in self.accumulators:
                acc.take_snapshot()
            self._auto["snapshot_at"] = m

    def _flush(self) -> None:
        """The pending per-step scalars onto the host series."""
        if self._pending:
            self._auto["series"].extend(float(x[0]) / 3.0 for x in self._pending)
            self._pending = []

    # ------------------------------------------------------------ state
    def state(self) -> dict:
        """``{"iterations": int, "current": (3, P) float32, "total": (3, P)
        float64}`` as numpy copies (and ``direct_current``, ``direct_total``
        with the direct part), and with ``burn_in = "auto"`` the rule's
        state, ``"auto"``: a JSON-able dict (decision, restart step, the
        per-step series while undecided) and ``"auto_snapshot"``: (3, P)
        float64 (the sum at the latest restart candidate, or empty): what
        :meth:`set_state` restores."""
        state = {"iterations": int(self.iterations)}
        for acc in self.accumulators:
            acc.state(state)
        if self.auto:
            self._flush()
            a = self._auto
            state["auto"] = {
                "decision": a["decision"],
                "restart": a["restart"],
                "decided_at": a["decided_at"],
                "series": list(a["series"]),
                "snapshot_at": a["snapshot_at"],
            }
            for acc in self.accumulators:
                acc.snapshot_state(state)
        return state

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`state` of an iteration of the same size (the
        emission and burn-in stay this object's own). Raises
        :class:`~si_mitsuba.errors.ParameterError` when a key is missing or
        an array has another shape."""
        keys = tuple(k for acc in self.accumulators for k in acc.keys())
        missing = sorted({"iterations", *keys} - set(state))
        if missing:
            why = " (this iteration keeps a direct part: a state saved without one cannot give it)"
            raise ParameterError(
                f"StochasticIteration.set_state: the state lacks {', '.join(missing)}"
                + (why if set(missing) <= {"direct_current", "direct_total"} else "")
            )
        iterations = check_int(state["iterations"], "StochasticIteration.set_state: iterations", 0)
        arrays = {}
        for key in keys:
            a = np.asarray(state[key])
            if a.shape != (3, self.size):
                raise ParameterError(
                    f"StochasticIteration.set_state: {key} has shape {a.shape}, this iteration needs (3, {self.size})"
                )
            arrays[key] = a
        for acc in self.accumulators:
            acc.set_state(arrays)
        self.iterations = iterations
        self._mean32 = self._indirect32 = None
        if self.auto:
            self._set_auto_state(state)
        dr.eval(*self._arrays())

    def carry(self, old: StochasticIteration, scale: mi.Color3f) -> None:
        """Go on with ``old``'s steps as this iteration's own, its iterate,
        sum and auto rule's snapshot scaled by ``scale`` per channel: what
        ``old`` would hold had every source of the light been ``scale``
        times as bright from its start (the iteration is linear in its
        sources and start, so the same lines give exactly that mean; a
        change that scales every source so scales the fixed point, and the
        scaled mean is an estimate of the new one with ``old``'s steps). The
        auto rule's per-step series (a trend, read only for its decision)
        is scaled by the ratio of the weighted sums of the iterate. Both
        iterations keep no direct part and have the same size and burn-in."""
        if len(self.accumulators) > 1 or len(old.accumulators) > 1 or (old.size, old.auto) != (self.size, self.auto):
            raise ParameterError(
                "StochasticIteration.carry: both iterations must be of one size and burn-in, without a direct part"
            )
        factor = [float(v) for v in np.asarray(scale, np.float64).ravel()]
        f32, f64 = mi.Color3f(*factor), mi.Array3f64(*factor)
        dr.make_opaque(f32, f64)  # a literal factor would be baked into the kernels: one compilation a change
        src, dst = old._mean, self._mean
        dst.current = mi.Color3f(src.current * f32)
        dst.total = mi.Array3f64(src.total * f64)
        dst.snapshot = None if src.snapshot is None else mi.Array3f64(src.snapshot * f64)
        self.iterations = old.iterations
        self._mean32 = self._indirect32 = None
        if self.auto:
            old._flush()
            series = old._auto["series"]
            if series:  # the weighted sums of the iterate's channels, read once
                sums = np.asarray(
                    dr.sum(mi.Array3f64(src.current) * mi.Float64(self._weights), axis=1), np.float64
                ).ravel()
                before = float(sums.sum())
                ratio = float(np.dot(sums, factor)) / before if before > 0 else 1.0
                series = [ratio * x for x in series]
            self._auto = {**old._auto, "series": list(series)}
            self._pending = []
        dr.eval(*self._arrays(), *([dst.snapshot] if dst.snapshot is not None else []))

    def _set_auto_state(self, state: dict) -> None:
        """The auto rule's part of :meth:`set_state`; a state without it (saved
        by another burn-in setting) is refused, not guessed."""
        if "auto" not in state:
            raise ParameterError(
                "StochasticIteration.set_state: burn_in is 'auto' but the state has no "
                "'auto' part (saved with another burn_in)"
            )
        a = state["auto"]
        self._reset_auto()
        self._auto.update(
            decision=a["decision"],
            restart=a["restart"],
            decided_at=a["decided_at"],
            series=[float(x) for x in a["series"]],
            snapshot_at=a["snapshot_at"],
        )
        if a["snapshot_at"] is not None:
            for acc in self.accumulators:
                acc.set_snapshot_state(state)


def _weights(weights, size: int) -> mi.Float:
    """The auto rule's weights, normalised to sum 1 (equal when None)."""
    w = np.ones(size) if weights is None else np.asarray(weights, np.float64).ravel()
    if w.shape != (size,) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ParameterError(f"StochasticIteration: weights must be {size} finite numbers >= 0")
    total = w.sum()
    return mi.Float((w / total if total > 0 else np.full(size, 1.0 / max(size, 1))).astype(np.float32))


def _rows(c) -> np.ndarray:
    """A 3-channel Dr.Jit array as numpy ``(P, 3)`` float64."""
    return np.stack([np.asarray(c[k], dtype=np.float64) for k in range(3)], axis=1)


def _color3f(a: np.ndarray) -> mi.Color3f:
    """A numpy ``(3, P)`` array (the layout of :func:`_channels`) as float32 colours."""
    a = np.asarray(a, np.float32)
    return mi.Color3f(*(mi.Float(a[k]) for k in range(3)))


def _array3f64(a: np.ndarray) -> mi.Array3f64:
    """A numpy ``(3, P)`` array (the layout of :func:`_channels`) as float64 triples."""
    a = np.asarray(a, np.float64)
    return mi.Array3f64(*(mi.Float64(a[k]) for k in range(3)))


def _channels(c, dtype) -> np.ndarray:
    """A 3-channel Dr.Jit array as numpy ``(3, P)`` of ``dtype``."""
    return np.stack([np.asarray(c[k], dtype=dtype) for k in range(3)], axis=0)
