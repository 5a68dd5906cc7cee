"""The camera image of a patch solution: four displays a user names and the
media view, one :class:`Display` object each in one registry
(:data:`DISPLAYS`; docs/design.md section 5.10). Nothing outside this module
compares a display's name: the solve, the settings and the gradients ask the
object what it reads, needs and supports.

``patch``: each camera ray's first hit shows the radiance of its patch: the
area emission evaluated exactly at the hit (so emitters seen directly show
their own emission, textures included) plus the patch's solution less its
area emission (what the patch reflects, and first-shot light).

``gather``: one bounce of final gather replaces the visible patch's
reflected light: a cosine-distributed direction from the hit picks up the
solution of the patch it meets, times the reflectance of the patch seen
(plus the visible patch's first shot).

``nee`` (the default): the first vertex of a path tracer whose second vertex
reads the patch solution. At the visible point ``x`` (BSDF ``f``, the scene's
own, textures included)

    L(x, wo) = Le(x, wo)
             + w_e f cos Le(y_e) / p_e                 one emitter sample (next-event estimation)
             + f cos / p_b [w_b Le(y_b) + R(y_b)]      one BSDF sample, meeting y_b

with ``R = L_patch - Le_area`` the radiance the patch met reflects (its
solution less its own area emission: light it reflects, first shot
included), ``Le(y_b)`` the emission met exactly (an area emitter, or the
environment where the sample leaves the scene) and ``w_e``, ``w_b`` the
power-heuristic weights of the two strategies, exactly as Mitsuba's
``path`` at its first vertex (``w_e = 1`` for point, spot and directional
emitters, which BSDF sampling cannot meet). Emission enters only through
the first two lines, and the solution only through ``R``, which holds no
emission of the patch met: light from an emitter reaches ``x`` once,
directly, and everything that reached ``y_b`` by reflection (including the
delta emitters' first shot at ``y_b``) once, through ``R``. With ``R = 0``
(a solution equal to its area emission) the estimator *is* ``path`` with
``max_depth = 2``; with the exact ``R`` its expectation is the exact
radiance at ``x`` under the patch model's indirect light. The first vertex
uses the scene's own BSDF: under ``diffuse_approximation`` a non-diffuse
BSDF reflects the direct light and the solution with its own lobes there,
while the patches keep its diffuse part.

``smooth``: the patch's own indirect light, interpolated smoothly between
neighbouring patches as radiosity systems show their solutions, under
direct light computed at the visible point:

    L(x, wo) = Le(x, wo)
             + f cos Le(y_e) / p_e                     one emitter sample (next-event estimation)
             + I(x)                                    the indirect part, interpolated

with ``I = mean(L) - Le - mean(D)`` per patch: the solution less its
emission (area emission and the delta emitters' first shot) and less its
direct part ``mean(D)``, ``D_m = T*_m Le_area`` the light of the area
emitters and the environment that step ``m``'s lines carried to the patch
(the iteration keeps it, :mod:`~si_mitsuba.transport.iteration.stochastic`). ``I(x)``
is ``I`` at the patch corners (area-weighted averages of the patches sharing
each corner) interpolated at ``x``: barycentrically in a mesh's
sub-triangle, bilinearly in an analytic shape's grid cell
(:mod:`~si_mitsuba.transport.display.smooth`). Direct light is one emitter sample
without MIS: unbiased for every emitter (BSDF sampling cannot meet a delta
emitter; for area emitters and the environment the emitter sample alone
covers every direction they send), but noisier than ``nee`` where the BSDF
would find an emitter better than emitter sampling (a large or close
emitter seen by a narrow lobe), and blind to direct light through a delta
lobe of the visible BSDF (only a BSDF sample finds that). The indirect part
is diffuse at the patch (its reflectance is the patch's, not the texture at
``x``, and a non-diffuse BSDF under ``diffuse_approximation`` shows its
diffuse part there). Needs strategy ``directions`` (the direct part is
carried along its lines); not differentiable (refused by name).

In a scene with glossy surfaces (kinds ``GLOSSY`` and ``MIXED`` of
:mod:`~si_mitsuba.transport.delta`) ``nee`` follows camera paths through
them as ``path`` does and reads the solution where a diffuse lobe was
sampled (:func:`camera_path`; docs/design.md section 5.15); ``patch``,
``gather`` and ``smooth`` are refused there.

Rays that leave the scene show the environment emitter. ``gather``,
``nee`` and ``smooth`` draw their directions from the *sensor's* sampler,
never the transport's: ``gather`` two values per sample, ``nee`` five (an
emitter sample, then a BSDF sample, in ``path``'s order), ``smooth`` two
(the emitter sample).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..delta import MAX_CAMERA_VERTICES, MIXED, ROULETTE_DEPTH, roulette, specular_context, weighted
from ..environment import environment_radiance
from .smooth import vertex_shading


def camera_rays(scene: mi.Scene, per_pixel: int, seed: int = 0):
    """``(rays, (H, W))``: rays of the scene's first sensor through
    ``per_pixel`` uniform positions in each pixel (pixel-major order), for
    views that do not go through ``mi.render`` (averaging a pixel's rays
    gives the box-filtered image)."""
    sensor = scene.sensors()[0]
    W, H = sensor.film().size()
    rng = np.random.default_rng(seed)
    pix = np.repeat(np.arange(W * H), per_pixel)
    px = (pix % W + rng.random(pix.size)) / W
    py = (pix // W + rng.random(pix.size)) / H
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(px.astype(np.float32), py.astype(np.float32)), mi.Point2f(0.5, 0.5))
    return mi.Ray3f(ray), (H, W)


def _sky(scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool) -> mi.Color3f:
    """The environment's radiance along ``ray`` (zero without one)."""
    return environment_radiance(scene.environment(), ray.d, active, ray.wavelengths)


