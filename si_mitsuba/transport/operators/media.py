"""Participating media: the volume transfer operator, coupled with the
patches (docs/design.md section 5, the paper's Fig. 7), a
:class:`~si_mitsuba.transport.operators.protocol.TransportOperator`, and the view and
the transmittance of its solution.

**Volume elements** (:mod:`si_mitsuba.transport.media.volume`): the one medium
of the scene on a grid of cubic voxels of size ``h``, each with
``sigma_t``, ``albedo`` and the radiance ``S_v`` it scatters: one value for
an isotropic phase function, ``K = 6 n^2`` direction bins for a
Henyey-Greenstein one (:mod:`si_mitsuba.transport.media.phase`; ``S_v[k]`` is what
it scatters into the directions of bin ``k``).

**The coupled state.** Patches and voxels are one array ``[L_patches,
S_voxels]`` (``P + V K`` entries, a voxel's bins together), emission
``[Le + first shot, first shot]`` (below), so that ``StochasticIteration``
runs it unchanged: ``L_m = Le + T* L_{m-1}``.

**The operator** (``MediaTransport``) replaces the surface operator in a
scene with a medium: it carries light between patches, between patches and
voxels and between voxels. Per step it draws ``D = media_directions`` axes
(``axis_set(D)`` under one random rotation, and one grid offset, from the
nested sampler, by ``RandomDirections.draw``) and casts for each axis ``w``
two bundles, along ``w`` and ``-w``, of ``N x N`` jittered parallel lines
over the scene's bounding sphere (``N`` so that the line spacing is at most
the voxel size). A line carries the radiance ``I`` it picked up from the
patch (or environment) behind it. On a segment inside the medium it steps
from voxel face to voxel face (the 3D DDA of
:class:`~si_mitsuba.transport.media.volume.VolumeElements`), so every step lies in
one voxel and its optical depth is exact for the voxels'
piecewise-constant ``sigma_t``. On a step of length ``l`` in voxel ``v``,
with ``tau = sigma_t l`` and ``a = 1 - exp(-tau)``, the radiance along the
step is ``I(s) = I e^{-sigma s} + S_v (1 - e^{-sigma s})``, so the light the
step collides with is

    C = int sigma_t I(s) ds = I a + S_v (tau - a),

and ``I <- I (1 - a) + S_v a`` leaves the step (``S_v a``: the voxel's
emission into the line; with bins, ``S_v`` is the voxel's bin holding the
line's direction, and ``C`` is charged to that bin of incidence). At a hit
the line delivers ``I dA`` to the patch it arrives on and restarts with that
patch's radiance on the side ahead.

**Normalisation.** Isotropic scattering: the source of the transport
equation is ``sigma_t S(x)`` with ``S(x) = albedo / (4 pi) int L(x, w) dw``;
averaged over the voxel with weight ``sigma_t`` (the collisions),
``S_v = albedo int_V int_4pi sigma_t L dw dx / (4 pi int_V sigma_t dx)``.
Jittered parallel lines of cell area ``dA`` integrate any ``f``:
``E[sum_lines dA int f ds] = int f dx``; the ``2D`` line directions are each
uniform on the sphere, so ``(4 pi / 2D) sum_dirs`` estimates
``int_4pi dw``. The same lines also estimate the denominator:
``4 pi int_V sigma_t dx ~ (4 pi / 2D) sum_dirs sum_lines dA tau``. Hence

    (T* S)_v = albedo_v * sum C dA / sum tau dA     (over the step's lines)

and with Henyey-Greenstein bins ``(T* S)_v[j] = albedo_v 4 pi sum_k C_k
Q[k, j] / sum tau dA``, ``C_k`` the collided light of the lines in bin
``k`` and ``Q`` the bin-averaged phase function (isotropic: ``Q = 1 /
(4 pi)``, the formula above)
(a ratio estimator: its denominator needs no voxel volume, so voxels cut by
curved boundaries are right, and a uniform field ``L = S = c`` gives exactly
``albedo c`` when isotropic, and in expectation over the rotation with
bins; the price is a bias of order 1 / (lines per voxel and step),
which the tests bound). A voxel no line met this step, or with
``sigma_t = 0``, scatters nothing in it. Patches: ``(T* L)_i = 2 rho_i Phi_i
/ (D A_i)``, exactly as the surface operator (``Phi_i`` summed over both
senses of the ``D`` axes).

Where the medium is (:mod:`si_mitsuba.transport.media.volume`): a line segment
between two consecutive hits is in the medium when the side of the first
hit facing it carries the medium, or, where that hit names no medium on
either side (no medium transition, as Mitsuba's ``is_medium_transition``:
a diffuse object standing in the fog without naming it), when the segment
before it was (``volpath``'s rays keep their medium there); lines cross
index-matched boundaries unchanged (:meth:`MediaTransport.crossing`).

**Delta emitters** (point, spot, the directional sun) no line can hit
enter as first-shot emission (``si_mitsuba.transport.atlas.first_shot``): their
light reflected once by the patches and scattered once by the voxels, each
by shadow rays through the voxels' transmittance (``MediaTransport.
transmittance``: index-matched boundaries are crossed, opaque surfaces
block). The view (``view_radiance``) takes a Henyey-Greenstein voxel's first
shot in the exact view direction rather than its bin's average, so a lobe
narrower than a bin (the sun seen through a thin cloud) keeps its peak.

Usage::

    atlas = build_atlas(scene, patches=4096, first_shot=False)
    volume = VolumeElements(scene, resolution=32)
    op = MediaTransport(scene, atlas, volume, directions=128)
    it = StochasticIteration(op.emission())
    it.step(op, sampler, 90)
    image_values = view_radiance(op, it.mean32(), camera_rays)

(or all of it from the integrator's settings:
:func:`~si_mitsuba.transport.operators.build.make_transport`).

What it leaves out (beside what the volume elements leave out): a medium
around the sensor or the whole scene, angular detail finer than a bin in
the multiply scattered light and volume emission. The lines cover the
scene's bounding sphere at the voxel spacing, so a small cloud in a large
scene pays for many empty lines.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int
from ...errors import MediaError
from ..atlas.first_shot import first_shot_irradiance, first_shot_voxels, reflected_first_shot
from ..environment import environment_radiance
from ..lines import ShapeSlots, walk_lines
from ..media.phase import hg
from ..media.volume import DEFAULT_MAX_BYTES, VolumeElements, first_transition, medium_sides, state_bytes
from .directions import RandomDirections

__all__ = ["DEFAULT_MEDIA_DIRECTIONS", "MediaError", "MediaTransport", "view_radiance"]

DEFAULT_MEDIA_DIRECTIONS = 128

# Bytes per line of a step's bundle: origin, direction, mask, carried
# radiance, distance, walk state (float32 words, rounded up).
_BYTES_PER_LINE = 4 * 16

# Below this optical thickness 1 - exp(-tau) is taken from its series:
# float32 cancellation would otherwise lose the collisions of thin steps.
_SERIES_TAU = 1e-3


class MediaTransport:
    """The coupled patch and volume operator (module docstring; the protocol:
    :class:`~si_mitsuba.transport.operators.protocol.TransportOperator`). Its state has
    ``P + V K`` entries: the patches, then every voxel's ``K`` direction
    bins, bin fastest (``K = 1`` when isotropic). ``lines``: ``N`` of the
    bundles (default: the line spacing at most the voxel size);
    ``directions``: ``D`` axes per step; a step whose lines would not fit in
    ``max_bytes`` is refused before tracing."""

    def __init__(
        self,
        scene: mi.Scene,
        atlas,
        volume: VolumeElements,
        lines: int | None = None,
        directions: int = DEFAULT_MEDIA_DIRECTIONS,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ):
        self.directions = check_int(directions, "parameter media_directions", 1, error=MediaError)
        # The scene through the atlas's link (lines.SceneLink).
        self.link, self.atlas, self.volume = atlas.link, atlas, volume
        self.phase = volume.phase
        # The surface operator's draw, sphere and gain, for the same D axes;
        # by default the line spacing is at most the voxel size.
        if lines is None:
            lines = int(math.ceil(2 * atlas.extent.radius / float(volume.cell[0])))
        self.surface = RandomDirections(scene, atlas, lines, self.directions, "jitter")
        self.lines = self.surface.lines
        size = self.lines_per_step * _BYTES_PER_LINE + state_bytes(volume.resolution, self.phase.count)
        if size > int(max_bytes):
            raise MediaError(
                f"medium '{volume.name}': {self.lines_per_step} lines per step "
                f"(2 x media_directions {self.directions} x {self.lines}^2) need about "
                f"{size / 2**20:.0f} MiB, more than the limit (max_bytes) of "
                f"{int(max_bytes) / 2**20:.0f} MiB; lower media_directions or lines"
            )
        self.cell_area = self.surface.cell_area
        self.patches = atlas.count
        self._emission = None
        self._lights = []

        # Which side of each shape lies in the medium (interior, exterior)
        # and whether lines pass it (an index-matched boundary).
        self._inside_table = medium_sides(scene)
        self._slots = ShapeSlots(scene)  # (the table above is indexed by shape, as every hit reads it)

    # ------------------------------------------------------------ the protocol
    pairs = False
    bundles = None  # its lines follow the voxel size, not the pace rule

    @property
    def scene(self) -> mi.Scene:
        return self.link.scene

    @property
    def lines_per_step(self) -> int:
        return 2 * self.directions * self.lines * self.lines

    @property
    def values_per_step(self) -> int:
        return self.surface.values_per_step

    @property
    def state_size(self) -> int:
        """Entries of the coupled state: ``P + V K``."""
        return self.patches + self.volume.count * self.phase.count

    def emission(self) -> mi.Color3f:
        """The patches' ``Le`` plus the first-shot light of delta emitters
        reflected by them, then the first-shot light the voxels scatter, both
        through the medium's transmittance (:mod:`si_mitsuba.transport.atlas.first_shot`)."""
        if self._emission is None:
            le = self.atlas.to_numpy(self.atlas.emission_area).reshape(-1, 3)[: self.patches]
            e_fs = first_shot_irradiance(self.scene, self.atlas, transmittance=self.transmittance)
            if e_fs is not None:
                le = le + reflected_first_shot(self.atlas.to_numpy(self.atlas.rho), e_fs)
            s_fs, lights = first_shot_voxels(self.scene, self.volume, self.transmittance)
            if s_fs is None:
                s_fs = np.zeros((self.volume.count * self.phase.count, 3))
            full = np.concatenate([le, s_fs.reshape(-1, 3)]).astype(np.float32)
            self._emission = mi.Color3f(full.T)
            if not self.phase.isotropic:
                # The view evaluates the first shot in the exact direction.
                self._lights = [
                    (mi.Color3f(a.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32))) for a, d in lights
                ]
            dr.eval(self._emission, self._lights)
        return self._emission

    def coarse(self, directions: int) -> MediaTransport:
        """The same operator with ``directions`` axes per step instead of
        ``D`` (the same lines per axis, voxels, patches and emission): a step
        of it costs about ``directions / D`` of one of this operator's and
        has the same conditional mean, with more noise. The coarse start's
        (:func:`~si_mitsuba.transport.iteration.start.coarse_start`)."""
        twin = MediaTransport(self.scene, self.atlas, self.volume, lines=self.lines, directions=directions)
        twin._emission, twin._lights = self.emission(), self._lights
        return twin

    def draw(self, sampler: mi.Sampler):
        """The rotated axes and the grid offset: the surface operator's draw."""
        return self.surface.draw(sampler)

    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        return self.transport(L, *self.draw(sampler))

    # ------------------------------------------------------------ the view
    def scattered_towards(self, L: mi.Color3f, v: mi.UInt32, w: mi.Vector3f, active) -> mi.Color3f:
        """The radiance voxel ``v`` scatters along ``w`` in the solution ``L``,
        as the view shows it: with direction bins, the bins' values
        interpolated bilinearly between the centres of the four around ``w``
        (``PhaseKernel.corners``: no seams at the bins' edges in the image;
        the transport itself keeps them piecewise constant); for a
        Henyey-Greenstein medium lit by delta emitters the first shot's share
        is replaced by its exact value in the direction ``w`` (a lobe
        narrower than a bin stays sharp in the image)."""
        S = dr.zeros(mi.Color3f, dr.width(v))
        base = self.patches + v * self.phase.count
        for bin_, weight in self.phase.corners(w):
            value = dr.gather(mi.Color3f, L, base + bin_, active)
            if self._lights:
                value -= dr.gather(mi.Color3f, self._emission, base + bin_, active)
            S += weight * value
        if self._lights:
            for strength, direction in self._lights:
                cos = dr.dot(dr.gather(mi.Vector3f, direction, v, active), w)
                S += dr.gather(mi.Color3f, strength, v, active) * hg(self.phase.g, cos)
        return S

    # ------------------------------------------------------------ the step
    def bundle(self, dirs: mi.Vector3f, jitter: mi.Point2f):
        """The ``2 D N^2`` lines: the surface operator's bundles along ``w``,
        then along ``-w``."""
        o, w, active = self.surface.bundle(dirs, jitter)
        o2, w2, _ = self.surface.bundle(-dirs, jitter)
        cat = lambda a, b, t: t(*[dr.concat([a[k], b[k]]) for k in range(3)])
        return cat(o, o2, mi.Point3f), cat(w, w2, mi.Vector3f), dr.concat([active, active])

    def transport(self, L: mi.Color3f, dirs: mi.Vector3f, jitter: mi.Point2f) -> mi.Color3f:
        """``T* L`` for one step's drawn axes ``dirs`` and grid offset ``jitter``."""
        P = self.patches
        o, w, active = self.bundle(dirs, jitter)
        phi, collided, depth = self.flux(L, o, w, active)
        out = dr.zeros(mi.Color3f, self.state_size)
        if P:
            dr.scatter(out, self.surface.gain * phi, dr.arange(mi.UInt32, P))
        S = self.phase.contract(collided, depth, self.volume.albedo)
        dr.scatter(out, S, P + dr.arange(mi.UInt32, self.volume.count * self.phase.count))
        return out

    def flux(self, L, o, w, active):
        """``Phi`` per patch, and the voxels' collided light ``sum C dA`` per
        bin of incidence (``V K`` entries) and optical depth ``sum tau dA``
        (``V``) along the lines. The walk records nothing for AD, whoever
        calls it (as ``RandomDirections``' flux: the operator is never
        differentiated)."""
        with dr.suspend_grad():
            return self._walked_flux(L, o, w, active)

    def _walked_flux(self, L, o, w, active):
        """:meth:`flux`'s walk, AD suspended by the caller."""
        atlas, vol, dA = self.atlas, self.volume, self.cell_area
        P, K = self.patches, self.phase.count
        phi = dr.zeros(mi.Color3f, max(P, 1))
        collided = dr.zeros(mi.Color3f, vol.count * K)
        depth = dr.zeros(mi.Float, vol.count)
        env = self.surface.environment
        # The bin of each line's direction: where it reads the voxels' light
        # and charges what it collides with.
        bin_ = self.phase.index(w)

        def march(o, w, t0, t1, I, active):
            return _march(vol, L, P, K, bin_, o, w, t0, t1, I, active, dA, collided, depth)

        def visit(ray, pi, hit, state):
            t_prev, inside, I = state
            t_hit = dr.dot(ray.o - o, w) + pi.t
            # ------------------------------------------------------------ the segment behind
            I = march(o, w, t_prev, t_hit, I, hit & inside)
            # ------------------------------------------------------------ deliver to the patch arrived on
            opaque, inside_ahead = self.crossing(pi, ray, hit, inside)
            arrive, arrive_ok, ahead, ahead_ok = (
                atlas.lookup_sides(pi, ray, opaque)
                if P
                else (mi.UInt32(0), mi.Bool(False), mi.UInt32(0), mi.Bool(False))
            )
            arrive_ok &= opaque
            ahead_ok &= opaque
            if P:
                dr.scatter_reduce(dr.ReduceOp.Add, phi, I * dA, arrive, arrive_ok)
            # ------------------------------------------------------------ restart from the side ahead
            I_ahead = dr.gather(mi.Color3f, L, ahead, ahead_ok) if P else mi.Color3f(0)
            I = dr.select(opaque, dr.select(ahead_ok, I_ahead, 0.0), I)
            t_prev = dr.select(hit, t_hit, t_prev)
            return t_prev, inside_ahead, I

        if env is not None:
            I0 = environment_radiance(env, -w, active)
        else:
            I0 = dr.zeros(mi.Color3f, dr.width(w))
        state = (
            mi.Float(0),  # distance of the last hit along the line
            mi.Bool(False),  # whether the segment ahead of it is in the medium
            mi.Color3f(I0),
        )  # the radiance the line carries
        walk_lines(self.scene, o, w, active, self.surface.eps, visit, state)
        return phi, collided, depth

    # ------------------------------------------------------------ surfaces on a line
    def crossing(self, pi: mi.PreliminaryIntersection3f, ray: mi.Ray3f, hit: mi.Bool, inside: mi.Bool):
        """``(opaque, inside_ahead)`` at the hits ``pi`` of lines along
        ``ray.d``: whether the surface hit stops the line (not an
        index-matched boundary), and whether the segment beyond it lies in
        the medium (``inside``, the segment's behind, where there is no hit
        or the surface names no medium on either side)."""
        sides = dr.gather(mi.Vector3u, self._inside_table, self._slots.of(pi, hit), hit)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.Minimal, hit)
        # The ray goes on to the normal's side: the shape's exterior.
        # A surface that names no medium on either side is no medium transition (Mitsuba's
        # is_medium_transition): the line keeps the medium it was in, as volpath's rays do.
        transition = (sides.x != 0) | (sides.y != 0)
        ahead = dr.select(hit & transition, dr.select(dr.dot(si.n, ray.d) > 0, sides.y, sides.x) != 0, inside)
        return hit & (sides.z == 0), ahead

    def starts_inside(self, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool) -> mi.Bool:
        """Whether the points ``o`` lie in the medium: the side of the first
        medium transition along ``w`` that the ray arrives on (surfaces that
        name no medium are passed: :func:`~si_mitsuba.transport.media.volume.first_transition`)."""
        found, inside, _, _ = first_transition(self.scene, self._inside_table, o, w, active, self.surface.eps)
        return found & inside

    def transmittance(self, o: mi.Point3f, w: mi.Vector3f, t_max: mi.Float, active=True):
        """``(T, in_medium)``: the transmittance of the medium (its voxels)
        along ``o + t w`` for ``t`` in [0, t_max] (0 where an opaque surface
        is in the way; index-matched boundaries are crossed), and whether
        ``o`` lies in the medium. The shadow rays of the first shot."""
        o, w, active, t_max = mi.Point3f(o), mi.Vector3f(w), mi.Bool(active), mi.Float(t_max)
        vol = self.volume
        inside0 = self.starts_inside(o, w, active)

        def visit(ray, pi, hit, state):
            t_prev, inside, alive, tr = state
            t_hit = dr.dot(ray.o - o, w) + pi.t
            # ------------------------------------------------------------ the segment behind, up to t_max
            # (past the last hit the segment is only finite for a finite t_max)
            t_end = dr.select(hit, dr.minimum(t_hit, t_max), t_max)
            along = alive & inside & (t_end > t_prev) & dr.isfinite(t_end)
            tr *= _march_transmittance(vol, o, w, t_prev, t_end, along)
            # ------------------------------------------------------------ the surface hit: opaque or a boundary
            hit &= t_hit < t_max
            opaque, inside = self.crossing(pi, ray, hit, inside)
            opaque &= alive
            tr = dr.select(opaque, 0.0, tr)
            alive &= hit & ~opaque
            return dr.select(hit, t_hit, t_prev), inside, alive, tr

        state = (
            mi.Float(0),  # distance of the last hit along the ray
            mi.Bool(inside0),  # whether the segment ahead of it is in the medium
            mi.Bool(active),  # no opaque surface met yet
            mi.Float(1),
        )  # transmittance from o
        _, _, _, tr = walk_lines(self.scene, o, w, active, self.surface.eps, visit, state)
        return tr, inside0


