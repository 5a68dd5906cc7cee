"""A first shot for area lights: the light of the emitting patches carried
by shadow rays instead of lines (docs/design.md section 5.4.2), a
:class:`~si_mitsuba.transport.operators.protocol.TransportOperator` around
the random-directions operator.

**Why.** A small area lamp is met by few of a step's lines, and fewer still
meet both the lamp and a given patch: the direct light a patch receives,
and in the adjoint the lamp's gather of a loss on the patches, come from a
handful of lines a step. Point lights have their first shot
(:mod:`~si_mitsuba.transport.atlas.first_shot`); an area lamp's light
changes with the iterate (its own reflected light) and its emission with
the parameters, so here it is estimated every step, unbiased, by next-event
estimation from every patch.

**The split.** With ``e`` the emitting patches (area emission above zero in
some channel) of the lamps, the emitting shapes of at most
:data:`LAMP_SHARE` of the scene's patch area (a larger emitter is met by
enough lines; in a closed furnace, where every patch emits and touches
emitting neighbours, the shot's ``1 / r^2`` would make every estimate
heavy-tailed, so there it carries nothing and the steps are the plain
operator's),

    (T L)_i = rho_i sum_{j not in e} F_ij L_j  +  rho_i sum_{j in e} F_ij L_j.

The step's lines carry the first sum: the wrapped operator applied to ``L``
with the entries of ``e`` set to zero (so no line carries an emitting
patch's light). The second is estimated by ``k`` shadow rays a patch
(:func:`rays_per_patch`), each: ``j in e`` with probability ``p_ij``
(:meth:`EmitterShot.lamp_choice`: a lamp by what the patch sees of it,
then the emitter within it by power; with one lamp ``p_j = w_j / W``,
``w_j = A_j sum_c Le_jc``; fixed per operator: a change of the emission
makes the operator anew), ``x`` uniform on patch ``i``, ``y`` uniform on
patch ``j``,

    S_i = rho_i L_j A_j G(x, y) V(x, y) / (pi p_ij k),   G = cos_x^+ cos_y^+ / r^2,

summed over the patch's ``k`` rays, so ``E[S_i] = rho_i sum_{j in e} F_ij L_j`` (``F_ij = E_{x,y}[A_j G V] /
pi``): the sum of the two parts has the expectation ``(T L)_i`` exactly,
every step unbiased. ``G`` is not bounded: for a patch that touches a lamp
(``r -> 0`` along the shared edge) the estimate has a heavy tail (as a path
tracer's next-event estimate has there); a lamp set apart from the
surfaces, as lamps usually are, has none.

**The transpose** (the adjoint iteration, :mod:`..gradients.adjoint`):
``T^T mu = M Phi(k mu) + N^T mu``: the lines' transposed walk
(``RandomDirections.apply_transposed``) with its entries of ``e`` set to
zero (the transpose of masking what the lines carry), and the shadow rays
read backwards: each of patch ``i``'s rays adds ``rho_i mu_i A_j G V / (pi p_ij
k)`` to the patch ``j`` it chose. So the lamp's adjoint gathers a loss on the
patches from every patch's ray each step.

Values per step: the wrapped operator's, then one (the seed of the rays'
PCG32 streams, :func:`~.protocol.lane_streams`, one lane a ray). What it
leaves out: the control variate (refused), delta and glossy surfaces (the shadow rays stop
at them: refused), media (refused), the direct part of the ``smooth``
display (``pairs`` is False: refused by the settings).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ...errors import TransportError
from .directions import RandomDirections, clamp_unit, opaque_literals
from .protocol import lane_streams

RAY_SHARE = 1 / 16
"""The shadow rays of a step, :func:`rays_per_patch`, as a share of the
step's lines: ``k`` rays a patch, ``k = max(1, round(RAY_SHARE N_lines /
P))``. One ray a patch is noisier than the lines where a step's lines are
many per patch (each patch then meets the lamp along many lines); ``k``
rays keep the shot's noise below the lines' at a fixed share of a step's
cost."""

MAX_LAMPS = 32
"""The most lamp shapes a patch chooses between by what it sees
(:meth:`EmitterShot.lamp_choice`); with more, every patch chooses by power."""

PROBES = 8
"""Probe rays a patch and lamp shape that estimate what the patch sees of the lamp (:meth:`EmitterShot.lamp_choice`)."""

DEFENSIVE = 1 / 4
"""The share of a patch's lamp choice kept by power alone (``beta``), so that
every lamp a patch might see keeps a probability of at least ``beta`` times
its share of the power (:meth:`EmitterShot.lamp_choice`)."""

LAMP_SHARE = 1 / 16
"""The largest share of the scene's patch area an emitting shape may have for
its light to go by shadow rays (a lamp); a larger emitter is met by enough
lines, and the shot would make its neighbours' estimates heavy-tailed."""