def trace(scene: mi.Scene, atlas, ray: mi.Ray3f, active: mi.Bool, sampler, coherent: bool):
    """``(ray, pi, active, hit, throughput, through)``: the first hit of
    ``ray``; in a scene with delta surfaces the first hit that is not delta,
    the path followed through them (:meth:`~si_mitsuba.transport.delta.DeltaSurfaces.follow`;
    ``throughput`` and ``through`` None without any)."""
    if atlas.delta is None:
        pi = scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)
        return ray, pi, active, active & pi.is_valid(), None, None
    if sampler is None:  # (a view outside mi.render: the path's choices from a fixed seed)
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(0, dr.width(ray))
    return atlas.delta.follow(scene, ray, active, sampler, coherent)


def mis_weight(pdf_a, pdf_b):
    """The power heuristic ``pdf_a^2 / (pdf_a^2 + pdf_b^2)`` (zero where it is
    not finite), detached as in Mitsuba's integrators."""
    a2, b2 = dr.square(pdf_a), dr.square(pdf_b)
    w = a2 / (a2 + b2)
    return dr.detach(dr.select(dr.isfinite(w), w, 0))


# ------------------------------------------------------------ the displays
class Display:
    """One display (module docstring): what it is called, what it reads,
    what it needs, and the radiance along camera rays. Subclasses set the
    class attributes and :meth:`shade` (what the hit point ``si`` of a
    camera ray reflects, emission and the environment apart)."""

    name: str = ""
    reads: str = "mean"
    """Which estimate of the iteration it shows: ``"mean"`` (the mean of the
    iterates) or ``"indirect"`` (the mean less its emission and direct part)."""
    needs_direct: bool = False
    """Whether the iteration must keep the direct part apart (its lines carry
    it: strategy ``directions`` only)."""
    differentiable: bool = True
    """Whether the gradients' adjoint covers it."""
    media: bool = True
    """Whether it can show a scene with a medium (there the media view shows it)."""
    delta: bool = True
    """Whether it can show a scene with delta surfaces (camera paths followed through them)."""
    glossy: bool = False
    """Whether it can show a scene with glossy surfaces (kinds ``GLOSSY`` and ``MIXED`` of
    :mod:`~si_mitsuba.transport.delta`: camera paths sampled through them, :func:`camera_path`)."""

    def radiance(self, scene: mi.Scene, atlas, values: mi.Color3f, ray: mi.Ray3f, active, sampler=None):
        """``(L, hit)``: radiance arriving along ``ray`` from the patch
        solution ``values`` (``mi.Color3f`` over the atlas's patches, the
        estimate :attr:`reads` names), ``sampler`` the sensor's.
        Differentiable in ``values`` and in the atlas's materials (Dr.Jit's
        AD) where :attr:`differentiable`."""
        ray, pi, active, hit, throughput, _ = trace(scene, atlas, ray, mi.Bool(active), sampler, coherent=True)
        L = _sky(scene, ray, active & ~hit)
        if atlas.count == 0 and not self.shows_without_patches:  # no patch anywhere: surfaces are black
            return weighted(throughput, L), hit
        si = pi.compute_surface_interaction(ray, mi.RayFlags.All, hit)
        # Area emission at the hit itself (the patch holds its average); a null
        # emitter pointer evaluates to zero. Where the ray leaves, si.emitter is
        # the environment, whose eval ignores the mask: _sky shows it once.
        L += dr.select(hit, mi.Color3f(si.emitter(scene, hit).eval(si, hit)), 0.0)
        return weighted(throughput, L + self.shade(scene, atlas, values, pi, si, ray, hit, sampler)), hit

    shows_without_patches = False
    """Whether the display shows light (direct light) on a scene without patches."""

    def shade(self, scene, atlas, values, pi, si, ray, hit, sampler) -> mi.Color3f:
        raise NotImplementedError