@dr.syntax
def _march(vol, L, P, K, bin_, o, w, t0, t1, I, active, dA, collided, depth):
    """Step the lines ``o + t w`` from ``t0`` to ``t1`` through the voxels,
    one voxel per step (:meth:`VolumeElements.cells`), attenuating and
    adding to the carried radiance ``I`` and accumulating each voxel's
    collided light (in the line's bin ``bin_``) and optical depth; returns
    ``I``."""
    t, t_end, cell, t_next, t_delta, step, active = vol.cells(o, w, t0, t1, active)
    # ------------------------------------------------------------ loop state
    t = mi.Float(t)  # where the line enters the current voxel
    cell = mi.Vector3i(cell)  # the current voxel
    t_next = mi.Vector3f(t_next)  # where it crosses each axis' next face
    I = mi.Color3f(I)  # radiance carried along the line
    active = mi.Bool(active)

    while active:
        te, v, cell, t_next, inside = vol.advance(t, t_end, cell, t_next, t_delta, step)
        l = te - t
        sigma = dr.gather(mi.Float, vol.sigma_t, v, active)
        S = dr.gather(mi.Color3f, L, P + v * K + bin_, active)
        tau = sigma * l
        a = _collision(tau)
        # The voxel's self-collision term tau - a, from its series for thin
        # steps as a is (float32 cancellation).
        b = dr.select(tau < _SERIES_TAU, 0.5 * tau * tau, tau - a)
        dr.scatter_reduce(dr.ReduceOp.Add, collided, (I * a + S * b) * dA, v * K + bin_, active)
        dr.scatter_reduce(dr.ReduceOp.Add, depth, tau * dA, v, active)
        I = dr.fma(S - I, a, I)
        t = te
        active = (t < t_end) & inside
    return I


