"""The radiance-proportional shooting operator (the paper's second
randomization; docs/design.md section 5), a
:class:`~si_mitsuba.transport.operators.protocol.TransportOperator`.

One step picks a *shooter* patch ``j`` with probability proportional to
``w_j = lum(L_j) A_j`` of the current iterate ``L`` (``mi.luminance`` of
the RGB radiance; every layer of a twosided shape is a patch of its own), a
uniform point ``y`` on it (``atlas.sample``, whose normal is that of the
shooter's side), and for every patch ``i`` a uniform point ``x_i``; one shadow
ray per patch decides ``V(x_i, y)``, and

    (T* L)_i = rho_i / pi * W * L_j / lum(L_j) * G(x_i, y) V(x_i, y),
    W = sum_k w_k,   G = cos_i^+ cos_y^+ / max(r^2, r_min^2).

With the unbounded ``G`` its mean is ``rho_i sum_j F_ij L_j``:
``P(j) = w_j / W`` and the density ``1 / A_j`` of ``y`` cancel against
``W / lum(L_j)`` and leave ``L_j`` times the point-to-patch integral of
``G V / pi``, which the uniform ``x_i`` averages over patch ``i``. The
operator depends on ``L``, so successive operators are not independent.
Patches that face away (``cos <= 0`` on either end) receive nothing; so does
the shooter itself (``i == j``: a flat patch does not see itself).

The bound of ``G``. ``G`` is singular as ``r = |x_i - y| -> 0`` (patches
meeting at an edge or a corner); the form factor stays finite but the
estimator's variance does not (near an edge ``G^2`` is not integrable). The
distance is therefore clamped, ``r^2 >= r_min^2 = c (A_i + A_j) / 2`` with
``c = bound`` (default ``DEFAULT_BOUND``): ``G`` only shrinks, and only for
pairs closer than about a patch size, so the bias is an energy *loss* that
shrinks with the patch size, O(h / size of the face) per bounce, amplified
by ``1 / (1 - rho)`` in a closed scene (a loss ``d`` per bounce makes the
furnace's ``Le / (1 - rho)`` into ``Le / (1 - rho (1 - d))``). The loss
shrinks like ``sqrt(c) h`` (``h`` the patch size); :func:`bound_loss`
measures it per bounce on the same draws with and without the bound
(``benchmarks/bench_shooting.py --only bound``). The default
``DEFAULT_BOUND`` keeps the bias below the noise of practical runs at
rho <= 0.9; larger ``c`` trades bias for variance (the variance stays
finite but heavy-tailed: single patches can reach many thousand times their
mean in one step).

Sampler values per step (``values_per_step = 4``): ``next_1d`` the shooter
(inverse CDF over the prefix sum of ``w``, by ``dr.binary_search`` on the
device: no host sync), ``next_2d`` the point ``y`` on it, ``next_1d`` a seed
``s`` for the points ``x_i``: patch ``i`` takes its ``x_i`` (and, with an
environment emitter, its gather direction) from Dr.Jit's PCG32 with state
``floor(s 2^32)`` on stream ``i``. The randomization point of the studied
sequence thus stays four-dimensional; a generator with fewer than 32 bits
per value (``rand``: 15) gives correspondingly fewer distinct seeds.

The environment. Lines of the directions operator gather an environment
emitter where they leave the scene; a shooter cannot be at infinity, so a
shooting step gathers it instead, unbiasedly: one cosine-distributed
direction per patch from ``x_i`` (PCG32 stream ``i``, two more values) and a
shadow ray to infinity, adding ``rho_i L_env(w) V`` (the cosine density
``cos / pi`` cancels). Point, spot and directional emitters are in
``atlas.emission`` (first shot), the same in every strategy.

A step whose iterate carries no energy (``W = 0``: all black, or an atlas
without emission) returns zero transport (plus the environment) without
dividing by zero.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_float
from ...errors import TransportError
from ..environment import environment_radiance
from .directions import clamp_unit
from .protocol import lane_streams

# c of r_min^2 = c (A_i + A_j) / 2 (see "The bound of G" above).
DEFAULT_BOUND = 0.01


class Shooting:
    """The radiance-proportional shooting operator ``T*`` of one scene and
    patch atlas (the protocol:
    :class:`~si_mitsuba.transport.operators.protocol.TransportOperator`; its state is
    the patches). ``bound``: the ``c`` of the distance clamp (``> 0``; see
    the module docstring)."""

    values_per_step = 4
    pairs = False
    bundles = None

    def __init__(self, scene: mi.Scene, atlas, bound: float = DEFAULT_BOUND):
        bound = check_float(bound, "parameter bound (the G clamp r^2 >= bound * area)", 0.0, lo_open=True)
        # The scene through the atlas's link (lines.SceneLink), its extent the atlas's.
        self.link, self.atlas, self.bound = atlas.link, atlas, bound
        self.offset = atlas.extent.offset
        self.environment = self.link.scene.environment()
        self.index = dr.arange(mi.UInt32, atlas.count)
        self.half_area = 0.5 * bound * atlas.area
        dr.eval(self.index, self.half_area)

    @property
    def scene(self) -> mi.Scene:
        return self.link.scene

    def emission(self) -> mi.Color3f:
        return self.atlas.emission

    # ------------------------------------------------------------ the step
    def draw(self, sampler: mi.Sampler):
        """One step's values: the shooter's value, y's point, the seed of
        the x_i, made opaque so the compiled kernels are reused."""
        u0 = mi.Float(sampler.next_1d())
        uy = mi.Point2f(sampler.next_2d())
        us = mi.Float(sampler.next_1d())
        sampler.schedule_state()
        dr.make_opaque(u0, uy, us)
        return clamp_unit(u0), clamp_unit(uy), us

    def choose(self, L: mi.Color3f, u0: mi.Float):
        """The shooter ``j`` (inverse CDF over ``w = lum(L) A``) and the total
        weight ``W``."""
        w = mi.Float64(dr.maximum(mi.luminance(L), 0.0) * self.atlas.area)
        cdf = dr.prefix_sum(w) + w  # inclusive, float64
        total = dr.gather(mi.Float64, cdf, mi.UInt32(self.atlas.count - 1))
        target = mi.Float64(u0) * total
        # First j with cdf[j] > target: w_j > 0 there whenever W > 0.
        j = dr.binary_search(0, self.atlas.count - 1, lambda k: dr.gather(mi.Float64, cdf, k) <= target)
        return mi.UInt32(j), total

    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        atlas = self.atlas
        u0, uy, us = self.draw(sampler)
        if atlas.count == 0:  # nothing reflects or emits: nothing to carry
            return dr.zeros(mi.Color3f, 0)
        j, total = self.choose(L, u0)

        # ------------------------------------------------------------ the shooter and its point y
        y, n_y = atlas.sample(j, uy)
        L_j = dr.gather(mi.Color3f, L, j)
        lum_j = mi.luminance(L_j)
        ok = (total > 0) & (lum_j > 0)
        power = dr.select(ok, mi.Float(total) / dr.select(ok, lum_j, 1.0), 0.0) * L_j
        A_j = dr.gather(mi.Float, atlas.area, j)

        # ------------------------------------------------------------ a point x_i on every patch
        rng = lane_streams(us, atlas.count)
        ux = mi.Point2f(rng.next_float32(), rng.next_float32())
        x, n_x = atlas.sample(self.index, ux)

        # ------------------------------------------------------------ bounded G and visibility
        d = y - x
        r2 = dr.squared_norm(d)
        inv_r = dr.rsqrt(dr.maximum(r2, 1e-30))
        cos_x = dr.maximum(dr.dot(n_x, d) * inv_r, 0.0)
        cos_y = dr.maximum(-dr.dot(n_y, d) * inv_r, 0.0)
        r2_min = self.half_area + 0.5 * self.bound * A_j
        G = cos_x * cos_y / dr.maximum(r2, r2_min)
        sees = (G > 0) & (self.index != j)
        o = x + n_x * self.offset
        to = (y + n_y * self.offset) - o
        dist = dr.norm(to)
        ray = mi.Ray3f(o, to / dr.maximum(dist, 1e-30))
        ray.maxt = dr.maximum(dist - self.offset, 0.0)
        sees &= ~self.scene.ray_test(ray, sees)
        result = dr.select(sees, atlas.rho * (dr.inv_pi * G) * power, 0.0)

        if self.environment is not None:
            result += self.gather_environment(x, n_x, mi.Point2f(rng.next_float32(), rng.next_float32()))
        return mi.Color3f(result)

    def gather_environment(self, x: mi.Point3f, n_x: mi.Vector3f, u: mi.Point2f) -> mi.Color3f:
        """``rho_i L_env(w) V``: one cosine-distributed direction per patch."""
        w = mi.Frame3f(n_x).to_world(mi.warp.square_to_cosine_hemisphere(clamp_unit(u)))
        ray = mi.Ray3f(x + n_x * self.offset, w)
        free = ~self.scene.ray_test(ray)
        return dr.select(free, self.atlas.rho * environment_radiance(self.environment, w, free), 0.0)


def bound_loss(scene, atlas, bounds, steps: int, make_sampler):
    """Per-bounce loss of each G bound against the (practically) unbounded
    G on the same draws: uniform radiance L = 1, so the unbounded operator's
    area mean is rho times a factor of mean 1 in a closed scene.
    ``make_sampler()`` gives a freshly seeded transport sampler (the same
    sequence for every bound). Returns the unbounded mean factor and, per
    bound, the mean loss and its standard error."""
    rho = np.asarray(atlas.rho[0], dtype=np.float64)
    if np.any(rho <= 0):
        raise TransportError("atlas: bound_loss needs every patch to reflect (rho > 0)")
    L = mi.Color3f(dr.full(mi.Float, 1.0, atlas.count))
    dr.eval(L)
    a = atlas.area64
    factors = np.zeros((steps, 1 + len(bounds)))
    for n, c in enumerate((1e-12, *bounds)):
        op, s = Shooting(scene, atlas, bound=c), make_sampler()
        for k in range(steps):
            factors[k, n] = (np.asarray(op.apply(L, s)[0]) / rho * a).sum() / a.sum()
            s.advance()
    loss = factors[:, :1] - factors[:, 1:]
    return factors[:, 0].mean(), loss.mean(axis=0), loss.std(axis=0) / np.sqrt(steps)


# ------------------------------------------------------------ stiffness
# Rays of the contraction estimate, and their fixed seed (never the transport's sampler).
CONTRACTION_RAYS = 4096
_CONTRACTION_SEED = 0x57
# Above this contraction shooting is warned against (StiffnessWarning): light then survives more than
# 1 / (1 - 0.95) = 20 bounces on average, and the shooter's radiance-proportional choice compounds its
# random gains over that many steps of the iterate.
STIFF_CONTRACTION = 0.95


def contraction(scene: mi.Scene, atlas, rays: int = CONTRACTION_RAYS) -> float:
    """An estimate of the transport's contraction ``|T 1|`` per unit area:
    the area-weighted mean over the patches of ``rho_i`` (the largest
    channel) times the share of cosine-distributed rays from patch ``i`` that
    arrive on a patch. ``rays`` rays, their origins stratified by area and
    their points and directions from a fixed internal seed, so the estimate
    is deterministic. A closed furnace of reflectance rho gives rho; an open
    scene less, by the light it lets out."""
    if atlas.count == 0:
        return 0.0
    rho = atlas.to_numpy(atlas.rho).max(axis=1)
    cdf = np.cumsum(atlas.area64) / atlas.area64.sum()
    patch = np.minimum(np.searchsorted(cdf, (np.arange(rays) + 0.5) / rays, side="right"), atlas.count - 1)
    rng = mi.PCG32(size=rays, initstate=_CONTRACTION_SEED)
    u_point = mi.Point2f(rng.next_float32(), rng.next_float32())
    _, arrives = atlas.cosine_landing(
        mi.UInt32(patch.astype(np.uint32)), u_point, mi.Point2f(rng.next_float32(), rng.next_float32())
    )
    return float(np.mean(rho[patch] * np.asarray(arrives, dtype=np.float64)))
