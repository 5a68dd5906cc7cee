"""The transport operator protocol: what every random operator ``T*`` of
stochastic iteration offers (docs/design.md section 5).

Stochastic iteration solves ``L = Le + T L`` by ``L_m = Le + T*_m L_{m-1}``
(:class:`~si_mitsuba.transport.iteration.stochastic.StochasticIteration`). Each step's
operator ``T*_m`` is made from a few uniform values of the transport's
sampler, its *randomization point*; the operators differ in how they turn
those values into light transport, not in this interface:

=======================  ====================================================
``directions``           :class:`~si_mitsuba.transport.operators.directions.RandomDirections`
``shooting``             :class:`~si_mitsuba.transport.operators.shooting.Shooting`
``combined``             :class:`~si_mitsuba.transport.operators.combined.Combined`
a scene with a medium    :class:`~si_mitsuba.transport.operators.media.MediaTransport`
=======================  ====================================================

:func:`~si_mitsuba.transport.operators.build.make_operator` builds any of them.
Those that cast line bundles offer them as ``bundles``, a
:class:`BundleOperator`: nothing outside the operators asks an operator
what it is by probing its attributes; it asks for its ``bundles`` and ``pairs``.
Every operator is unbiased for the same expected operator, ``E[T* L | L] =
T L``, so the mean of the iterates converges to the same solution whichever
is used.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import drjit as dr
import mitsuba as mi


@runtime_checkable
class TransportOperator(Protocol):
    """One random transport operator over a state vector ``L`` (``mi.Color3f``).

    The state is the patches' radiance (``atlas.count`` entries) for the
    surface operators, the patches then every voxel's direction bins for the
    media operator; ``emission()`` and ``apply`` have that width.

    The sampler is the transport's alone. An operator takes its values with
    ``next_1d`` / ``next_2d`` and never calls ``advance()``: the iteration
    advances it after each step, so each step starts a fresh sample of the
    studied sequence and step ``m`` takes the ``m``-th tuple of it.
    """

    @property
    def values_per_step(self) -> int:
        """How many sampler values one step takes: exactly that many for
        every operator whose steps all take the same count; for ``combined``,
        whose step takes one value for the choice and then the chosen
        operator's, the most a step can take (a bound, e.g. for the block
        size of a block sampler or the length of a finite sequence)."""
        ...

    def draw(self, sampler: mi.Sampler):
        """Take exactly the values one step takes, without transporting, and
        return the step's randomization point in the operator's own form.
        What a replay of the sampler's position needs (a saved state is
        resumed by ``draw`` then ``advance`` per step taken)."""
        ...

    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        """``T* L``: draw one step's values from ``sampler`` (as ``draw``)
        and transport the state ``L`` once. The result has the width of
        ``L``; the iteration adds ``emission()`` to it."""
        ...

    pairs: bool
    """Whether the operator offers ``apply_pair(L, direct, sampler) -> (T* L,
    T* direct)``: one step's operator applied to two radiances along the
    same lines (what the iteration's direct part needs; ``directions`` only)."""

    bundles: object
    """The random-directions operator whose line bundles a step casts (the
    operator itself, the ``directions`` half of ``combined``), or None where
    the steps cast no bundles of the pace rule (``shooting``, the media
    operator): what the integrator's ``pace`` reports and the gradients'
    transposed walk runs on."""

    def emission(self) -> mi.Color3f:
        """``Le`` of the whole state vector: the atlas's emission (area
        emitters plus the first shot of delta emitters) for the surface
        operators; for the media operator the patches' and the voxels'
        emission, both with the first shot through the medium. Computed at
        most once."""
        ...


@runtime_checkable
class BundleOperator(TransportOperator, Protocol):
    """An operator that casts line bundles (the ``bundles`` of every operator
    that has them: :class:`~si_mitsuba.transport.operators.directions.RandomDirections`):
    what the pace report, the gradients' transposed walk and the direct part
    use of it, beyond :class:`TransportOperator`."""

    lines: int
    """``N`` of the ``N x N`` bundles."""
    directions: int
    """``D``: bundles per step."""
    cell_area: float
    """``dA = (2R / N)^2``: the cross-section of one line."""
    gain: mi.Color3f
    """``2 rho / (D A)`` per patch: ``T* L = gain * flux(L, ...)``."""

    def bundle(self, dirs, jitter):
        """Origins, directions and mask of the lines of one step's draw."""
        ...

    def flux(self, L: mi.Color3f, o, w, active, direct=None):
        """``Phi`` per patch along the lines (with ``direct``: ``(Phi, Phi_direct)``)."""
        ...

    def transposed_flux(self, L: mi.Color3f, o, w, active):
        """The transpose of ``flux``'s linear part along the same lines (the environment's light left out)."""
        ...

    def apply_pair(self, L: mi.Color3f, direct: mi.Color3f, sampler: mi.Sampler):
        """``(T* L, T* direct)`` along one step's lines."""
        ...


def lane_streams(u: mi.Float, count: int) -> mi.PCG32:
    """``count`` PCG32 streams, one a lane, seeded from ``u`` (one value of
    the transport's sampler, so that a step's randomization point stays one
    value wide): with ``s = floor(u 2^32)`` lane ``i`` takes the state
    ``tea64(s, i)`` and the sequence ``tea64(i, s)`` (TEA, as Mitsuba's
    ``independent`` sampler scrambles its lanes' seeds).

    Why hashed: PCG32 streams that share their state and differ only in
    consecutive sequence numbers (``mi.PCG32(count, s)``) are correlated
    lane to lane (correlations up to about 0.3 between some pairs of lanes'
    values, e.g. lanes ``i`` and ``i + 23``), which leaves every lane's
    expectation alone but correlates the patches' estimates of one step."""
    s = mi.UInt32(dr.clip(mi.Float64(u) * 2.0**32, 0, 2.0**32 - 1))
    lane = dr.arange(mi.UInt32, count)
    return mi.PCG32(count, mi.sample_tea_64(s, lane), mi.sample_tea_64(lane, s))