def _collision(tau):
    """``1 - exp(-tau)``: the share of a step's light that collides; from
    its series below ``_SERIES_TAU`` (float32 cancellation would lose the
    collisions of thin steps)."""
    return dr.select(tau < _SERIES_TAU, tau * (1 - 0.5 * tau), 1 - dr.exp(-tau))


@dr.syntax
def _march_transmittance(vol, o, w, t0, t1, active):
    """The transmittance of the segment ``o + t w``, ``t`` in [t0, t1],
    through the voxels, one voxel per step."""
    t, t_end, cell, t_next, t_delta, step, active = vol.cells(o, w, t0, t1, active)
    # ------------------------------------------------------------ loop state
    t = mi.Float(t)  # where the ray enters the current voxel
    cell = mi.Vector3i(cell)  # the current voxel
    t_next = mi.Vector3f(t_next)  # where it crosses each axis' next face
    tr = mi.Float(1)  # transmittance from t0 to t
    active = mi.Bool(active)

    while active:
        te, v, cell, t_next, inside = vol.advance(t, t_end, cell, t_next, t_delta, step)
        tr *= 1 - _collision(dr.gather(mi.Float, vol.sigma_t, v, active) * (te - t))
        t = te
        active = (t < t_end) & inside
    return tr


@dr.syntax
def _march_in_scattered(vol, source, o, w, t0, t1, active):
    """``(radiance scattered towards the eye, transmittance)`` of the segment
    ``o + t w``, ``t`` in [t0, t1], one voxel per step; ``source(v,
    active)``: the radiance voxel ``v`` scatters towards the eye."""
    t, t_end, cell, t_next, t_delta, step, active = vol.cells(o, w, t0, t1, active)
    # ------------------------------------------------------------ loop state
    t = mi.Float(t)  # where the ray enters the current voxel
    cell = mi.Vector3i(cell)  # the current voxel
    t_next = mi.Vector3f(t_next)  # where it crosses each axis' next face
    radiance = dr.zeros(mi.Color3f)  # in-scattered light seen so far
    tr = mi.Float(1)  # transmittance from the eye to t
    active = mi.Bool(active)

    while active:
        te, v, cell, t_next, inside = vol.advance(t, t_end, cell, t_next, t_delta, step)
        a = _collision(dr.gather(mi.Float, vol.sigma_t, v, active) * (te - t))
        radiance += tr * a * source(v, active)
        tr *= 1 - a
        t = te
        active = (t < t_end) & inside
    return radiance, tr