def rays_per_patch(lines_per_step: int, patches: int) -> int:
    """``k``, the shadow rays a patch a step (:data:`RAY_SHARE`)."""
    return max(1, int(round(RAY_SHARE * lines_per_step / max(patches, 1))))


def emitting_patches(atlas) -> np.ndarray:
    """The indices of the patches whose area emission is above zero in some
    channel, of the shapes whose patch area is at most :data:`LAMP_SHARE`
    of the scene's (the lamps; module docstring)."""
    le = atlas.to_numpy(atlas.emission_area).reshape(-1, 3)
    emits = (le > 0).any(axis=1)
    area = np.asarray(atlas.area64, np.float64)
    total = float(area.sum())
    lamp = np.zeros(atlas.count, bool)
    for rec in atlas.shapes:
        rows = slice(rec.first, rec.first + rec.total)
        if total > 0 and float(area[rows].sum()) <= LAMP_SHARE * total:
            lamp[rows] = True
    return np.flatnonzero(emits & lamp).astype(np.uint32)


class EmitterShot:
    """``T*`` of ``directions`` (a :class:`RandomDirections`) with the
    emitting patches' light carried by one shadow ray a patch (module
    docstring); an atlas without emitting patches leaves ``directions``'
    steps as they are (no ray is cast)."""

    pairs = False

    def __init__(self, directions: RandomDirections):
        if not isinstance(directions, RandomDirections) or type(directions) is not RandomDirections:
            raise TransportError(
                "emitter_shot: the first shot of area lights wraps the plain random-directions operator "
                f"(no delta or glossy surfaces, no control variate), got {type(directions).__name__}"
            )
        self.inner = directions
        atlas = self.atlas = directions.atlas
        self.link, self.offset = atlas.link, atlas.extent.offset
        emitters = emitting_patches(atlas)
        self.count = int(emitters.size)
        self.rays = rays_per_patch(directions.lines_per_step, atlas.count)
        # Lane l of the shadow rays belongs to patch l // k (k consecutive lanes a patch).
        self.index = dr.arange(mi.UInt32, atlas.count * self.rays) // self.rays
        if self.count == 0:
            return
        area = np.asarray(atlas.area64, np.float64)[emitters]
        le = atlas.to_numpy(atlas.emission_area).reshape(-1, 3)[emitters].sum(axis=1)
        w = area * le
        cdf = np.cumsum(w) / w.sum()
        cdf[-1] = 1.0
        self.emitters = mi.UInt32(emitters)
        self.cdf = mi.Float(cdf.astype(np.float32))
        # The lamp shapes (emitters are sorted by patch, so each shape's are contiguous): their
        # emitters' range [first, last] and cumulative power [lo, hi) in the global CDF.
        shape_of = np.zeros(self.count, np.int64)
        for n, rec in enumerate(atlas.shapes):
            shape_of[(emitters >= rec.first) & (emitters < rec.first + rec.total)] = n
        starts = np.flatnonzero(np.r_[True, shape_of[1:] != shape_of[:-1]])
        ends = np.r_[starts[1:], self.count] - 1
        self.lamps = int(starts.size)
        lo = np.r_[0.0, cdf[:-1]][starts]
        hi = cdf[ends]
        self.lamp_share = hi - lo  # pi_s: the lamp's share of the power
        self.lamp_first, self.lamp_last = mi.UInt32(starts.astype(np.uint32)), mi.UInt32(ends.astype(np.uint32))
        self.lamp_lo, self.lamp_hi = mi.Float(lo.astype(np.float32)), mi.Float(hi.astype(np.float32))
        self.shape_cdf = self.shape_ratio = None  # the patches' lamp choice (lamp_choice), made at the first step
        # A_j / p_j per emitter (p_j = w_j / W), float64 on the host then float32.
        self.area_over_p = mi.Float((area * w.sum() / w).astype(np.float32))
        keep = np.ones(atlas.count, np.float32)
        keep[emitters] = 0.0
        self.keep = mi.Float(keep)  # 0 on the emitting patches: what the lines do not carry
        dr.eval(self.emitters, self.cdf, self.area_over_p, self.keep, self.index)

    # ------------------------------------------------------------ the protocol
    @property
    def values_per_step(self) -> int:
        return self.inner.values_per_step + (1 if self.count else 0)

    @property
    def bundles(self) -> RandomDirections:
        return self.inner

    @property
    def scene(self) -> mi.Scene:
        return self.link.scene

    @property
    def lines(self) -> int:
        """``N`` of the wrapped operator's bundles."""
        return self.inner.lines

    @property
    def directions(self) -> int:
        """``D``: the wrapped operator's bundles a step."""
        return self.inner.directions

    @property
    def adjoint_operator(self) -> EmitterShot:
        return self

    def follower(self) -> EmitterShot:
        """The operator for the tangent iteration and the gradient chain: this one."""
        return self

    def with_directions(self, directions: int) -> EmitterShot:
        """This operator with ``directions`` bundles a step (the views' share of the adjoint's lines)."""
        return EmitterShot(self.inner.with_directions(directions))

    def emission(self) -> mi.Color3f:
        return self.inner.emission()

    def draw(self, sampler: mi.Sampler):
        """The wrapped operator's values, then the seed of the shadow rays'
        streams (all evaluated in one kernel)."""
        if not self.count:
            return self.inner.draw(sampler)
        point = self.inner.draw_pending(sampler)
        seed = mi.Float(sampler.next_1d())
        sampler.schedule_state()
        opaque_literals(seed)
        dr.eval(point, seed)
        return point, seed

    # ------------------------------------------------------------ the step
    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        inner = self.inner
        if not self.count:
            return inner.apply(L, sampler)
        point, seed = self.draw(sampler)
        out = inner.gain * inner.flux(L * self.keep, *inner.bundle(*point))
        j, weight = self._rays(seed)
        shot = weight * dr.gather(mi.Color3f, L, j)
        if self.rays > 1:
            shot = dr.block_sum(shot, self.rays)
        return out + self.atlas.rho * shot

    def apply_transposed(self, mu: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        """``(T*)^T mu`` of one step (module docstring), without the environment's light."""
        inner = self.inner
        if not self.count:
            return inner.apply_transposed(mu, sampler)
        point, seed = self.draw(sampler)
        out = inner.transposed_flux(inner.gain * mu, *inner.bundle(*point)) * self.keep
        j, weight = self._rays(seed)
        source = self.atlas.rho * mu
        if self.rays > 1:
            source = dr.gather(mi.Color3f, source, self.index)
        dr.scatter_reduce(dr.ReduceOp.Add, out, weight * source, j)
        return out

    def lamp_choice(self) -> None:
        """Each patch's choice of lamp (a lamp: one emitting shape), made once
        from probe rays: with ``S`` lamps (``1 < S <= MAX_LAMPS``) patch ``i``
        picks lamp ``s`` with probability

            p_is = (1 - beta) q_is + beta pi_s,   q_is = pi_s g_is / sum_t pi_t g_t,

        ``pi_s`` the lamp's share of the power (``sum_{j in s} A_j Le_j / W``),
        ``g_is`` the mean ``G V`` of :data:`PROBES` probe rays from patch ``i``
        to lamp ``s`` (points as the shot's, from a PCG32 of a fixed seed,
        never the transport's sampler), ``beta`` :data:`DEFENSIVE`; ``q_i =
        pi`` where the probes see no lamp. Then its emitter ``j`` within the
        lamp by power (``p_j / pi_s``), so a ray's ``A_j / p_ij`` is ``A_j /
        p_j`` times ``pi_s / p_is``. ``p_is >= beta pi_s > 0`` wherever the
        lamp has power, so the estimate stays unbiased whatever the probes
        saw; they only move the rays toward the lamps a patch sees (in a scene
        of several rooms, its own room's). One lamp, or more than
        :data:`MAX_LAMPS`: the choice by power alone (``p_is = pi_s``)."""
        if self.shape_cdf is not None or not self.count:
            return
        count, lamps = self.atlas.count, self.lamps
        if lamps == 1 or lamps > MAX_LAMPS:
            self.shape_cdf = self.shape_ratio = ()
            return
        lanes = count * lamps * PROBES
        lane = dr.arange(mi.UInt32, lanes)
        patch, lamp = lane // (lamps * PROBES), (lane // PROBES) % lamps
        rng = lane_streams(mi.Float(0.5), lanes)
        k = self._emitter_in(lamp, clamp_unit(rng.next_float32()))
        gv = self._geometry(patch, dr.gather(mi.UInt32, self.emitters, k), rng)
        g = np.asarray(gv, np.float64).reshape(count, lamps, PROBES).mean(axis=2)
        share = np.asarray(self.lamp_share, np.float64)
        seen = g * share[None, :]
        total = seen.sum(axis=1, keepdims=True)
        q = np.where(total > 0, seen / np.where(total > 0, total, 1.0), share[None, :])
        p = (1 - DEFENSIVE) * q + DEFENSIVE * share[None, :]
        p /= p.sum(axis=1, keepdims=True)
        cdf = np.cumsum(p, axis=1)
        cdf[:, -1] = 1.0
        self.shape_cdf = mi.Float(cdf.ravel().astype(np.float32))
        self.shape_ratio = mi.Float((share[None, :] / p).ravel().astype(np.float32))
        dr.eval(self.shape_cdf, self.shape_ratio)

    def _emitter_in(self, lamp: mi.UInt32, u: mi.Float) -> mi.UInt32:
        """The emitter (an index into ``emitters``) of ``lamp`` at ``u`` in [0, 1), by power within the lamp."""
        lo, hi = dr.gather(mi.Float, self.lamp_lo, lamp), dr.gather(mi.Float, self.lamp_hi, lamp)
        pick = lo + u * (hi - lo)
        k = dr.binary_search(0, self.count - 1, lambda m: dr.gather(mi.Float, self.cdf, m) <= pick)
        first, last = dr.gather(mi.UInt32, self.lamp_first, lamp), dr.gather(mi.UInt32, self.lamp_last, lamp)
        return mi.UInt32(dr.clip(k, first, last))  # (rounding at the lamp's ends)

    def _geometry(self, patch: mi.UInt32, j: mi.UInt32, rng) -> mi.Float:
        """``G V`` of a uniform point of ``patch`` and one of patch ``j`` (``rng``'s next four values;
        ``V``: the ray's first hit lies at the lamp's point)."""
        atlas = self.atlas
        x, n_x = atlas.sample(patch, mi.Point2f(rng.next_float32(), rng.next_float32()))
        y, n_y = atlas.sample(j, mi.Point2f(rng.next_float32(), rng.next_float32()))
        d = y - x
        r2 = dr.squared_norm(d)
        inv_r = dr.rsqrt(dr.maximum(r2, 1e-30))
        cos_x = dr.maximum(dr.dot(n_x, d) * inv_r, 0.0)
        cos_y = dr.maximum(-dr.dot(n_y, d) * inv_r, 0.0)
        sees = (cos_x > 0) & (cos_y > 0) & (patch != j) & (r2 > 0)
        # Visible where the ray's first hit is the lamp's point itself (within a few offsets): a shadow ray
        # that grazes a closed room's wall and slips through the crack where two of its faces meet would
        # pass a ray_test up to the lamp and bring a lamp of another room in.
        o = x + n_x * self.offset
        to = y - o
        dist = dr.norm(to)
        ray = mi.Ray3f(o, to / dr.maximum(dist, 1e-30))
        ray.maxt = dist + 4 * self.offset
        pi = self.scene.ray_intersect_preliminary(ray, active=sees)
        sees &= pi.is_valid() & (dr.abs(pi.t - dist) <= 4 * self.offset + 1e-4 * dist)
        return dr.select(sees, cos_x * cos_y / dr.maximum(r2, 1e-30), 0.0)

    def _rays(self, seed: mi.Float):
        """``(j, A_j G V / (pi p_ij k))`` per lane (``k`` lanes a patch): its emitter and the
        shadow ray's weight (:meth:`lamp_choice`)."""
        self.lamp_choice()
        rng = lane_streams(seed, dr.width(self.index))
        if isinstance(self.shape_cdf, mi.Float):
            lamps = self.lamps
            row = self.index * lamps
            u = clamp_unit(rng.next_float32())
            lamp = dr.binary_search(0, lamps - 1, lambda m: dr.gather(mi.Float, self.shape_cdf, row + m) <= u)
            lamp = mi.UInt32(dr.minimum(lamp, lamps - 1))
            k = self._emitter_in(lamp, clamp_unit(rng.next_float32()))
            ratio = dr.gather(mi.Float, self.shape_ratio, row + lamp)
        else:
            pick = clamp_unit(rng.next_float32())
            k = dr.binary_search(0, self.count - 1, lambda m: dr.gather(mi.Float, self.cdf, m) <= pick)
            k = mi.UInt32(dr.minimum(k, self.count - 1))
            ratio = 1.0
        j = dr.gather(mi.UInt32, self.emitters, k)
        gv = self._geometry(self.index, j, rng)
        area_over_p = dr.gather(mi.Float, self.area_over_p, k) * ratio / self.rays
        return j, area_over_p * gv * dr.inv_pi
