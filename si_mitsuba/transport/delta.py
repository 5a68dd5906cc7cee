"""Delta surfaces: ideal mirrors (``conductor`` without roughness), smooth
and thin dielectrics and ``null`` surfaces, through which lines and camera
paths go on (docs/design.md section 5.14); and glossy surfaces, whose light
lines gather by BSDF sampling (section 5.15).

A delta surface holds no radiance of its own (its BSDF has no finite
density), so the atlas gives it no patches; a line that meets it continues
in the reflected or transmitted direction Mitsuba's own ``bsdf.sample``
picks at the hit, its throughput multiplied by the sample's weight, until
it meets a surface that is not delta. The patches before and after such a
chain exchange radiance both ways, ``L_j t`` to ``i`` and ``L_i t`` to
``j``: the weight ``t`` is the same in both senses (reciprocity; the
samples are taken in ``Importance`` mode, without the ``eta^2`` radiance
scaling, which cancels for a line that enters and leaves a dielectric).

The branch of a dielectric (reflect or refract) is chosen at random with
Mitsuba's own probability (the Fresnel reflectance): the weight is then 1
and the choice unbiased; carrying both branches would double a line at each
vertex, which one symbolic loop over a fixed set of lanes cannot. Where
the sample fails (the back of a one-sided mirror) the hit is an opaque
black surface without patches. Beyond ``ROULETTE_DEPTH`` vertices a chain
goes on by Russian roulette (:func:`roulette`): a line that loses it ends,
one that goes on carries ``1 / q`` on all it exchanges from there on
(docs/design.md 5.14); ``MAX_DELTA_VERTICES`` a chain and
``MAX_LINE_VERTICES`` a line bound the loops.

Glossy surfaces (docs/design.md section 5.15; :func:`surface_kind`): a
BSDF without a diffuse-reflection lobe the patches could keep is
:data:`GLOSSY` (no patches), one with such a lobe beside others that it
samples apart is :data:`MIXED` (its patches keep the lobe's albedo,
:func:`diffuse_lobe_albedo`). At a glossy or mixed hit a line first gathers,
for the patch it left, the light the surface reflects by its non-diffuse
lobes (a chain by ``bsdf.sample`` to the next diffuse hit, one sense, the
weight doubled; :meth:`DeltaSurfaces.gathered_walk`), then goes on
straight.

Public names another module may use: :data:`DELTA`, :data:`GLOSSY`,
:data:`MIXED`, :data:`KIND_NAMES`, :func:`surface_kind`,
:func:`specular_context`, :func:`diffuse_lobe_albedo`,
:class:`DeltaShape` (``kind``), :class:`DeltaSurfaces` (``glossy``,
``kind_at``, ``names(kinds)``), :data:`MAX_GLOSSY_VERTICES`,
:data:`MAX_CAMERA_VERTICES`, :data:`ROULETTE_DEPTH`, :func:`roulette`.

What it leaves out: the light of chains beyond the loops' bounds (the
roulette ends them long before); the ``eta^2``
of a diffuse surface *inside* a dielectric (its patches are treated as if
they were in vacuum); the angular dependence of a mixed surface's diffuse
lobe (its patches keep the albedo); emitters on delta and glossy surfaces
(refused by name).
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

# Vertices of a chain or camera path after which it goes on by Russian roulette (roulette), and the
# most probability it goes on with there.
ROULETTE_DEPTH = 8
ROULETTE_MAX = 0.95

# Delta vertices a chain (between two surfaces that are not delta) takes at most, and a line in all: safety
# bounds of the loops (beyond ROULETTE_DEPTH a chain reaches them with probability below 0.95^248).
MAX_DELTA_VERTICES = 256
MAX_LINE_VERTICES = 1024

# The lobes of a BSDF (sides and modifiers apart).
_LOBES = int(mi.BSDFFlags.All)
_DELTA = int(mi.BSDFFlags.Delta)
_DIFFUSE = int(mi.BSDFFlags.DiffuseReflection)

# How a surface that is not (only) diffuse meets the lines and camera paths (DeltaShape.kind):
DELTA = 1  # every lobe delta: no patches; lines turn (both senses)
GLOSSY = 2  # no diffuse-reflection lobe the patches could keep: no patches; lines gather by BSDF sampling
MIXED = 3  # a diffuse-reflection lobe (the patches keep it) beside non-diffuse ones (gathered by sampling)
KIND_NAMES = {DELTA: "delta", GLOSSY: "glossy", MIXED: "diffuse + glossy"}

# Vertices a gathered chain (from a glossy surface, docs/design.md section 5.15) and a camera path take at
# most (safety bounds, as MAX_DELTA_VERTICES).
MAX_GLOSSY_VERTICES = 256
MAX_CAMERA_VERTICES = 256


def roulette(weight: mi.Color3f, eta, depth: mi.UInt32, u: mi.Float, active: mi.Bool) -> tuple:
    """Russian roulette at the vertex after ``depth`` vertices of a chain or
    path: ``(goes_on, factor)``. Up to ``ROULETTE_DEPTH`` vertices it goes
    on, factor 1; beyond, with probability ``q = min(max(weight) eta^2,
    ROULETTE_MAX)`` (``u < q``; ``weight`` the vertex's sample weight,
    ``eta`` its relative index, 1 in ``Importance`` mode, so that a
    dielectric's radiance scaling does not end paths inside it), and whoever
    goes on carries ``factor = 1 / q``: unbiased, as ``path``'s roulette,
    and a chain that a dielectric or two facing mirrors keep alive ends in
    a few dozen vertices (``u`` drawn only where ``depth >= ROULETTE_DEPTH``
    keeps the random numbers of shorter chains as they were)."""
    rr = active & (depth >= ROULETTE_DEPTH)
    q = dr.minimum(dr.max(weight) * eta * eta, ROULETTE_MAX)
    on = active & (~rr | (u < q))
    factor = dr.select(rr & on, dr.rcp(dr.maximum(q, 1e-30)), 1.0)
    return on, factor


def specular_context(mode=mi.TransportMode.Radiance) -> mi.BSDFContext:
    """A ``BSDFContext`` of every lobe but diffuse reflection (what a :data:`MIXED` surface's
    patches leave to sampling)."""
    ctx = mi.BSDFContext(mode)
    ctx.type_mask = _LOBES & ~_DIFFUSE
    return ctx


def honours_lobe_mask(bsdf) -> bool:
    """Whether ``bsdf`` samples only the lobes a context's ``type_mask`` enables: with
    :func:`specular_context`, no sample of a few fixed incident directions is diffuse
    reflection with a nonzero weight (``principled`` ignores the mask)."""
    n = 64
    k = np.arange(n) + 0.5
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    si.uv = mi.Point2f(0.5, 0.5)
    cos = (k % 8 + 0.5) / 8
    sin = np.sqrt(1 - cos * cos)
    si.wi = mi.Vector3f(sin.astype(np.float32), np.zeros(n, np.float32), cos.astype(np.float32))
    u1 = mi.Float(((k * 0.618034) % 1).astype(np.float32))
    u2 = mi.Point2f(((k * 0.7548777) % 1).astype(np.float32), ((k * 0.5698403) % 1).astype(np.float32))
    bs, weight = bsdf.sample(specular_context(), si, u1, u2)
    diffuse = mi.has_flag(bs.sampled_type, mi.BSDFFlags.DiffuseReflection) & (bs.pdf > 0)
    diffuse &= dr.any(mi.unpolarized_spectrum(weight) > 0)
    return not bool(dr.any(diffuse))


# The diffuse lobe's albedo (diffuse_lobe_albedo): ALBEDO_SIDE^2 stratified incident directions, and
# about ALBEDO_POINTS samples a call.
ALBEDO_SIDE = 8
ALBEDO_POINTS = 1 << 20


def _fraction(x):
    return x - dr.floor(x)


def diffuse_lobe_albedo(bsdf, si: mi.SurfaceInteraction3f) -> mi.Color3f:
    """The bihemispherical albedo of the diffuse-reflection lobe of ``bsdf`` at
    ``si`` (on the side of ``si.wi``), ``(1/pi) int int f_d cos_i cos_o``:
    the mean over ``K`` pairs of directions of ``pi f_d``, that is of
    ``bsdf.eval`` (``f_d cos_o``, the lobe alone by a ``type_mask``) over
    the cosine density of ``wo``, the incident directions ``ALBEDO_SIDE^2``
    stratified cosine-distributed ones and the outgoing ones a
    cosine-warped R2 sequence (a fixed point set: deterministic; a
    Lambertian lobe gives its ``rho`` exactly). ``K = ALBEDO_SIDE^2`` for
    up to ``ALBEDO_POINTS / ALBEDO_SIDE^2`` points, fewer (down to 1) for
    more, the points taking consecutive pairs of the set in turn: a
    textured patch's many points then share out the set, and the cost stays
    at about ``ALBEDO_POINTS`` evaluations. By ``eval``, not ``sample``:
    Mitsuba 3.9.1's ``mask`` asked to sample its diffuse lobe alone returns
    its null lobe (weight 1), while its ``eval`` is the lobe's, opacity
    included. What a :data:`MIXED` surface's patches reflect: the patch
    model keeps the lobe's mean, not its dependence on the angles
    (plastic's Fresnel factors)."""
    ctx = mi.BSDFContext()
    ctx.type_mask = _DIFFUSE
    m = ALBEDO_SIDE
    n = dr.width(si)
    rounds = max(1, min(m * m, ALBEDO_POINTS // max(n, 1)))
    side = dr.sign(si.wi.z)
    lane = dr.arange(mi.UInt32, n)
    total = dr.zeros(mi.Color3f, n)
    for k in range(rounds):
        index = (lane * rounds + dr.opaque(mi.UInt32, k)) % (m * m)
        x = mi.Float(index) + 0.5
        u = mi.Point2f((mi.Float(index % m) + 0.5) / m, (mi.Float(index // m) + 0.5) / m)
        wi = mi.warp.square_to_cosine_hemisphere(u)
        wo = mi.warp.square_to_cosine_hemisphere(mi.Point2f(_fraction(x * 0.7548777), _fraction(x * 0.5698403)))
        s = mi.SurfaceInteraction3f(si)
        s.wi = mi.Vector3f(wi.x, wi.y, wi.z * side)
        f = mi.Color3f(mi.unpolarized_spectrum(bsdf.eval(ctx, s, mi.Vector3f(wo.x, wo.y, wo.z * side))))
        pdf = mi.warp.square_to_cosine_hemisphere_pdf(wo)  # > 0: the points lie inside the square
        total += dr.select(pdf > 0, f / dr.maximum(pdf, 1e-12), 0.0)
        dr.eval(total)
    return total / rounds


def surface_kind(bsdf) -> int:
    """0 for a BSDF whose lobes are all diffuse reflection, else :data:`DELTA`, :data:`GLOSSY` or
    :data:`MIXED` (a diffuse-reflection lobe beside others, which it samples apart:
    :func:`honours_lobe_mask`; one that cannot is :data:`GLOSSY`, every lobe sampled)."""
    lobes = int(bsdf.flags()) & _LOBES
    if lobes & ~_DIFFUSE == 0:
        return 0
    if is_delta_bsdf(bsdf):
        return DELTA
    if lobes & _DIFFUSE and bsdf.class_name() not in SAMPLED_WHOLE and honours_lobe_mask(bsdf):
        return MIXED
    return GLOSSY


SAMPLED_WHOLE = frozenset({"PolarizedPlastic"})
"""BSDFs with a diffuse lobe that are :data:`GLOSSY` all the same (every lobe sampled): ``pplastic``
samples its diffuse lobe alone (a ``type_mask``) with weights that are not that lobe's (Mitsuba
3.9.1, RGB variants: albedo 1.03 for a ``diffuse_reflectance`` of 0.2, 1.29 at its default), while
its whole-BSDF samples are right."""


def is_delta_bsdf(bsdf) -> bool:
    """Whether every lobe of ``bsdf`` is delta (``Null``, ``DeltaReflection``, ``DeltaTransmission``)."""
    lobes = int(bsdf.flags()) & _LOBES
    return lobes != 0 and lobes & ~_DELTA == 0


def weighted(throughput, value):
    """``throughput * value``; ``value`` where the throughput is None (no delta surface: nothing to weigh)."""
    return value if throughput is None else throughput * value


def _quoted(name: str) -> str:
    """``'name'``, as messages quote a shape's id."""
    return f"'{name}'"


class DeltaShape(NamedTuple):
    """A shape whose BSDF is not only diffuse (``kind``: :data:`DELTA`, :data:`GLOSSY` or :data:`MIXED`)."""

    index: int  # its slot (lines.ShapeSlots): into scene.shapes(), then the shapes of groups per instance
    name: str
    bsdf: str  # the BSDF's id and type, for messages
    kind: int = DELTA
    label: str = ""  # lines.shape_label where the shape has no id (its name is then not in the XML), else ""


class DeltaSurfaces:
    """The delta shapes of a scene whose surfaces ``slots`` numbers
    (:class:`~si_mitsuba.transport.lines.ShapeSlots`; ``shapes``,
    :class:`DeltaShape` each) and the two walks through them: :meth:`walk`
    (the transport's lines) and :meth:`follow` (a camera path)."""

    def __init__(self, slots, shapes):
        self.shapes = tuple(shapes)
        self.slots = slots
        mask = np.zeros(slots.count, dtype=bool)
        mask[[s.index for s in self.shapes if s.kind == DELTA]] = True
        kinds = np.zeros(slots.count, dtype=np.uint32)
        kinds[[s.index for s in self.shapes]] = [s.kind for s in self.shapes]
        self.mask = mi.Bool(mask)
        self.kinds = mi.UInt32(kinds)
        dr.make_opaque(self.mask, self.kinds)
        self.glossy = any(s.kind != DELTA for s in self.shapes)
        """Whether any shape is :data:`GLOSSY` or :data:`MIXED` (the gathered walk and camera path)."""

    def names(self, kinds=(DELTA, GLOSSY, MIXED)) -> str:
        """The shapes (of ``kinds``), for messages: ``'id' (its BSDF)``, or the
        label of a shape without one (its file or a merged mesh's parts, its
        BSDF, where it is)."""
        return ", ".join(s.label or f"{_quoted(s.name)} ({s.bsdf})" for s in self.shapes if s.kind in kinds)

    def kind_at(self, pi: mi.PreliminaryIntersection3f, active) -> mi.UInt32:
        """The kind of the hit ``pi`` (0: diffuse, or no hit)."""
        active = mi.Bool(active) & pi.is_valid()
        return dr.gather(mi.UInt32, self.kinds, self.slots.of(pi, active), active)

    def at(self, pi: mi.PreliminaryIntersection3f, active) -> mi.Bool:
        """Whether the hit ``pi`` lies on a delta shape."""
        active = mi.Bool(active) & pi.is_valid()
        return active & dr.gather(mi.Bool, self.mask, self.slots.of(pi, active), active)

    def walk(self, scene, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool, eps: float, rng: mi.PCG32, visit, state):
        """The line walk of the scene: :meth:`delta_walk` where every shape is :data:`DELTA`, else
        :meth:`gathered_walk`."""
        walk = self.gathered_walk if self.glossy else self.delta_walk
        return walk(scene, o, w, active, eps, rng, visit, state)

    @dr.syntax
    def gathered_walk(self, scene, o, w, active, eps: float, rng: mi.PCG32, visit, state):
        """:meth:`delta_walk` with glossy surfaces (docs/design.md section 5.15).

        The line goes on straight through a :data:`GLOSSY` or :data:`MIXED`
        hit ``g`` as through any surface (``g``'s patches, a mixed surface's,
        exchange as usual; a glossy one has none), so the segments of the
        line keep the uniform measure of lines. Before that, the light ``g``
        reflects by its non-diffuse lobes toward the patch ``i`` the line
        left (the visitor's receiver) is *gathered*: a chain from ``g`` by
        ``bsdf.sample`` (``Radiance`` mode; a mixed surface's diffuse lobe
        masked out, :func:`specular_context`), through delta and glossy
        vertices, until a hit that is diffuse: ``i`` receives the chain's
        weight times the patch radiance met (or the environment where it
        leaves), and at a mixed vertex on the way its patch radiance as well.
        This is one sense only (the patch behind ``i`` on the chain receives
        nothing from ``i``: the chain's end is not uniformly distributed), so
        the weight is doubled: over the step's uniform direction a patch is
        the receiver of its lines half the time. Then the line resumes at
        ``g`` (its search restarts where it left, finds ``g`` again and
        visits it). The visitor is called as ``visit(ray, pi, hit, t, state,
        gathered=(on_chain, escaped, light))``: on lanes ``on_chain`` only
        the receiver gets ``t`` times the light met (``escaped``: the
        environment along ``ray``), and the visitor's state stays; on every
        lane the receiver also gets ``light``, the light of point, spot and
        directional emitters a chain's vertex reflects toward it (one
        emitter sample there, kept where it picked such an emitter: no line
        can meet them, and area emitters are met by the chains). Beyond
        ``ROULETTE_DEPTH`` vertices the line's delta chains and the gathered
        chains go on by :func:`roulette` (a gathered chain that loses it
        ends and the line resumes; a line that loses it ends, as in
        :meth:`delta_walk`). Returns ``(state, t, w)`` as :meth:`delta_walk`."""
        t = mi.Float(0)
        o, w = mi.Point3f(o), mi.Vector3f(w)
        active = mi.Bool(active)
        throughput = mi.Color3f(1)
        carried = mi.Float(1)  # the line's roulette factors so far (delta_walk)
        chain, total = mi.UInt32(0), mi.UInt32(0)
        side = mi.Bool(False)  # on a gathered chain
        side_t = mi.Color3f(0)  # its weight (times 2: one sense)
        depth = mi.UInt32(0)  # its vertices
        mo, mw, mt = mi.Point3f(o), mi.Vector3f(w), mi.Float(0)  # where the line resumes after it
        skip = mi.Bool(False)  # the line's next hit was gathered already
        rng = rng
        state = state
        ctx_line = mi.BSDFContext(mi.TransportMode.Importance)
        ctx_all, ctx_spec = mi.BSDFContext(), specular_context()
        delta_light = int(mi.EmitterFlags.DeltaPosition) | int(mi.EmitterFlags.DeltaDirection)
        lights = any(int(e.flags()) & delta_light for e in scene.emitters())

        while active:
            ray = mi.Ray3f(dr.fma(w, t, o), w)
            pi = scene.ray_intersect_preliminary(ray, coherent=False, active=active)
            hit = active & pi.is_valid()
            kind = self.kind_at(pi, hit)
            capped = total < MAX_LINE_VERTICES
            line = active & ~side
            at_delta = line & hit & (kind == DELTA)
            turn = at_delta & (chain < MAX_DELTA_VERTICES) & capped
            start = line & hit & ((kind == GLOSSY) | (kind == MIXED)) & ~skip & capped
            read = side & hit & ((kind == 0) | (kind == MIXED))
            escaped = side & ~hit
            go_on = side & hit & (kind != 0) & (depth < MAX_GLOSSY_VERTICES) & capped
            sample = turn | start | go_on
            u1 = rng.next_float32(sample)
            u2 = mi.Point2f(rng.next_float32(sample), rng.next_float32(sample))
            gather = start | go_on
            u_rr = rng.next_float32((turn & (chain >= ROULETTE_DEPTH)) | (go_on & (depth >= ROULETTE_DEPTH)))
            u_light = mi.Point2f(rng.next_float32(gather), rng.next_float32(gather)) if lights else None
            ok, weight, o_new, w_new = mi.Bool(False), mi.Color3f(0), mi.Point3f(o), mi.Vector3f(w)
            eta = mi.Float(1)
            light = mi.Color3f(0)
            if sample:
                si = pi.compute_surface_interaction(ray, mi.RayFlags.All, sample)
                bsdf = si.bsdf(ray)
                spec = sample & (kind == MIXED)
                if lights:
                    # The light of point, spot and directional emitters the vertex reflects to the receiver
                    # (which no line can meet; a mixed surface's diffuse part holds it in its first shot).
                    nee = gather & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                    ds, em_weight = scene.sample_emitter_direction(si, u_light, True, nee)
                    nee &= ds.delta & (ds.pdf != 0)
                    wl = si.to_local(ds.d)
                    f = dr.select(
                        spec, bsdf.eval(ctx_spec, si, wl, nee & spec), bsdf.eval(ctx_all, si, wl, nee & ~spec)
                    )
                    reach = dr.select(start, 2.0 * throughput, side_t)
                    light = dr.select(nee, reach * mi.Color3f(mi.unpolarized_spectrum(f)) * em_weight, 0.0)
                bs_a, v_a = bsdf.sample(ctx_line, si, u1, u2, turn)
                bs_b, v_b = bsdf.sample(ctx_all, si, u1, u2, sample & ~turn & ~spec)
                bs_c, v_c = bsdf.sample(ctx_spec, si, u1, u2, spec)
                pdf = dr.select(turn, bs_a.pdf, dr.select(spec, bs_c.pdf, bs_b.pdf))
                wo = dr.select(turn, bs_a.wo, dr.select(spec, bs_c.wo, bs_b.wo))
                value = dr.select(turn, v_a, dr.select(spec, v_c, v_b))
                weight = mi.Color3f(mi.unpolarized_spectrum(value))
                eta = dr.select(turn, 1.0, dr.select(spec, bs_c.eta, bs_b.eta))
                ok = sample & (pdf > 0) & dr.any(weight > 0) & dr.all(dr.isfinite(weight))
                w_new = si.to_world(wo)
                o_new = si.spawn_ray(w_new).o
            # Roulette beyond ROULETTE_DEPTH vertices, as in delta_walk: a line's chain that loses it (or meets a
            # bound) ends the line; a gathered chain that loses it ends, and the line resumes.
            on, factor = roulette(weight, eta, dr.select(turn, chain, depth), u_rr, (turn | go_on) & ok)
            stop = (turn & ok & ~on) | (at_delta & ~turn)
            ok &= start | on
            weight *= factor
            # The line's surfaces (a failed delta sample: opaque and black; a gathered hit: visited on the
            # way back), and the chains' diffuse hits.
            ends = line & hit & ~((turn | start) & ok) & ~stop
            state = visit(
                ray, pi, ends | read, dr.select(side, side_t, throughput), state, gathered=(side, escaped, light)
            )
            enter = start & ok
            moves = (turn | enter | go_on) & ok
            leave = side & ~(go_on & ok)
            carried = dr.select(turn & ok, carried * factor, carried)
            throughput = dr.select(turn & ok, throughput * weight, dr.select(ends, mi.Color3f(carried), throughput))
            throughput = dr.select(stop, 0.0, throughput)
            chain = dr.select(turn & ok, chain + 1, dr.select(ends, 0, chain))
            total = dr.select(moves, total + 1, total)
            side_t = dr.select(enter, 2.0 * throughput * weight, dr.select(go_on & ok, side_t * weight, side_t))
            depth = dr.select(enter, 1, dr.select(go_on & ok, depth + 1, depth))
            skip = dr.select(enter, True, dr.select(line & hit, False, skip))
            mo = dr.select(enter, o, mo)
            mw = dr.select(enter, w, mw)
            mt = dr.select(enter, t, mt)
            t_hit = t + pi.t
            t = dr.select(
                moves, 0.0, dr.select(leave, mt, dr.select(line & hit, t_hit + dr.maximum(eps, t_hit * 2.0**-20), t))
            )
            o = dr.select(moves, o_new, dr.select(leave, mo, o))
            w = dr.select(moves, w_new, dr.select(leave, mw, w))
            active = ((line & hit) | side) & ~stop
            side = (side | enter) & ~leave
        return state, throughput, w

    @dr.syntax
    def delta_walk(
        self, scene, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool, eps: float, rng: mi.PCG32, visit, state
    ):
        """The line walk (:func:`~si_mitsuba.transport.lines.walk_lines`)
        through delta vertices: ``state = visit(ray, pi, hit, t, state)`` at
        every hit that is not a delta vertex, ``t`` the chain's throughput
        since the last such hit (or the line's start) times the line's
        :func:`roulette` factors so far. A line that loses the roulette, or
        meets a bound (``MAX_DELTA_VERTICES``, ``MAX_LINE_VERTICES``), ends
        at that delta hit with ``t = 0``. Returns ``(state, t, w)``: the
        throughput and direction of the segment after the last. ``rng``:
        the lines' random numbers (one stream a line)."""
        t = mi.Float(0)  # distance along the segment where the search resumes
        o, w = mi.Point3f(o), mi.Vector3f(w)
        active = mi.Bool(active)
        throughput = mi.Color3f(1)
        carried = mi.Float(1)  # the line's roulette factors so far: the weight of all it exchanges from here
        chain, total = mi.UInt32(0), mi.UInt32(0)
        rng = rng
        state = state
        ctx = mi.BSDFContext(mi.TransportMode.Importance)

        while active:
            ray = mi.Ray3f(dr.fma(w, t, o), w)
            pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            hit = active & pi.is_valid()
            at_delta = self.at(pi, hit)
            delta = at_delta & (chain < MAX_DELTA_VERTICES) & (total < MAX_LINE_VERTICES)
            u1 = rng.next_float32(delta)
            u2 = mi.Point2f(rng.next_float32(delta), rng.next_float32(delta))
            u_rr = rng.next_float32(delta & (chain >= ROULETTE_DEPTH))
            # The sample where a lane meets a delta surface (a symbolic branch: skipped where none does).
            turn, weight, o_turn, w_turn = mi.Bool(False), mi.Color3f(1), mi.Point3f(o), mi.Vector3f(w)
            if delta:
                si = pi.compute_surface_interaction(ray, mi.RayFlags.All, delta)
                bs, sampled = si.bsdf(ray).sample(ctx, si, u1, u2, delta)
                weight = mi.Color3f(mi.unpolarized_spectrum(sampled))
                turn = delta & (bs.pdf > 0) & dr.any(weight > 0)
                w_turn = si.to_world(bs.wo)
                o_turn = si.spawn_ray(w_turn).o
            # Beyond ROULETTE_DEPTH a chain goes on by roulette; a line that loses it, or meets a bound,
            # ends there (all it would have exchanged from here is what the factor carries on the others).
            on, factor = roulette(weight, 1.0, chain, u_rr, turn)
            stop = (turn & ~on) | (at_delta & ~delta)
            turn &= on
            # Anything else is a surface of the walk (a failed delta sample: opaque and black).
            ends = hit & ~turn & ~stop
            state = visit(ray, pi, ends, throughput, state)
            carried = dr.select(turn, carried * factor, carried)
            throughput = dr.select(turn, throughput * weight * factor, dr.select(ends, mi.Color3f(carried), throughput))
            throughput = dr.select(stop, 0.0, throughput)  # nothing for the environment after the last hit
            chain = dr.select(turn, chain + 1, dr.select(ends, 0, chain))
            total = dr.select(turn, total + 1, total)
            # A turn starts a new segment at the hit; otherwise resume past it, as walk_lines does.
            t_hit = t + pi.t
            o = dr.select(turn, o_turn, o)
            w = dr.select(turn, w_turn, w)
            t = dr.select(turn, 0.0, dr.select(hit, t_hit + dr.maximum(eps, t_hit * 2.0**-20), t))
            active = hit & ~stop
        return state, throughput, w

    def follow(self, scene, ray: mi.Ray3f, active, sampler: mi.Sampler, coherent: bool = True):
        """A camera path from ``ray`` through delta vertices (Mitsuba's
        ``bsdf.sample`` in ``Radiance`` mode, values from ``sampler`` as
        ``path`` takes them) to the first vertex that is not delta:
        ``(ray, pi, active, hit, throughput, through)`` with ``ray`` the last
        segment, ``active`` False where the path died (a failed sample, a
        lost :func:`roulette` beyond ``ROULETTE_DEPTH`` vertices, or longer
        than ``MAX_DELTA_VERTICES``: black) and ``through`` where it passed
        a delta vertex. Nothing of it carries gradients (the loop runs
        with AD suspended): the parameters of delta BSDFs are not
        differentiated (``adjoint.check_gradients`` refuses them), and a
        BSDF call inside the loop would otherwise record the other BSDFs'
        parameters (a virtual call traces every callee), which reverse-mode
        AD cannot take through a symbolic loop."""
        with dr.suspend_grad():
            return self._follow(scene, ray, active, sampler, coherent)

    @dr.syntax
    def _follow(self, scene, ray: mi.Ray3f, active, sampler: mi.Sampler, coherent: bool):
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        throughput = mi.Color3f(1)
        through = mi.Bool(False)
        depth = mi.UInt32(0)
        pi = scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)
        turn = self.at(pi, active)
        ctx = mi.BSDFContext()

        while turn:
            si = pi.compute_surface_interaction(ray, mi.RayFlags.All, turn)
            bs, weight = si.bsdf(ray).sample(ctx, si, sampler.next_1d(turn), sampler.next_2d(turn), turn)
            weight = mi.Color3f(mi.unpolarized_spectrum(weight))
            ok = turn & (bs.pdf > 0) & dr.any(weight > 0) & (depth < MAX_DELTA_VERTICES)
            on, factor = roulette(weight, bs.eta, depth, sampler.next_1d(ok & (depth >= ROULETTE_DEPTH)), ok)
            ok &= on
            active &= ~turn | ok
            throughput = dr.select(ok, throughput * weight * factor, throughput)
            through |= ok
            depth = dr.select(ok, depth + 1, depth)
            ray = dr.select(ok, si.spawn_ray(si.to_world(bs.wo)), ray)
            pi_next = scene.ray_intersect_preliminary(ray, coherent=False, active=ok)
            pi[ok] = pi_next
            turn = self.at(pi, ok)
        hit = active & pi.is_valid()
        return ray, pi, active, hit, throughput, through
