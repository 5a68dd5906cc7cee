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
(:func:`rays_per_patch`), each: ``j in e`` with probability ``p_j = w_j / W``, ``w_j = A_j sum_c Le_jc`` (fixed per
operator: a change of the emission makes the operator anew), ``x`` uniform
on patch ``i``, ``y`` uniform on patch ``j``,

    S_i = rho_i L_j A_j G(x, y) V(x, y) / (pi p_j k),   G = cos_x^+ cos_y^+ / r^2,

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
read backwards: each of patch ``i``'s rays adds ``rho_i mu_i A_j G V / (pi p_j
k)`` to the patch ``j`` it chose. So the lamp's adjoint gathers a loss on the
patches from every patch's ray each step.

Values per step: the wrapped operator's, then one (the seed of the rays'
PCG32 streams, :func:`~.protocol.lane_streams`, one lane a ray). What it
leaves out: ``p_j`` is the same for every patch, so a patch whose view of
some lamps is blocked (a scene of several rooms) spends its rays on them in
proportion to their power; the
control variate (refused), delta and glossy surfaces (the shadow rays stop
at them: refused), media (refused), the direct part of the ``smooth``
display (``pairs`` is False: refused by the settings).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ...errors import TransportError
from .directions import RandomDirections, clamp_unit
from .protocol import lane_streams

RAY_SHARE = 1 / 16
"""The shadow rays of a step, :func:`rays_per_patch`, as a share of the
step's lines: ``k`` rays a patch, ``k = max(1, round(RAY_SHARE N_lines /
P))``. One ray a patch is noisier than the lines where a step's lines are
many per patch (each patch then meets the lamp along many lines); ``k``
rays keep the shot's noise below the lines' at a fixed share of a step's
cost."""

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
        """The wrapped operator's values, then the seed of the shadow rays' streams."""
        point = self.inner.draw(sampler)
        return point if not self.count else (point, self._seed(sampler))

    @staticmethod
    def _seed(sampler: mi.Sampler) -> mi.Float:
        u = mi.Float(sampler.next_1d())
        sampler.schedule_state()
        dr.make_opaque(u)
        return u

    # ------------------------------------------------------------ the step
    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        inner = self.inner
        if not self.count:
            return inner.apply(L, sampler)
        lines = inner.bundle(*inner.draw(sampler))
        out = inner.gain * inner.flux(L * self.keep, *lines)
        j, weight = self._rays(self._seed(sampler))
        shot = weight * dr.gather(mi.Color3f, L, j)
        if self.rays > 1:
            shot = dr.block_sum(shot, self.rays)
        return out + self.atlas.rho * shot

    def apply_transposed(self, mu: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        """``(T*)^T mu`` of one step (module docstring), without the environment's light."""
        inner = self.inner
        if not self.count:
            return inner.apply_transposed(mu, sampler)
        lines = inner.bundle(*inner.draw(sampler))
        out = inner.transposed_flux(inner.gain * mu, *lines) * self.keep
        j, weight = self._rays(self._seed(sampler))
        source = self.atlas.rho * mu
        if self.rays > 1:
            source = dr.gather(mi.Color3f, source, self.index)
        dr.scatter_reduce(dr.ReduceOp.Add, out, weight * source, j)
        return out

    def _rays(self, seed: mi.Float):
        """``(j, A_j G V / (pi p_j k))`` per lane (``k`` lanes a patch): its emitter and the
        shadow ray's weight (``V``: the ray's first hit lies at the lamp's point)."""
        atlas = self.atlas
        rng = lane_streams(seed, dr.width(self.index))
        pick = clamp_unit(rng.next_float32())
        k = dr.binary_search(0, self.count - 1, lambda m: dr.gather(mi.Float, self.cdf, m) <= pick)
        k = mi.UInt32(dr.minimum(k, self.count - 1))
        j = dr.gather(mi.UInt32, self.emitters, k)
        x, n_x = atlas.sample(self.index, mi.Point2f(rng.next_float32(), rng.next_float32()))
        y, n_y = atlas.sample(j, mi.Point2f(rng.next_float32(), rng.next_float32()))
        d = y - x
        r2 = dr.squared_norm(d)
        inv_r = dr.rsqrt(dr.maximum(r2, 1e-30))
        cos_x = dr.maximum(dr.dot(n_x, d) * inv_r, 0.0)
        cos_y = dr.maximum(-dr.dot(n_y, d) * inv_r, 0.0)
        sees = (cos_x > 0) & (cos_y > 0) & (self.index != j) & (r2 > 0)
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
        area_over_p = dr.gather(mi.Float, self.area_over_p, k) / self.rays
        weight = dr.select(sees, area_over_p * cos_x * cos_y / dr.maximum(r2, 1e-30) * dr.inv_pi, 0.0)
        return j, weight