class PatchDisplay(Display):
    """``patch``: each hit shows its patch's solution less its area emission."""

    name = "patch"

    def shade(self, scene, atlas, values, pi, si, ray, hit, sampler):
        patch, has_patch = atlas.lookup(pi, ray, hit)
        return dr.gather(mi.Color3f, values - atlas.emission_area, patch, has_patch & hit)


class GatherDisplay(Display):
    """``gather``: one cosine bounce reads the solution of the patch it meets."""

    name = "gather"

    def shade(self, scene, atlas, values, pi, si, ray, hit, sampler):
        patch, has_patch = atlas.lookup(pi, ray, hit)
        return _cosine_gather(scene, atlas, values, si, ray, patch, has_patch & hit, sampler)


class NeeDisplay(Display):
    """``nee`` (the default): next-event estimation and one BSDF sample at the
    visible point, the sample reading the solution; in a scene with glossy
    surfaces the camera path through them (:func:`camera_path`)."""

    name = "nee"
    shows_without_patches = True
    glossy = True

    def radiance(self, scene, atlas, values, ray, active, sampler=None):
        if atlas.delta is None or not atlas.delta.glossy:
            return super().radiance(scene, atlas, values, ray, active, sampler)
        if sampler is None:  # (a view outside mi.render: the path's choices from a fixed seed)
            sampler = mi.load_dict({"type": "independent"})
            sampler.seed(0, dr.width(ray))
        return camera_path(scene, atlas, values, ray, mi.Bool(active), sampler)

    def shade(self, scene, atlas, values, pi, si, ray, hit, sampler):
        return _first_vertex(scene, atlas, values, si, hit, sampler)


class SmoothDisplay(Display):
    """``smooth``: direct light at the visible point, the patches' indirect
    light interpolated between neighbours."""

    name = "smooth"
    reads = "indirect"
    needs_direct = True
    differentiable = False
    media = False
    delta = False  # (its emitter sample cannot see direct light through a delta chain, which D holds)
    shows_without_patches = True

    def shade(self, scene, atlas, values, pi, si, ray, hit, sampler):
        L = _emitter_sample(scene, si, si.bsdf(), hit, sampler, mis=False)
        if atlas.count:  # a scene without patches reflects nothing
            shading = vertex_shading(atlas)
            patch, has_patch, s, t = atlas.lookup_point(pi, ray, hit)
            L += shading.interpolate(shading.corner_values(values), patch, s, t, has_patch & hit)
        return L


