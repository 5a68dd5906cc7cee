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


class StochasticIteration:
    """The iterate ``L_m`` and the float64 running sum of the kept iterates.

    ``step(operator, sampler)`` applies ``operator(L, sampler) -> T* L`` once
    and calls ``sampler.advance()`` after it, so each step starts a fresh
    sample of the transport's sequence.
    """

    def __init__(self, emission: mi.Color3f, burn_in: int = 0):
        if int(burn_in) < 0:
            raise ValueError(f"burn_in must be >= 0 (iterates left out of the mean), got {burn_in}")
        self.emission = mi.Color3f(emission)
        self.burn_in = int(burn_in)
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

    def step(self, operator, sampler: mi.Sampler, count: int = 1) -> None:
        for _ in range(int(count)):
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
        return self.total / self.kept

    def mean32(self) -> mi.Color3f:
        """The mean as float32 for display, cached until the next step."""
        if self._mean32 is None:
            self._mean32 = mi.Color3f(self.mean())
            dr.eval(self._mean32)
        return self._mean32

    def mean_numpy(self) -> np.ndarray:
        """The mean as a numpy ``(P, 3)`` float64 array."""
        m = self.mean()
        return np.stack([np.asarray(m[k], dtype=np.float64) for k in range(3)], axis=1)