def view_radiance(op: MediaTransport, L: mi.Color3f, ray: mi.Ray3f, active=True) -> mi.Color3f:
    """The radiance along camera rays from the coupled solution ``L``
    (``P + V K`` entries, e.g. the iteration's mean as float32): the medium's
    scattered light along the segments in front of the first opaque hit
    (index-matched boundaries are crossed), attenuated, then that hit's
    patch radiance (black where the side hit has no patch), or the
    environment where the ray leaves the scene."""
    atlas, vol, P = op.atlas, op.volume, op.patches
    environment = op.surface.environment
    o, w, active = mi.Point3f(ray.o), mi.Vector3f(ray.d), mi.Bool(active)

    # The light reaching the eye travels along -w.
    def source(v, on):
        return op.scattered_towards(L, v, -w, on)

    def visit(r, pi, hit, state):
        t_prev, inside, alive, radiance, tr = state
        t_hit = dr.dot(r.o - o, w) + pi.t
        # ------------------------------------------------------------ the segment behind
        seen, t_seg = _march_in_scattered(vol, source, o, w, t_prev, t_hit, alive & inside & hit & (t_hit > t_prev))
        radiance += tr * seen
        tr *= t_seg
        # ------------------------------------------------------------ the surface hit: opaque or a boundary
        opaque, inside = op.crossing(pi, r, hit, inside)
        opaque &= alive
        if P:
            patch, ok = atlas.lookup(pi, r, opaque)
            radiance += dr.select(ok, tr * dr.gather(mi.Color3f, L, patch, ok), 0.0)
        # ------------------------------------------------------------ past the last hit: the environment
        escaped = alive & ~hit
        if environment is not None:
            radiance += dr.select(escaped, tr * environment_radiance(environment, w, escaped), 0.0)
        tr = dr.select(opaque, 0.0, tr)
        alive &= hit & ~opaque
        return dr.select(hit, t_hit, t_prev), inside, alive, radiance, tr

    state = (
        mi.Float(0),  # distance of the last hit along the ray
        mi.Bool(op.starts_inside(o, w, active)),  # whether the segment ahead of it is in the medium
        mi.Bool(active),  # no opaque surface met yet
        dr.zeros(mi.Color3f),  # radiance gathered so far
        mi.Float(1),
    )  # transmittance from the eye
    # The walk visits once more after a ray's last hit (hit False): there
    # the environment is added. Hits past the first opaque one are masked.
    _, _, _, radiance, _ = walk_lines(op.scene, o, w, active, op.surface.eps, visit, state)
    return radiance