class MediaView(Display):
    """The view of a scene with a medium, whatever display was asked for:
    each camera ray marches the medium and meets the patches
    (:func:`~si_mitsuba.transport.operators.media.view_radiance`); built with the
    media operator, whose voxels it reads."""

    name = "media view"
    differentiable = False

    def __init__(self, operator):
        self.operator = operator

    def radiance(self, scene, atlas, values, ray, active, sampler=None):
        from ..operators.media import view_radiance

        return view_radiance(self.operator, values, ray, active), mi.Bool(active)


DISPLAYS = {d.name: d for d in (NeeDisplay(), PatchDisplay(), GatherDisplay(), SmoothDisplay())}
"""The displays a user can name, ``nee`` first (the default)."""

DISPLAY_NAMES = tuple(DISPLAYS)


def display_named(name: str) -> Display:
    """The display called ``name`` (one of :data:`DISPLAY_NAMES`)."""
    if name not in DISPLAYS:  # the settings validate it; a direct caller may not
        raise ValueError(f"display must be one of {DISPLAY_NAMES}, got {name!r}")
    return DISPLAYS[name]


def surface_radiance(scene, atlas, radiance, ray, active, display: str = "patch", sampler=None):
    """``(L, hit)`` through the display called ``display`` (:meth:`Display.radiance`)."""
    return display_named(display).radiance(scene, atlas, radiance, ray, active, sampler)


def _cosine_gather(scene, atlas, radiance, si, ray, patch, has_patch, sampler) -> mi.Color3f:
    """``gather``: the visible patch's first shot plus its reflectance times
    the solution met by one cosine-distributed direction from the side the
    camera sees."""
    n = dr.select(dr.dot(si.n, ray.d) < 0, si.n, -si.n)
    local = mi.warp.square_to_cosine_hemisphere(sampler.next_2d(has_patch))
    ray2 = si.spawn_ray(mi.Frame3f(n).to_world(local))
    ray2, pi2, alive, hit2, throughput, _ = trace(scene, atlas, ray2, has_patch, sampler, coherent=False)
    incoming = _patch_value(atlas, radiance, pi2, ray2, hit2)
    incoming = weighted(throughput, incoming + _sky(scene, ray2, alive & ~hit2))
    first_shot = atlas.emission - atlas.emission_area
    return (
        dr.gather(mi.Color3f, first_shot, patch, has_patch)
        + dr.gather(mi.Color3f, atlas.rho, patch, has_patch) * incoming
    )


def _emitter_sample(scene, si, bsdf, active, sampler, mis: bool) -> mi.Color3f:
    """Next-event estimation at ``si``: one sample of every emitter of the
    scene (delta ones too; two sampler values, as ``path`` takes them), the
    BSDF's reflection of the light it finds, weighed by the power heuristic
    against BSDF sampling with ``mis`` (``nee``, which also samples the
    BSDF), else alone (``smooth``: the whole direct light)."""
    active_em = active & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
    ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(active), True, active_em)
    active_em &= ds.pdf != 0
    wo = si.to_local(ds.d)
    if not mis:  # (no BSDF pdf needed)
        return dr.select(active_em, bsdf.eval(mi.BSDFContext(), si, wo, active_em) * em_weight, 0.0)
    bsdf_value, bsdf_pdf = bsdf.eval_pdf(mi.BSDFContext(), si, wo, active_em)
    w_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, bsdf_pdf))
    return dr.select(active_em, w_em * bsdf_value * em_weight, 0.0)


def _patch_value(atlas, values: mi.Color3f, pi, ray, active) -> mi.Color3f:
    """``values`` of the patch ``pi`` lies on, on the side ``ray`` arrives at (zero without one)."""
    patch, ok = atlas.lookup(pi, ray, active)
    return dr.gather(mi.Color3f, values, patch, ok & active)


