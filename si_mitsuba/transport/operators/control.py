"""A control variate for the random-directions operator (docs/design.md
section 5.4.1), a :class:`~si_mitsuba.transport.operators.protocol.TransportOperator`
around :class:`~si_mitsuba.transport.operators.directions.RandomDirections`.

A step ``T*_m L`` carries the variance of ``L`` itself, and most of ``L`` in a
closed bright scene is its mean. With a control radiance ``c`` (one value
per channel),

    T*_m L = T*_m (L - c) + T*_m c,     E[(T*_m c)_i] = rho_i (1 - e_i) c,

``e_i`` the cosine-weighted fraction of patch ``i``'s hemisphere that sees no
patch (the escape fraction of :func:`~si_mitsuba.transport.iteration.start.escape_fractions`).
The step is ``T*_m (L - c) + rho (1 - ehat_m) c`` with ``ehat_m`` an estimate
of ``e`` drawn anew each step from rays of a counter-based PCG32 seeded by the
step's number, never the transport's sampler: independent of the step's
lines and unbiased, so ``E[step | L] = T L`` exactly, whatever ``c``. In a
closed scene ``ehat = e = 0`` exactly, and in a closed furnace of uniform
radiance ``L - c = 0``: the step's spread is zero to rounding.

The control: ``c`` the area-weighted mean of ``L`` over the patches, per
channel, a reduction on the device (no host read). It minimises the
transported radiance's area-weighted second moment ``sum_i A_i (L_i - c)^2``,
the part of the step's variance that ``c`` can reach (a bundle's estimate of
``Phi_i`` is a sum of the radiances its lines bring, so its variance grows
with their spread about ``c``). Where light escapes, the estimate ``ehat``
adds its own binomial noise, ``rho^2 c^2 e (1 - e) / n`` per patch with ``n``
rays a patch a step: on an open scene the control can cost more than it
saves, which the benchmark ``bench_control_variate.py`` measures.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int

ESCAPE_RAYS = 1
"""Rays per patch and step of the escape estimate ``ehat_m``."""

SEED = 0xC0E7
"""The seed of the escape rays' own PCG32 (its stream is the step's number)."""


class ControlVariate:
    """``T*_m (L - c) + rho (1 - ehat_m) c`` (module docstring) around the
    random-directions operator ``directions``; ``rays``: escape rays per
    patch and step. The protocol's ``draw``, ``values_per_step`` and
    ``emission`` are the inner operator's: the transport's sequence is
    consumed exactly as without the control."""

    pairs = True

    def __init__(self, directions, rays: int = ESCAPE_RAYS):
        self.directions = directions
        self.atlas = directions.atlas
        self.rays = check_int(rays, "ControlVariate: rays per patch and step", 1)
        area = np.asarray(self.atlas.area64, np.float64)
        self._weights = mi.Float((area / area.sum() if area.sum() > 0 else area).astype(np.float32))
        self.steps = 0
        dr.eval(self._weights)

    @property
    def bundles(self):
        return self.directions

    @property
    def values_per_step(self) -> int:
        return self.directions.values_per_step

    def emission(self) -> mi.Color3f:
        return self.directions.emission()

    def draw(self, sampler: mi.Sampler):
        self.steps += 1
        return self.directions.draw(sampler)

    # ------------------------------------------------------------ the step
    def control(self, L: mi.Color3f) -> mi.Color3f:
        """``c``: the area-weighted mean of ``L`` per channel (one entry)."""
        return mi.Color3f(*(dr.sum(self._weights * L[k]) for k in range(3)))

    def expected(self, c: mi.Color3f, step: int) -> mi.Color3f:
        """``rho (1 - ehat) c`` per patch, ``ehat`` from step ``step``'s escape rays."""
        return self.atlas.rho * self.stay_fractions(step) * c

    def stay_fractions(self, step: int) -> mi.Float:
        """``1 - ehat`` per patch: the share of ``rays`` cosine rays from a
        uniform point of each patch that meet a patch, from the PCG32 of
        :data:`SEED` on the stream ``step`` (independent of the transport)."""
        atlas, n = self.atlas, self.rays
        count = int(atlas.count)
        index = dr.arange(mi.UInt32, count * n)
        # The step's number as an opaque value: a literal would compile a kernel of its own every step.
        stream = dr.opaque(mi.UInt64, step) * (count * n) + mi.UInt64(index)
        rng = mi.PCG32(size=count * n, initstate=mi.UInt64(SEED), initseq=stream)
        u_point = mi.Point2f(rng.next_float32(), rng.next_float32())
        patch = index // n
        _, valid = atlas.cosine_landing(patch, u_point, mi.Point2f(rng.next_float32(), rng.next_float32()))
        stays = dr.zeros(mi.Float, count)
        dr.scatter_reduce(dr.ReduceOp.Add, stays, dr.select(valid, 1.0 / n, 0.0), patch)
        return stays

    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        if self.atlas.count == 0:
            return self.directions.apply(L, sampler)
        c = self.control(L)
        step = self.steps
        out = self.directions.apply(L - c, sampler) + self.expected(c, step)
        self.steps = step + 1
        return out

    def apply_pair(self, L: mi.Color3f, direct: mi.Color3f, sampler: mi.Sampler):
        """``(T* L, T* direct)`` along one step's lines, the control on ``L`` only."""
        if self.atlas.count == 0:
            return self.directions.apply_pair(L, direct, sampler)
        c = self.control(L)
        step = self.steps
        reflected, transported = self.directions.apply_pair(L - c, direct, sampler)
        self.steps = step + 1
        return reflected + self.expected(c, step), transported
