"""Stochastic iteration on the patches and the mean of its iterates.

``L_0 = Le``, ``L_m = Le + T*_m L_{m-1}``; the estimate after ``M`` steps is
the mean of ``L_{k+1} .. L_M`` (``k = burn_in``, default 0: every iterate,
as in the paper). The sum runs in float64 on the Dr.Jit side
(``mi.Array3f64``), so long runs do not stagnate; the iterate itself is
float32. Every array that persists between steps is evaluated each step, so
the lazy graph never grows.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..checks import check_int
from ..errors import ParameterError


class StochasticIteration:
    """The iterate ``L_m`` and the float64 running sum of the kept iterates.

    ``step(operator, sampler)`` applies ``operator.apply(L, sampler) -> T* L`` once
    and calls ``sampler.advance()`` after it, so each step starts a fresh
    sample of the transport's sequence. ``state()`` and ``set_state()``
    save and restore the iterate, the sum and the step count.
    """

    def __init__(self, emission: mi.Color3f, burn_in: int = 0):
        self.burn_in = check_int(burn_in, "StochasticIteration: burn_in (iterates left out of the mean)", 0)
        self.emission = mi.Color3f(emission)
        dr.eval(self.emission)
        self.reset()

    def reset(self) -> None:
        """Back to ``L_0 = Le`` with an empty mean."""
        self.iterations = 0
        self.current = mi.Color3f(self.emission)
        self.total = dr.zeros(mi.Array3f64, dr.width(self.emission))
        self._mean32 = None
        dr.eval(self.current, self.total)

    @property
    def kept(self) -> int:
        """The number of iterates in the mean."""
        return max(self.iterations - self.burn_in, 0)

    @property
    def size(self) -> int:
        """Entries of the iterate (patches, then any voxels' direction bins)."""
        return dr.width(self.emission)

    def step(self, operator, sampler: mi.Sampler, count: int = 1) -> None:
        """Take ``count`` steps (an integer >= 0)."""
        count = check_int(count, "StochasticIteration.step: count", 0)
        for _ in range(count):
            self.current = self.emission + operator.apply(self.current, sampler)
            sampler.advance()
            self.iterations += 1
            if self.iterations > self.burn_in:
                self.total += mi.Array3f64(self.current)
            dr.eval(self.current, self.total)
        self._mean32 = None

    def mean(self) -> mi.Array3f64:
        """The mean of the kept iterates; before any iterate is kept (no step
        yet, or within the burn-in) the latest iterate stands in for it."""
        if self.kept == 0 or dr.width(self.total) == 0:     # (no patches: nothing to divide)
            return mi.Array3f64(self.current)
        # kept as an opaque value, not a literal: a literal is baked into the
        # kernel, so every render (a new kept) compiled a kernel of its own, a
        # miss on a cold kernel cache (test_steps_reuse_their_compiled_kernels).
        return self.total / dr.opaque(mi.Float64, self.kept)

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

    # ------------------------------------------------------------ state
    def state(self) -> dict:
        """``{"iterations": int, "current": (3, P) float32, "total": (3, P)
        float64}`` as numpy copies: what :meth:`set_state` restores."""
        return {"iterations": int(self.iterations),
                "current": _channels(self.current, np.float32),
                "total": _channels(self.total, np.float64)}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`state` of an iteration of the same size (the
        emission and burn-in stay this object's own). Raises
        :class:`~si_mitsuba.errors.ParameterError` when a key is missing or
        an array has another shape."""
        missing = sorted({"iterations", "current", "total"} - set(state))
        if missing:
            raise ParameterError(f"StochasticIteration.set_state: the state lacks {', '.join(missing)}")
        iterations = check_int(state["iterations"], "StochasticIteration.set_state: iterations", 0)
        arrays = {}
        for key in ("current", "total"):
            a = np.asarray(state[key])
            if a.shape != (3, self.size):
                raise ParameterError(f"StochasticIteration.set_state: {key} has shape {a.shape}, this iteration "
                                     f"needs (3, {self.size})")
            arrays[key] = a
        cur, tot = arrays["current"].astype(np.float32), arrays["total"].astype(np.float64)
        self.current = mi.Color3f(*(mi.Float(cur[k]) for k in range(3)))
        self.total = mi.Array3f64(*(mi.Float64(tot[k]) for k in range(3)))
        self.iterations = iterations
        self._mean32 = None
        dr.eval(self.current, self.total)


def _rows(c) -> np.ndarray:
    """A 3-channel Dr.Jit array as numpy ``(P, 3)`` float64."""
    return np.stack([np.asarray(c[k], dtype=np.float64) for k in range(3)], axis=1)


def _channels(c, dtype) -> np.ndarray:
    """A 3-channel Dr.Jit array as numpy ``(3, P)`` of ``dtype``."""
    return np.stack([np.asarray(c[k], dtype=dtype) for k in range(3)], axis=0)