def _first_vertex(scene, atlas, radiance, si, active, sampler) -> mi.Color3f:
    """``nee``: the light the visible point ``si`` reflects toward the camera
    (module docstring): one emitter sample and one BSDF sample, weighed by
    the power heuristic, the BSDF sample reading the solution less the
    emission of the patch it meets. The sampler's values are taken in the
    order of Mitsuba's ``path`` (2 for the emitter, then 1 + 2 for the BSDF)."""
    ctx = mi.BSDFContext()
    bsdf = si.bsdf()
    L = _emitter_sample(scene, si, bsdf, active, sampler, mis=True)

    # BSDF sampling: the emission it meets, MIS-weighed, and the solution's reflected light.
    bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(active), sampler.next_2d(active), active)
    # A zero weight contributes nothing, but its derivative does (a black
    # reflectance with gradients enabled): only the primal skips its ray.
    active_b = active & (bs.pdf > 0)
    if not dr.grad_enabled(bsdf_weight):
        active_b &= dr.any(mi.unpolarized_spectrum(bsdf_weight) != 0)
    # Through delta surfaces (a scene with any): to the first vertex that is not delta, whose
    # emission emitter sampling at si cannot find (MIS weight 1).
    ray2 = si.spawn_ray(si.to_world(bs.wo))
    ray2, pi2, active_b, _, throughput, through = trace(scene, atlas, ray2, active_b, sampler, coherent=False)
    si2 = pi2.compute_surface_interaction(ray2, mi.RayFlags.All, active_b)
    hit2 = active_b & si2.is_valid()
    emitted = si2.emitter(scene, active_b).eval(si2, active_b)  # the environment where it leaves
    ds2 = mi.DirectionSample3f(scene, si2, si)
    delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
    if through is not None:
        delta |= through
    em_pdf = scene.pdf_emitter_direction(si, ds2, active_b & ~delta)
    w_bsdf = dr.select(delta, 1.0, mis_weight(bs.pdf, em_pdf))
    incoming = w_bsdf * emitted
    if atlas.count:  # a scene without patches reflects nothing
        incoming += _patch_value(atlas, radiance - atlas.emission_area, pi2, ray2, hit2)
    L += dr.select(active_b, bsdf_weight * weighted(throughput, incoming), 0.0)
    return L


