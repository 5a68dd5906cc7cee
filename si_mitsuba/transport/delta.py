"""Delta surfaces: ideal mirrors (``conductor`` without roughness), smooth
and thin dielectrics and ``null`` surfaces, through which lines and camera
paths go on (docs/design.md section 5.14).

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
vertex, which one symbolic loop over a fixed set of lanes cannot. A chain
takes at most ``MAX_DELTA_VERTICES`` vertices, and a line at most
``MAX_LINE_VERTICES`` in all (two mirrors facing each other); where a chain
is cut, or the sample fails (the back of a one-sided mirror), the hit is an
opaque black surface without patches.

What it leaves out: the light of chains longer than the cap; the ``eta^2``
of a diffuse surface *inside* a dielectric (its patches are treated as if
they were in vacuum); emitters on delta surfaces (refused by name).
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

# Delta vertices a chain (between two surfaces that are not delta) takes, and a line in all.
MAX_DELTA_VERTICES = 8
MAX_LINE_VERTICES = 32

# The lobes of a BSDF (sides and modifiers apart).
_LOBES = int(mi.BSDFFlags.All)
_DELTA = int(mi.BSDFFlags.Delta)


def is_delta_bsdf(bsdf) -> bool:
    """Whether every lobe of ``bsdf`` is delta (``Null``, ``DeltaReflection``, ``DeltaTransmission``)."""
    lobes = int(bsdf.flags()) & _LOBES
    return lobes != 0 and lobes & ~_DELTA == 0


def weighted(throughput, value):
    """``throughput * value``; ``value`` where the throughput is None (no delta surface: nothing to weigh)."""
    return value if throughput is None else throughput * value


class DeltaShape(NamedTuple):
    """A shape whose BSDF is delta."""

    index: int  # its slot (lines.ShapeSlots): into scene.shapes(), then the shapes of groups per instance
    name: str
    bsdf: str  # the BSDF's id and type, for messages


class DeltaSurfaces:
    """The delta shapes of a scene whose surfaces ``slots`` numbers
    (:class:`~si_mitsuba.transport.lines.ShapeSlots`; ``shapes``,
    :class:`DeltaShape` each) and the two walks through them: :meth:`walk`
    (the transport's lines) and :meth:`follow` (a camera path)."""

    def __init__(self, slots, shapes):
        self.shapes = tuple(shapes)
        self.slots = slots
        mask = np.zeros(slots.count, dtype=bool)
        mask[[s.index for s in self.shapes]] = True
        self.mask = mi.Bool(mask)
        dr.make_opaque(self.mask)

    def names(self) -> str:
        """The shapes, for messages."""
        return ", ".join(f"'{s.name}' ({s.bsdf})" for s in self.shapes)

    def at(self, pi: mi.PreliminaryIntersection3f, active) -> mi.Bool:
        """Whether the hit ``pi`` lies on a delta shape."""
        active = mi.Bool(active) & pi.is_valid()
        return active & dr.gather(mi.Bool, self.mask, self.slots.of(pi, active), active)

    @dr.syntax
    def walk(self, scene, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool, eps: float, rng: mi.PCG32, visit, state):
        """The line walk (:func:`~si_mitsuba.transport.lines.walk_lines`)
        through delta vertices: ``state = visit(ray, pi, hit, t, state)`` at
        every hit that is not a delta vertex, ``t`` the chain's throughput
        since the last such hit (or the line's start). Returns ``(state, t,
        w)``: the throughput and direction of the segment after the last.
        ``rng``: the lines' random numbers (one stream a line)."""
        t = mi.Float(0)  # distance along the segment where the search resumes
        o, w = mi.Point3f(o), mi.Vector3f(w)
        active = mi.Bool(active)
        throughput = mi.Color3f(1)
        chain, total = mi.UInt32(0), mi.UInt32(0)
        rng = rng
        state = state
        ctx = mi.BSDFContext(mi.TransportMode.Importance)

        while active:
            ray = mi.Ray3f(dr.fma(w, t, o), w)
            pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            hit = active & pi.is_valid()
            delta = self.at(pi, hit) & (chain < MAX_DELTA_VERTICES) & (total < MAX_LINE_VERTICES)
            u1 = rng.next_float32(delta)
            u2 = mi.Point2f(rng.next_float32(delta), rng.next_float32(delta))
            # The sample where a lane meets a delta surface (a symbolic branch: skipped where none does).
            turn, weight, o_turn, w_turn = mi.Bool(False), mi.Color3f(1), mi.Point3f(o), mi.Vector3f(w)
            if delta:
                si = pi.compute_surface_interaction(ray, mi.RayFlags.All, delta)
                bs, sampled = si.bsdf(ray).sample(ctx, si, u1, u2, delta)
                weight = mi.Color3f(mi.unpolarized_spectrum(sampled))
                turn = delta & (bs.pdf > 0) & dr.any(weight > 0)
                w_turn = si.to_world(bs.wo)
                o_turn = si.spawn_ray(w_turn).o
            # Anything else is a surface of the walk (a failed delta sample: opaque and black).
            ends = hit & ~turn
            state = visit(ray, pi, ends, throughput, state)
            throughput = dr.select(turn, throughput * weight, dr.select(ends, 1.0, throughput))
            chain = dr.select(turn, chain + 1, dr.select(ends, 0, chain))
            total = dr.select(turn, total + 1, total)
            # A turn starts a new segment at the hit; otherwise resume past it, as walk_lines does.
            t_hit = t + pi.t
            o = dr.select(turn, o_turn, o)
            w = dr.select(turn, w_turn, w)
            t = dr.select(turn, 0.0, dr.select(hit, t_hit + dr.maximum(eps, t_hit * 2.0**-20), t))
            active = hit
        return state, throughput, w

    @dr.syntax
    def follow(self, scene, ray: mi.Ray3f, active, sampler: mi.Sampler, coherent: bool = True):
        """A camera path from ``ray`` through delta vertices (Mitsuba's
        ``bsdf.sample`` in ``Radiance`` mode, values from ``sampler`` as
        ``path`` takes them) to the first vertex that is not delta:
        ``(ray, pi, active, hit, throughput, through)`` with ``ray`` the last
        segment, ``active`` False where the path died (a failed sample, or
        longer than ``MAX_DELTA_VERTICES``: black) and ``through`` where it
        passed a delta vertex."""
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
            active &= ~turn | ok
            throughput = dr.select(ok, throughput * weight, throughput)
            through |= ok
            depth = dr.select(ok, depth + 1, depth)
            ray = dr.select(ok, si.spawn_ray(si.to_world(bs.wo)), ray)
            pi_next = scene.ray_intersect_preliminary(ray, coherent=False, active=ok)
            pi[ok] = pi_next
            turn = self.at(pi, ok)
        hit = active & pi.is_valid()
        return ray, pi, active, hit, throughput, through
