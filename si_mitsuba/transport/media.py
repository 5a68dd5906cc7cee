"""Participating media: volume elements and the volume transfer operator
(DESIGN.md section 5, the paper's Fig. 7).

**Volume elements.** The one medium of a scene (``homogeneous``, or
``heterogeneous`` with any volume, e.g. a ``gridvolume`` density) is
discretised on a regular grid of cubic voxels, ``resolution`` along the
longest axis (cell size ``h``; by default the ``gridvolume``'s own
resolution, else 16: a grid whose box is the carrier's box then gets
exactly its own voxels) over the bounding box of the
shape(s) carrying it (as ``interior`` or ``exterior``). Each voxel holds
``sigma_t`` and the single-scattering ``albedo`` (RGB), read from Mitsuba by
``Medium.get_scattering_coefficients`` at the voxel centre (a resampling of
a gridvolume: the midpoint rule), and the radiance ``S_v`` it scatters: one
value for an isotropic phase function, ``K = 6 n^2`` direction bins for a
Henyey-Greenstein one (``si_mitsuba.transport.phase``; ``S_v[k]`` is what it
scatters into the directions of bin ``k``). The medium's region is what the
surfaces delimit: a voxel cut by the boundary only scatters on the part of
the lines inside.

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
from voxel face to voxel face (a 3D DDA, Amanatides and Woo:
``VolumeElements.cells`` and ``advance``), so every step lies in one voxel
and its optical depth is exact for the voxels' piecewise-constant
``sigma_t``. (Uniform half-voxel steps, the first version, charged a step
that straddles a face to one voxel; the DDA measured 3.9 % against 4.2 %
on the absorbing sphere at 8^3 voxels, 1.74 % against 1.77 % on the cloud
at 32^3, at the same or lower cost per step.) On a step
of length ``l`` in voxel ``v``, with ``tau = sigma_t l`` and ``a = 1 -
exp(-tau)``, the radiance along the step is ``I(s) = I e^{-sigma s} +
S_v (1 - e^{-sigma s})``, so the light the step collides with is

    C = int sigma_t I(s) ds = I a + S_v (tau - a),

and ``I <- I (1 - a) + S_v a`` leaves the step (``S_v a``: the voxel's
emission into the line; with bins, ``S_v`` is the voxel's bin holding the
line's direction, and ``C`` is charged to that bin of incidence). At a hit the line delivers ``I dA`` to the patch it
arrives on and restarts with that patch's radiance on the side ahead.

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

Where the medium is: a line segment between two consecutive hits is in the
medium when the side of the first hit facing it carries the medium
(``interior`` behind the normal, ``exterior`` on its side, as Mitsuba's
``target_medium``). A shape with a ``null`` BSDF and a medium is an
index-matched boundary: lines cross it unchanged (the atlas gives it no
patches). A shape inside a medium must therefore name the medium on its
outer side, as in Mitsuba.

**Delta emitters** (point, spot, the directional sun) no line can hit
enter as first-shot emission (``si_mitsuba.transport.first_shot``): their
light reflected once by the patches and scattered once by the voxels, each
by shadow rays through the voxels' transmittance (``MediaTransport.
transmittance``: index-matched boundaries are crossed, opaque surfaces
block). The view (``view_radiance``) takes a Henyey-Greenstein voxel's first
shot in the exact view direction rather than its bin's average, so a lobe
narrower than a bin (the sun seen through a thin cloud) keeps its peak.

Measured (``tests/test_media.py``): a non-absorbing medium in a black
emitting sphere keeps ``Le`` within 2 % for optical radii 0.5 to 4
(8^3 voxels, 16 axes, 120 steps); the furnace ``Le / (1 - rho)`` within
2 %; against ``volpath`` (albedo 0.5, optical radius 2, 16 x 16 image) the
relative L1 error is 3.9 % with 8^3 voxels and 1.3 % with 16^3 (about
``h^1.6``; 150 steps of 32 axes, so part of it is noise), on the cloud (albedo 0.9) 4.5 % with 16^3 voxels (resampled) and
1.7 % with the file's own 32^3. ``tests/test_media_phase.py``: a
non-absorbing Henyey-Greenstein medium (g = 0.6 and -0.4, 96 bins) keeps
``Le`` within 1 % per voxel and 4.5 % per bin; the sun through an absorbing
slab and a point light in an absorbing sphere follow Beer-Lambert to
1e-4 and 2e-3; a sun-lit ball against ``volpath``: 2.2 % isotropic, 6.3 %
with g = 0.6 and 4 bins (after 300 steps 5.5 %, and 3.4 % with 8 bins),
where assuming isotropic scattering is 66 % off.

Usage::

    atlas = build_atlas(scene, patches=4096)
    volume = VolumeElements(scene, resolution=32)
    op = MediaTransport(scene, atlas, volume, directions=128)
    it = StochasticIteration(op.emission())
    it.step(op, sampler, 90)
    image_values = view_radiance(op, it.mean32(), camera_rays)

What it leaves out: more than one medium, a medium around the sensor or
the whole scene, phase functions other than isotropic and
Henyey-Greenstein (refused by name), angular detail finer than a bin in
the multiply scattered light, spectrally varying extinction (refused) and
volume emission. The lines cover the scene's bounding sphere at the voxel
spacing, so a small cloud in a large scene pays for many empty lines.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .directions import RandomDirections, bundle_sphere, walk_lines
from .phase import DEFAULT_PHASE_BINS, PhaseKernel, describe_phase, hg

DEFAULT_MEDIA_DIRECTIONS = 128
DEFAULT_RESOLUTION = 16

# Bytes per voxel and bin: the collided light, the iterate, the operator's
# output and the contraction's sum (float32 RGB), the running float64 sum
# and the float32 mean; and per voxel sigma_t, albedo and the optical depth.
_BYTES_PER_BIN = 4 * 3 * 5 + 8 * 3
_BYTES_PER_VOXEL = 4 * (1 + 3 + 1)
DEFAULT_MAX_BYTES = 2 ** 31
# Bytes per line of a step's bundle: origin, direction, mask, carried
# radiance, distance, walk state (float32 words, rounded up).
_BYTES_PER_LINE = 4 * 16

# Below this optical thickness 1 - exp(-tau) is taken from its series:
# float32 cancellation would otherwise lose the collisions of thin steps.
_SERIES_TAU = 1e-3


class MediaError(ValueError):
    """A medium, or a parameter of the volume elements, that cannot be used."""


def is_medium_boundary(shape) -> bool:
    """Whether ``shape`` is an index-matched boundary of a medium (a ``null``
    BSDF and a medium on a side): light crosses it unchanged."""
    bsdf = shape.bsdf()
    if bsdf is None or (shape.interior_medium() is None and shape.exterior_medium() is None):
        return False
    sides = int(mi.BSDFFlags.FrontSide) | int(mi.BSDFFlags.BackSide)
    return int(bsdf.flags()) & ~sides == int(mi.BSDFFlags.Null)


def scene_media(scene: mi.Scene):
    """``(medium, carriers)``: the scene's one medium and the indices (into
    ``scene.shapes()``) of the shapes it is attached to; ``(None, [])`` for a
    scene without a medium."""
    found, carriers = {}, []
    for index, shape in enumerate(scene.shapes()):
        for m in (shape.interior_medium(), shape.exterior_medium()):
            if m is not None:
                found[m.ptr] = m
                carriers.append(index)
    if len(found) > 1:
        raise MediaError(f"the scene has {len(found)} media ({', '.join(m.id() or m.class_name() for m in found.values())});"
                         f" the volume elements support one")
    if not found:
        return None, []
    return next(iter(found.values())), sorted(set(carriers))


def grid_resolution(medium) -> int | None:
    """The longest axis of the medium's ``sigma_t`` grid (a ``gridvolume``),
    or None when its extinction is not a grid."""
    params = mi.traverse(medium)
    if "sigma_t.data" not in params.keys():
        return None
    shape = params["sigma_t.data"].shape
    return int(max(shape[:3])) if len(shape) == 4 else None


def _grid_bytes(res, bins: int = 1) -> int:
    return int(np.prod(res, dtype=np.int64)) * (_BYTES_PER_VOXEL + int(bins) * _BYTES_PER_BIN)


class VolumeElements:
    """The voxels of the scene's medium (module docstring): ``count``,
    ``resolution`` (3 ints), ``lo``/``hi`` corners, ``cell`` (3 floats),
    ``sigma_t`` (``mi.Float``), ``albedo`` (``mi.Color3f``), ``centres``
    (numpy ``(V, 3)``, x fastest) and ``phase`` (the ``PhaseKernel``:
    ``phase.count`` direction bins per voxel)."""

    def __init__(self, scene: mi.Scene, resolution: int | None = None,
                 max_bytes: int = DEFAULT_MAX_BYTES, phase_bins: int = DEFAULT_PHASE_BINS):
        medium, carriers = scene_media(scene)
        if medium is None:
            raise MediaError("scene: no medium (attach one to a shape as interior or exterior)")
        if resolution is None:
            resolution = grid_resolution(medium) or DEFAULT_RESOLUTION
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 1:
            raise MediaError(f"parameter media_resolution must be an integer >= 1, got {resolution!r}")
        self.medium, self.carriers = medium, carriers
        name = medium.id() or medium.class_name()
        self.name = name
        g, isotropic, bins = describe_phase(medium, phase_bins)

        # --------------- grid over the carriers' bounding box ------------
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for i in carriers:
            b = scene.shapes()[i].bbox()
            lo = np.minimum(lo, np.array(b.min, dtype=np.float64))
            hi = np.maximum(hi, np.array(b.max, dtype=np.float64))
        extent = hi - lo
        if not (np.all(np.isfinite(extent)) and extent.max() > 0):
            raise MediaError(f"medium '{name}': the shapes carrying it have an empty or infinite bounding box")
        h = float(extent.max()) / int(resolution)
        res = np.maximum(np.ceil(extent / h - 1e-9).astype(np.int64), 1)
        size = _grid_bytes(res, bins)
        if size > int(max_bytes):
            state = "" if isotropic else (f" with Henyey-Greenstein (g = {g:g}) state in {bins} direction "
                                          f"bins per voxel (media_phase_bins {phase_bins})")
            advice = "lower media_resolution" + ("" if isotropic else " or media_phase_bins")
            raise MediaError(f"medium '{name}': a {res[0]} x {res[1]} x {res[2]} grid{state} needs about "
                             f"{size / 2**20:.0f} MiB, more than the limit (max_bytes) of "
                             f"{int(max_bytes) / 2**20:.0f} MiB; {advice}")
        self.phase = PhaseKernel() if isotropic else PhaseKernel(g, phase_bins, isotropic=False)
        self.lo, self.resolution = lo, res
        self.cell = np.full(3, h)
        self.hi = lo + res * h
        self.count = int(np.prod(res))

        # --------------- sigma_t and albedo at the voxel centres ---------
        ix, iy, iz = np.meshgrid(*[np.arange(n) for n in res], indexing="ij")
        centres = np.stack([a.ravel(order="F") for a in (ix, iy, iz)], axis=1)   # x fastest
        centres = lo + (centres + 0.5) * h
        self.centres = centres
        mei = dr.zeros(mi.MediumInteraction3f, self.count)
        mei.p = mi.Point3f(*[centres[:, k].astype(np.float32) for k in range(3)])
        mei.t = mi.Float(0)
        sigma_s, _, sigma_t = medium.get_scattering_coefficients(mei, True)
        st = np.stack([np.asarray(sigma_t[k], dtype=np.float64) for k in range(3)], axis=1)
        ss = np.stack([np.asarray(sigma_s[k], dtype=np.float64) for k in range(3)], axis=1)
        self._validate(st, ss)
        if np.ptp(st, axis=1).max(initial=0.0) > 1e-6 * max(st.max(initial=0.0), 1e-30):
            raise MediaError(f"medium '{name}': sigma_t varies between colour channels; the volume elements "
                             f"need one extinction per voxel (a grey sigma_t)")
        sig = st[:, 0]
        alb = np.divide(ss, st, out=np.zeros_like(ss), where=st > 0)
        self.sigma_t = mi.Float(sig.astype(np.float32))
        self.albedo = mi.Color3f(np.clip(alb, 0, 1).T.astype(np.float32))
        self.sigma_t_numpy, self.albedo_numpy = sig, alb
        dr.make_opaque(self.sigma_t, self.albedo)

    def _validate(self, st, ss):
        name = self.name
        for what, a in (("sigma_t (density x scale)", st), ("sigma_s (albedo x sigma_t)", ss)):
            if not np.all(np.isfinite(a)):
                raise MediaError(f"medium '{name}': {what} is NaN or infinite at "
                                 f"{int((~np.isfinite(a)).any(axis=1).sum())} voxel centres")
            if (a < 0).any():
                raise MediaError(f"medium '{name}': {what} is negative at {int((a < 0).any(axis=1).sum())} "
                                 f"voxel centres (minimum {a.min():g})")
        alb = np.divide(ss, st, out=np.zeros_like(ss), where=st > 0)
        if (alb > 1 + 1e-5).any():
            raise MediaError(f"medium '{name}': albedo above 1 (maximum {alb.max():g}) at "
                             f"{int((alb > 1 + 1e-5).any(axis=1).sum())} voxel centres")

    def cells(self, o: mi.Point3f, w: mi.Vector3f, t0, t1, active):
        """The start of a 3D DDA (Amanatides and Woo) of the segments ``o + t
        w``, ``t`` in [t0, t1], through the voxels: ``(t, t_end, cell,
        t_next, t_delta, step, active)``. The segment is clipped to the grid
        (outside it nothing scatters); ``cell`` (``Vector3i``) is the voxel
        at the clipped start, ``t_next`` where the line crosses each axis'
        next face, ``t_delta`` the distance between faces along each axis,
        ``step`` the direction (+1 or -1) of each axis. See :meth:`advance`."""
        h = float(self.cell[0])
        res = [int(n) for n in self.resolution]
        # A zero component would give 0 * inf = NaN at a face: a tiny one
        # never reaches the next face instead.
        w = mi.Vector3f(*[dr.select(dr.abs(w[k]) < 1e-30, 1e-30, w[k]) for k in range(3)])
        inv = dr.rcp(w)
        a = (mi.ScalarPoint3f(*self.lo) - o) * inv
        b = (mi.ScalarPoint3f(*self.hi) - o) * inv
        near, far = dr.minimum(a, b), dr.maximum(a, b)
        t = dr.maximum(mi.Float(t0), dr.maximum(near.x, dr.maximum(near.y, near.z)))
        t_end = dr.minimum(mi.Float(t1), dr.minimum(far.x, dr.minimum(far.y, far.z)))
        active = mi.Bool(active) & (t < t_end)
        # The voxel just past the start (a start on a face belongs ahead).
        probe = dr.fma(w, t + dr.minimum(1e-4 * h, 0.5 * (t_end - t)), o)
        q = (probe - mi.ScalarPoint3f(*self.lo)) * (1.0 / h)
        cell = mi.Vector3i(*[dr.clip(mi.Int32(dr.floor(q[k])), 0, res[k] - 1) for k in range(3)])
        up = [w[k] > 0 for k in range(3)]
        t_next = mi.Vector3f(*[(float(self.lo[k]) + mi.Float(cell[k] + dr.select(up[k], 1, 0)) * h - o[k]) * inv[k]
                               for k in range(3)])
        t_delta = mi.Vector3f(*[h * dr.abs(inv[k]) for k in range(3)])
        step = mi.Vector3i(*[dr.select(up[k], 1, -1) for k in range(3)])
        return t, t_end, cell, t_next, t_delta, step, active

    def advance(self, t, t_end, cell, t_next, t_delta, step):
        """One DDA step: ``(te, v, cell, t_next, inside)``, the line leaves
        voxel ``v`` (flat index of ``cell``) at ``te`` (at most ``t_end``)
        and moves to the next voxel across the nearest face; ``inside``
        whether that one is still in the grid."""
        res = [int(n) for n in self.resolution]
        te = dr.clip(dr.minimum(t_next.x, dr.minimum(t_next.y, t_next.z)), t, t_end)
        v = mi.UInt32(cell.x + res[0] * (cell.y + res[1] * cell.z))
        x = (t_next.x <= t_next.y) & (t_next.x <= t_next.z)
        y = ~x & (t_next.y <= t_next.z)
        z = ~x & ~y
        cell = mi.Vector3i(cell.x + dr.select(x, step.x, 0), cell.y + dr.select(y, step.y, 0),
                           cell.z + dr.select(z, step.z, 0))
        t_next = mi.Vector3f(t_next.x + dr.select(x, t_delta.x, 0.0), t_next.y + dr.select(y, t_delta.y, 0.0),
                             t_next.z + dr.select(z, t_delta.z, 0.0))
        inside = ((cell.x >= 0) & (cell.x < res[0]) & (cell.y >= 0) & (cell.y < res[1]) &
                  (cell.z >= 0) & (cell.z < res[2]))
        return te, v, cell, t_next, inside

    def __repr__(self):
        r = self.resolution
        return (f"VolumeElements[medium='{self.name}', grid={r[0]}x{r[1]}x{r[2]}, cell={self.cell[0]:g}, "
                f"phase={self.phase!r}]")


class MediaTransport:
    """The coupled patch and volume operator (module docstring):
    ``op(L, sampler) -> T* L`` over ``P + V K`` entries (patches, then every
    voxel's ``K`` direction bins, bin fastest; ``K = 1`` when isotropic)."""

    def __init__(self, scene: mi.Scene, atlas, volume: VolumeElements, lines: int | None = None,
                 directions: int = DEFAULT_MEDIA_DIRECTIONS, max_bytes: int = DEFAULT_MAX_BYTES):
        if isinstance(directions, bool) or not isinstance(directions, (int, np.integer)) or directions < 1:
            raise MediaError(f"parameter media_directions must be an integer >= 1, got {directions!r}")
        self.scene, self.atlas, self.volume = scene, atlas, volume
        self.phase = volume.phase
        self.directions = int(directions)
        # The surface operator's draw, sphere and gain, for the same D axes;
        # by default the line spacing is at most the voxel size.
        if lines is None:
            lines = int(math.ceil(2 * bundle_sphere(scene)[1] / float(volume.cell[0])))
        self.surface = RandomDirections(scene, atlas, int(lines), self.directions, "jitter")
        self.lines = self.surface.lines
        size = self.lines_per_step * _BYTES_PER_LINE + _grid_bytes(volume.resolution, self.phase.count)
        if size > int(max_bytes):
            raise MediaError(f"medium '{volume.name}': {self.lines_per_step} lines per step "
                             f"(2 x media_directions {self.directions} x {self.lines}^2) need about "
                             f"{size / 2**20:.0f} MiB, more than the limit (max_bytes) of "
                             f"{int(max_bytes) / 2**20:.0f} MiB; lower media_directions or lines")
        self.cell_area = self.surface.cell_area
        self.patches = atlas.count
        self._emission = None
        self._lights = []

        # Which side of each shape lies in the medium (interior, exterior)
        # and whether lines pass it (an index-matched boundary).
        table = np.zeros((len(scene.shapes()), 3), dtype=np.uint32)
        for i, shape in enumerate(scene.shapes()):
            table[i] = (shape.interior_medium() is not None, shape.exterior_medium() is not None,
                        is_medium_boundary(shape))
        self._inside_table = mi.Vector3u(table[:, 0], table[:, 1], table[:, 2])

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
        """The coupled state's emission: the patches' ``Le`` plus the
        first-shot light of delta emitters reflected by them, and the
        first-shot light the voxels scatter, both through the medium's
        transmittance (``si_mitsuba.transport.first_shot``). Computed once."""
        if self._emission is None:
            from .first_shot import first_shot_irradiance, first_shot_voxels
            le = self.atlas.to_numpy(self.atlas.emission_area).reshape(-1, 3)[: self.patches]
            e_fs = first_shot_irradiance(self.scene, self.atlas, transmittance=self.transmittance)
            if e_fs is not None:
                le = le + self.atlas.to_numpy(self.atlas.rho) / math.pi * e_fs
            s_fs, lights = first_shot_voxels(self.scene, self.volume, self.transmittance)
            if s_fs is None:
                s_fs = np.zeros((self.volume.count * self.phase.count, 3))
            full = np.concatenate([le, s_fs.reshape(-1, 3)]).astype(np.float32)
            self._emission = mi.Color3f(full.T)
            if not self.phase.isotropic:
                # The view evaluates the first shot in the exact direction.
                self._lights = [(mi.Color3f(a.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
                                for a, d in lights]
            dr.eval(self._emission, self._lights)
        return self._emission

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

    def draw(self, sampler: mi.Sampler):
        """A step's randomization point: the rotated axes and the grid offset
        (the surface operator's draw; what a saved state replays)."""
        return self.surface.draw(sampler)

    def __call__(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        return self.apply(L, *self.draw(sampler))

    # ------------------------------------------------------------------
    def bundle(self, dirs: mi.Vector3f, jitter: mi.Point2f):
        """The ``2 D N^2`` lines: the surface operator's bundles along ``w``,
        then along ``-w``."""
        o, w, active = self.surface.bundle(dirs, jitter)
        o2, w2, _ = self.surface.bundle(-dirs, jitter)
        cat = lambda a, b, t: t(*[dr.concat([a[k], b[k]]) for k in range(3)])  # noqa: E731
        return cat(o, o2, mi.Point3f), cat(w, w2, mi.Vector3f), dr.concat([active, active])

    def apply(self, L: mi.Color3f, dirs: mi.Vector3f, jitter: mi.Point2f) -> mi.Color3f:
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
        (``V``) along the lines."""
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
            # --------------- the segment behind: through the medium? ------
            I = march(o, w, t_prev, t_hit, I, hit & inside)
            # --------------- deliver to the patch arrived on --------------
            sides = dr.gather(mi.Vector3u, self._inside_table, dr.select(hit, pi.shape_index, 0), hit)
            opaque = hit & (sides.z == 0)
            arrive, arrive_ok, ahead, ahead_ok = atlas.lookup_sides(pi, ray, opaque) if P else (
                mi.UInt32(0), mi.Bool(False), mi.UInt32(0), mi.Bool(False))
            arrive_ok &= opaque
            ahead_ok &= opaque
            if P:
                dr.scatter_reduce(dr.ReduceOp.Add, phi, I * dA, arrive, arrive_ok)
            # --------------- restart from the side ahead -----------------
            I_ahead = dr.gather(mi.Color3f, L, ahead, ahead_ok) if P else mi.Color3f(0)
            I = dr.select(opaque, dr.select(ahead_ok, I_ahead, 0.0), I)
            si = pi.compute_surface_interaction(ray, mi.RayFlags.Minimal, hit)
            # The ray goes on to the normal's side: the shape's exterior.
            inside = dr.select(hit, dr.select(dr.dot(si.n, w) > 0, sides.y, sides.x) != 0, inside)
            t_prev = dr.select(hit, t_hit, t_prev)
            return t_prev, inside, I

        if env is not None:
            I0 = self.surface.environment_radiance(-w, active)
        else:
            I0 = dr.zeros(mi.Color3f, dr.width(w))
        state = (mi.Float(0),            # distance of the last hit along the line
                 mi.Bool(False),         # whether the segment ahead of it is in the medium
                 mi.Color3f(I0))         # the radiance the line carries
        walk_lines(self.scene, o, w, active, self.surface.eps, visit, state)
        return phi, collided, depth

    def transmittance(self, o: mi.Point3f, w: mi.Vector3f, t_max: mi.Float, active=True):
        """``(T, in_medium)``: the transmittance of the medium (its voxels)
        along ``o + t w`` for ``t`` in [0, t_max] (0 where an opaque surface
        is in the way; index-matched boundaries are crossed), and whether
        ``o`` lies in the medium. The shadow rays of the first shot."""
        _, tr, inside0 = _trace(self, None, o, w, t_max, active)
        return tr, inside0


@dr.syntax
def _march(vol, L, P, K, bin_, o, w, t0, t1, I, active, dA, collided, depth):
    """Step the lines ``o + t w`` from ``t0`` to ``t1`` through the voxels,
    one voxel per step (:meth:`VolumeElements.cells`), attenuating and
    adding to the carried radiance ``I`` and accumulating each voxel's
    collided light (in the line's bin ``bin_``) and optical depth; returns
    ``I``."""
    t, t_end, cell, t_next, t_delta, step, active = vol.cells(o, w, t0, t1, active)
    # --------------------------- loop state ---------------------------
    t = mi.Float(t)                    # where the line enters the current voxel
    cell = mi.Vector3i(cell)           # the current voxel
    t_next = mi.Vector3f(t_next)       # where it crosses each axis' next face
    I = mi.Color3f(I)                  # radiance carried along the line
    active = mi.Bool(active)

    while active:
        te, v, cell, t_next, inside = vol.advance(t, t_end, cell, t_next, t_delta, step)
        l = te - t
        sigma = dr.gather(mi.Float, vol.sigma_t, v, active)
        S = dr.gather(mi.Color3f, L, P + v * K + bin_, active)
        tau = sigma * l
        # a = 1 - exp(-tau) and the voxel's self-collision term tau - a,
        # from their series for thin steps (float32 cancellation).
        thin = tau < _SERIES_TAU
        a = dr.select(thin, tau * (1 - 0.5 * tau), 1 - dr.exp(-tau))
        b = dr.select(thin, 0.5 * tau * tau, tau - a)
        dr.scatter_reduce(dr.ReduceOp.Add, collided, (I * a + S * b) * dA, v * K + bin_, active)
        dr.scatter_reduce(dr.ReduceOp.Add, depth, tau * dA, v, active)
        I = dr.fma(S - I, a, I)
        t = te
        active = (t < t_end) & inside
    return I


@dr.syntax
def _march_view(vol, source, o, w, t0, t1, active):
    """``(radiance scattered towards the eye, transmittance)`` of the segment
    ``o + t w``, ``t`` in [t0, t1], one voxel per step; ``source(v,
    active)``: the radiance voxel ``v`` scatters towards the eye. Without a
    source (None) the radiance stays 0: transmittance alone."""
    t, t_end, cell, t_next, t_delta, step, active = vol.cells(o, w, t0, t1, active)
    # --------------------------- loop state ---------------------------
    t = mi.Float(t)                    # where the ray enters the current voxel
    cell = mi.Vector3i(cell)           # the current voxel
    t_next = mi.Vector3f(t_next)       # where it crosses each axis' next face
    radiance = dr.zeros(mi.Color3f)    # in-scattered light seen so far
    tr = mi.Float(1)                   # transmittance from the eye to t
    active = mi.Bool(active)

    while active:
        te, v, cell, t_next, inside = vol.advance(t, t_end, cell, t_next, t_delta, step)
        tau = dr.gather(mi.Float, vol.sigma_t, v, active) * (te - t)
        a = dr.select(tau < _SERIES_TAU, tau * (1 - 0.5 * tau), 1 - dr.exp(-tau))
        if source is not None:
            radiance += tr * a * source(v, active)
        tr *= 1 - a
        t = te
        active = (t < t_end) & inside
    return radiance, tr


def _trace(op: MediaTransport, L, o, w, t_max, active):
    """Walk ``o + t w`` for ``t`` in [0, t_max] through the scene:
    ``(radiance, transmittance, in_medium)``. The radiance (only with the
    solution ``L``) is the medium's scattered light along the segments in
    front of the first opaque hit, attenuated, plus that hit's patch
    radiance, or the environment where the ray leaves the scene; the
    transmittance is 0 behind an opaque hit; ``in_medium``: whether ``o``
    lies in the medium."""
    atlas, vol, P = op.atlas, op.volume, op.patches
    o, w = mi.Point3f(o), mi.Vector3f(w)
    active = mi.Bool(active)
    t_max = mi.Float(t_max)
    # The light reaching the eye travels along -w.
    source = None if L is None else (lambda v, on: op.scattered_towards(L, v, -w, on))  # noqa: E731

    # Whether o is in the medium: the first hit's side it arrives on.
    pi0 = op.scene.ray_intersect_preliminary(mi.Ray3f(o, w), coherent=False, active=active)
    hit0 = active & pi0.is_valid()
    si0 = pi0.compute_surface_interaction(mi.Ray3f(o, w), mi.RayFlags.Minimal, hit0)
    sides0 = dr.gather(mi.Vector3u, op._inside_table, dr.select(hit0, pi0.shape_index, 0), hit0)
    inside0 = hit0 & (dr.select(dr.dot(si0.n, w) < 0, sides0.y, sides0.x) != 0)

    def visit(r, pi, hit, state):
        t_prev, inside, alive, radiance, tr = state
        t_hit = dr.dot(r.o - o, w) + pi.t
        # --------------- the segment behind, up to t_max ----------------
        # (past the last hit the segment is only finite for a finite t_max)
        t_end = dr.select(hit, dr.minimum(t_hit, t_max), t_max)
        along = alive & inside & (t_end > t_prev) & dr.isfinite(t_end)
        seen, t_seg = _march_view(vol, source, o, w, t_prev, t_end, along)
        radiance += tr * seen
        tr *= t_seg
        # --------------- the surface hit: opaque or a boundary ----------
        hit &= t_hit < t_max
        sides = dr.gather(mi.Vector3u, op._inside_table, dr.select(hit, pi.shape_index, 0), hit)
        opaque = hit & alive & (sides.z == 0)
        if L is not None and P:
            patch, ok = atlas.lookup(pi, r, opaque)
            radiance += dr.select(ok, tr * dr.gather(mi.Color3f, L, patch, ok), 0.0)
        si = pi.compute_surface_interaction(r, mi.RayFlags.Minimal, hit)
        inside = dr.select(hit, dr.select(dr.dot(si.n, w) > 0, sides.y, sides.x) != 0, inside)
        escaped = alive & ~hit & ~dr.isfinite(t_max)
        if L is not None and op.surface.environment is not None:
            radiance += dr.select(escaped, tr * op.surface.environment_radiance(w, escaped), 0.0)
        tr = dr.select(opaque, 0.0, tr)
        alive &= hit & ~opaque
        return dr.select(hit, t_hit, t_prev), inside, alive, radiance, tr

    state = (mi.Float(0),              # distance of the last hit along the ray
             mi.Bool(inside0),         # whether the segment ahead of it is in the medium
             mi.Bool(active),          # no opaque surface met yet
             dr.zeros(mi.Color3f),     # radiance gathered so far
             mi.Float(1))              # transmittance from o
    # The walk visits once more after a ray's last hit (hit False): there
    # the environment is added. Hits past the first opaque one are masked.
    _, _, _, radiance, tr = walk_lines(op.scene, o, w, active, op.surface.eps, visit, state)
    return radiance, tr, inside0


def view_radiance(op: MediaTransport, L: mi.Color3f, ray: mi.Ray3f, active=True) -> mi.Color3f:
    """The radiance along camera rays from the coupled solution ``L``
    (``P + V K`` entries, e.g. the iteration's mean as float32): the medium's
    scattered light along the segments in front of the first opaque hit
    (index-matched boundaries are crossed), attenuated, then that hit's
    patch radiance (black where the side hit has no patch), or the
    environment where the ray leaves the scene."""
    radiance, _, _ = _trace(op, L, ray.o, ray.d, dr.inf, active)
    return radiance