@dr.syntax
def camera_path(scene, atlas, values: mi.Color3f, ray: mi.Ray3f, active: mi.Bool, sampler) -> tuple:
    """``(L, hit)``: ``nee`` in a scene with glossy surfaces (docs/design.md
    section 5.15): a path tracer that reads the patch solution where a
    diffuse lobe was sampled. At each vertex ``x``: the emission met, weighed
    by the power heuristic against the emitter sample of the vertex before
    (1 after a delta lobe and at the camera); where the vertex before
    sampled a diffuse lobe, ``R = L_patch - Le_area`` of the patch met (the
    light its diffuse lobe reflects), and the path ends there if ``x`` is
    diffuse; else one emitter sample and one BSDF sample at ``x`` (MIS, the
    values in ``path``'s order: 2, then 1 + 2), with only the non-diffuse
    lobes of a ``MIXED`` surface whose diffuse part was just read
    (:func:`~si_mitsuba.transport.delta.specular_context`). Beyond
    ``ROULETTE_DEPTH`` vertices a path goes on by Russian roulette
    (:func:`~si_mitsuba.transport.delta.roulette`), and it ends at
    ``MAX_CAMERA_VERTICES`` vertices (reading the patch met there). At a
    diffuse first vertex this is the ``nee`` estimator exactly. Where
    ``values`` carries gradients (a derivative pass) the loop runs evaluated,
    so that reverse-mode AD records each iteration."""
    surfaces = atlas.delta
    patches = atlas.count > 0
    R = values - atlas.emission_area if patches else None
    ray = mi.Ray3f(ray)
    active = mi.Bool(active)
    L = mi.Color3f(0)
    beta = mi.Color3f(1)
    depth = mi.UInt32(0)
    read = mi.Bool(False)  # the vertex before sampled a diffuse lobe
    first = mi.Bool(active)  # where the camera's own ray has hit something
    prev_si = dr.zeros(mi.SurfaceInteraction3f)
    prev_pdf = mi.Float(0)
    prev_delta = mi.Bool(True)
    ctx_all, ctx_spec = mi.BSDFContext(), specular_context()

    # A derivative pass (the solution carries gradients) runs the loop evaluated, each iteration recorded
    # for AD: Dr.Jit differentiates a symbolic loop in reverse mode only from a stored trajectory, which
    # fails on the loop's gathers from the patch solution.
    mode = "evaluated" if dr.grad_enabled(values) else None
    while dr.hint(active, mode=mode):
        pi = scene.ray_intersect_preliminary(ray, coherent=False, active=active)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.All, active)
        hit = active & si.is_valid()
        first = dr.select(depth == 0, hit, first)
        # The emission met (the environment where the path leaves), MIS-weighed.
        ds = mi.DirectionSample3f(scene, si, prev_si)
        em_pdf = scene.pdf_emitter_direction(prev_si, ds, active & ~prev_delta)
        w_b = dr.select(prev_delta, 1.0, mis_weight(prev_pdf, em_pdf))
        L += dr.select(active, beta * w_b * mi.Color3f(si.emitter(scene, active).eval(si, active)), 0.0)
        kind = surfaces.kind_at(pi, hit)
        if patches:
            patch, has_patch = atlas.lookup(pi, ray, hit)
            L += beta * dr.gather(mi.Color3f, R, patch, read & has_patch & hit)
        shade = hit & ~(read & (kind == 0)) & (depth < MAX_CAMERA_VERTICES)
        spec = shade & read & (kind == MIXED)
        # Next-event estimation.
        bsdf = si.bsdf(ray)
        active_em = shade & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        ds_e, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(shade), True, active_em)
        active_em &= ds_e.pdf != 0
        wo = si.to_local(ds_e.d)
        f_a, p_a = bsdf.eval_pdf(ctx_all, si, wo, active_em & ~spec)
        f_s, p_s = bsdf.eval_pdf(ctx_spec, si, wo, active_em & spec)
        f_e, p_e = dr.select(spec, f_s, f_a), dr.select(spec, p_s, p_a)
        w_e = dr.select(ds_e.delta, 1.0, mis_weight(ds_e.pdf, p_e))
        L += dr.select(active_em, beta * w_e * mi.Color3f(mi.unpolarized_spectrum(f_e)) * em_weight, 0.0)
        # One BSDF sample.
        u1, u2 = sampler.next_1d(shade), sampler.next_2d(shade)
        bs_a, v_a = bsdf.sample(ctx_all, si, u1, u2, shade & ~spec)
        bs_s, v_s = bsdf.sample(ctx_spec, si, u1, u2, shade & spec)
        pdf = dr.select(spec, bs_s.pdf, bs_a.pdf)
        wo_b = dr.select(spec, bs_s.wo, bs_a.wo)
        sampled = dr.select(spec, bs_s.sampled_type, bs_a.sampled_type)
        weight = mi.Color3f(mi.unpolarized_spectrum(dr.select(spec, v_s, v_a)))
        ok = shade & (pdf > 0) & dr.any(weight > 0) & dr.all(dr.isfinite(weight))
        eta = dr.select(spec, bs_s.eta, bs_a.eta)
        on, factor = roulette(weight, eta, depth, sampler.next_1d(ok & (depth >= ROULETTE_DEPTH)), ok)
        ok &= on
        beta = beta * weight * factor
        read = ok & (mi.has_flag(sampled, mi.BSDFFlags.Diffuse) | (depth + 1 >= MAX_CAMERA_VERTICES))
        prev_si = si
        prev_pdf = pdf
        prev_delta = mi.has_flag(sampled, mi.BSDFFlags.Delta)
        ray = si.spawn_ray(si.to_world(wo_b))
        depth += 1
        active = ok
    return L, first
