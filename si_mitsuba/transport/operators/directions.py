"""The random-directions transport operator (the paper's first randomization;
docs/design.md section 5), a
:class:`~si_mitsuba.transport.operators.protocol.TransportOperator`.

One step of the operator takes a few values from the transport's sampler,
turns them into ``D`` directions that are each uniform on the sphere, and
casts for every direction ``w`` an ``N x N`` bundle of parallel lines that
covers the scene's bounding sphere (cell area ``dA = (2R/N)^2``). Each line is
followed through *all* of its intersections in one compiled loop. Between two
consecutive hits ``p`` (first) and ``q`` along ``w`` lies free space: when the
side of ``p`` that faces ``+w`` and the side of ``q`` that faces ``-w`` both
carry patches, ``L_q dA`` goes to ``Phi_p`` and ``L_p dA`` to ``Phi_q`` (so a
bundle transports along ``w`` and ``-w`` at once). The segment in front of a
line's first hit and the one behind its last hit see the environment emitter,
if the scene has one. Then

    (T* L)_i = 2 rho_i Phi_i / (D A_i).

The factor 2: for a patch of area ``A`` and normal ``n``, a bundle along
``w`` with random grid offset meets it, on average, in ``A (n.w)^+ / dA``
lines, so ``E[Phi_i | w] = A_i [ (n.w)^+ L(w) + (n.-w)^+ L(-w) ]`` with
``L(v)`` the radiance arriving from ``v``. With ``w`` uniform on the sphere
(pdf ``1/4pi``) both terms together integrate ``cos`` times incident radiance
over the hemisphere once with weight ``2/4pi``:
``E[Phi_i] = A_i/(2pi) * pi sum_j F_ij L_j``, so ``2 rho_i Phi_i / A_i`` has
mean ``rho_i sum_j F_ij L_j``. ``tests/test_directions.py`` checks the factor
on the two-plate form factor.

Sampler values taken per step (``values_per_step``):

==============  ==========  ======================================================
``directions``  ``offset``  values
==============  ==========  ======================================================
1               jitter      4: ``next_2d`` direction, ``next_2d`` grid offset
1               fixed       2: ``next_2d`` direction (the paper's 2D point)
D > 1           jitter      5: ``next_2d`` + ``next_1d`` rotation, ``next_2d`` offset
D > 1           fixed       3: ``next_2d`` + ``next_1d`` rotation
==============  ==========  ======================================================

``D > 1`` rotates a fixed set of ``D`` well-spread axes (``axis_set``) by one
uniformly random rotation, so every direction of the set is uniform on the
sphere (unbiased) while the set stays stratified; all ``D`` bundles share the
grid offset. ``fixed`` puts the lines at the cell centres of a grid tied to
``w``'s frame: the estimate is then biased by the grid (the count of lines
meeting a patch is not its projected area on average); the bias shrinks as
the lines get denser than the patches.

Stiffness and the default ``D = 6``. With uniform radiance, one step
multiplies a patch's reflected light by ``(2/D) sum_k |n . w_k|``: mean 1,
but for one direction it ranges over [0, 2] (std 0.58) and the product over
the ``1/(1-rho)`` steps a closed scene remembers makes the iterates swing by
large factors. Three orthogonal axes give std 0.10, the six axes of the
icosahedron 0.04 (for a cube's total projected area: 0.076 against 0.015),
at less than twice the step cost of three (``benchmarks/bench_integrator.py``
compares them at equal cost on the closed cube furnace). The lowest
per-step variance at a cost that still buys enough steps to wear off the
start-up bias: ``DEFAULT_DIRECTIONS = 6``, what a pinned ``lines`` gets.

The pace rule (:func:`pace`). The integrator's default picks ``N`` from
the patch size and fills a budget of lines per step with directions: at a
fixed cost per step, which patches a step reaches is decided by ``D``
draws, so many small bundles spread the step's noise over directions where
a few fine ones make it directional; ``N`` stays fine enough that a bundle
still crosses every patch facing it about once.

Lines whose offset misses the disc of the bounding sphere are never traced.
Hits closer than ``eps`` along a line (``eps = 2^-16`` times the scene's
size) count as one: a line through an edge of two triangles, or through
coincident (coplanar, touching) faces, is counted once.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_choice, check_int
from ..delta import weighted
from ..environment import environment_radiance
from ..lines import SceneExtent, SceneLink, bare_walk, walk_lines
from .protocol import lane_streams

OFFSETS = ("jitter", "fixed")

# Bundles per step: the icosahedron's six axes (see "Stiffness" above); what
# RandomDirections takes when it is given no count (the integrator's default
# is the pace rule).
DEFAULT_DIRECTIONS = 6

# The pace rule (``pace``): lines across a typical patch edge, the clamp of
# the bundle resolution, and the lines per step the directions fill. Below
# LINES_MIN lines a bundle's neighbouring lines (neighbouring SIMD lanes) lie
# so far apart that the walk loses its coherence and each line costs more.
LINES_PER_EDGE = 1.0
LINES_MIN, LINES_MAX = 48, 1024
DEFAULT_LINE_BUDGET = 6 * 256 * 256

# Largest float32 below 1: a sequence such as rand() can return exactly 1.
_ONE_MINUS_EPS = float(np.nextafter(np.float32(1), np.float32(0)))


def clamp_unit(u):
    """Clamp sampler values to [0, 1): generators such as ``rand`` return 1."""
    return dr.clip(u, 0.0, _ONE_MINUS_EPS)


def opaque_literals(*values) -> None:
    """Make opaque those of ``values`` (Dr.Jit arrays or None) that hold a
    literal in some component (a sampler of wavefront 1 may hand those out:
    arithmetic on them would be folded into the kernels, one kernel per
    value); the others are left pending."""
    for value in values:
        if value is None:
            continue
        parts = [value[k] for k in range(len(value))] if dr.depth_v(value) > 1 else [value]
        if any(p.state == dr.VarState.Literal for p in parts):
            dr.make_opaque(value)


def uniform_direction(u: mi.Point2f) -> mi.Vector3f:
    """A uniform direction on the sphere from ``u`` in [0, 1]^2."""
    return mi.warp.square_to_uniform_sphere(clamp_unit(u))


def axis_set(count: int) -> np.ndarray:
    """``count`` well-spread axes (unit vectors, one per antipodal pair), as a
    ``(count, 3)`` array: the z axis for 1, the coordinate axes for 3, the cube
    diagonals for 4, the icosahedron's vertex axes for 6, else a spherical
    Fibonacci set on the upper hemisphere."""
    count = check_int(count, "axis_set: parameter count (directions)", 1)
    if count == 1:
        a = np.array([[0.0, 0.0, 1.0]])
    elif count == 3:
        a = np.eye(3)
    elif count == 4:
        a = np.array([[1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], dtype=float)
    elif count == 6:
        g = (1 + 5**0.5) / 2
        a = np.array([[0, 1, g], [0, 1, -g], [1, g, 0], [1, -g, 0], [g, 0, 1], [-g, 0, 1]], dtype=float)
    else:
        k = np.arange(count) + 0.5
        z = 1 - k / count
        phi = k * math.pi * (3 - 5**0.5)
        r = np.sqrt(1 - z * z)
        a = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def uniform_rotation(u: mi.Point2f, u3: mi.Float) -> mi.Matrix3f:
    """A uniformly random rotation from three values (Shoemake's unit
    quaternion: uniform on S^3, hence uniform on SO(3))."""
    u, u3 = clamp_unit(u), clamp_unit(u3)
    r1, r2 = dr.sqrt(1 - u.x), dr.sqrt(u.x)
    s1, c1 = dr.sincos(dr.two_pi * u.y)
    s2, c2 = dr.sincos(dr.two_pi * u3)
    q = mi.Quaternion4f(r1 * s1, r1 * c1, r2 * s2, r2 * c2)
    return dr.quat_to_matrix(mi.Matrix3f, q)


# ------------------------------------------------------------ the pace rule
def typical_patch_edge(areas) -> float:
    """``h``: the square root of the median area of the patches of nonzero
    area (a triangle's or cell's side up to a shape factor near 1). The
    median, not the mean: a few large cells of a sparse shape or many tiny
    triangles of a fine mesh do not move it."""
    a = np.asarray(areas, dtype=np.float64).ravel()
    a = a[np.isfinite(a) & (a > 0)]
    return math.sqrt(float(np.median(a))) if a.size else 0.0


def pace(
    patch_edge: float,
    diameter: float,
    budget: int = DEFAULT_LINE_BUDGET,
    *,
    lines: int | None = None,
    directions: int | None = None,
) -> tuple[int, int]:
    """``(lines, directions)`` of a step: each given one as it is, the others
    by the rule.

    ``lines = ceil(LINES_PER_EDGE * diameter / patch_edge)``, clamped to
    ``[LINES_MIN, LINES_MAX]``: a bundle covers the bounding sphere's
    diameter with ``lines`` lines, so their spacing is ``patch_edge /
    LINES_PER_EDGE`` and a patch of edge ``h`` facing the bundle is crossed
    by about ``LINES_PER_EDGE^2 cos`` lines of each bundle (about one). Fewer
    lines per patch and whether a patch is reached in a step becomes a coin
    toss;
    more and the lines of one bundle repeat what their neighbours saw while
    the step has room for fewer directions, whose noise is what the
    patches' error is made of.

    ``directions``: with the rule's ``lines``, ``max(1, round(budget /
    lines^2))``, the bundles fill the budget of lines per step (the budget
    fixes the step's cost, so the rule trades bundle resolution against
    directions at equal time); with ``lines`` given, ``DEFAULT_DIRECTIONS``
    as before the rule, so a pinned bundle keeps its cost per step.

    A ``patch_edge`` or ``diameter`` that is not a positive finite number
    (no patches) gives ``LINES_MIN``."""
    budget = check_int(budget, "parameter line_budget (lines per step)", 1)
    ruled = lines is None
    if ruled:
        ratio = diameter / patch_edge if patch_edge > 0 and math.isfinite(patch_edge) else math.nan
        if not (math.isfinite(ratio) and ratio > 0):
            lines = LINES_MIN
        else:
            lines = int(min(max(math.ceil(LINES_PER_EDGE * ratio - 1e-9), LINES_MIN), LINES_MAX))
    lines = check_int(lines, "parameter lines (the bundle is lines x lines)", 1)
    if directions is None:
        directions = max(1, int(round(budget / (lines * lines)))) if ruled else DEFAULT_DIRECTIONS
    return lines, check_int(directions, "parameter directions (bundles per step)", 1)


def scene_pace(
    scene: mi.Scene,
    atlas,
    budget: int = DEFAULT_LINE_BUDGET,
    *,
    lines: int | None = None,
    directions: int | None = None,
) -> tuple[int, int]:
    """:func:`pace` with the patch edge of ``atlas`` and the diameter of the
    sphere the bundles of its scene cover (``scene``: unused, kept for callers)."""
    if lines is not None and directions is not None:
        return pace(1.0, 1.0, budget, lines=lines, directions=directions)
    return pace(typical_patch_edge(atlas.area64), 2 * atlas.extent.radius, budget, lines=lines, directions=directions)


def values_per_step(directions: int, offset: str) -> int:
    """How many sampler values one step takes (table in the module docstring)."""
    return (2 if directions == 1 else 3) + (2 if offset == "jitter" else 0)


class RandomDirections:
    """The random-directions operator ``T*`` of one scene and patch atlas
    (the protocol: :class:`~si_mitsuba.transport.operators.protocol.TransportOperator`;
    its state is the patches). ``lines``: ``N`` of the ``N x N`` bundles;
    ``directions``: ``D`` bundles per step; ``offset``: ``jitter`` or
    ``fixed`` (module docstring)."""

    def __init__(
        self, scene: mi.Scene, atlas, lines: int = 256, directions: int = DEFAULT_DIRECTIONS, offset: str = "jitter"
    ):
        self.lines = check_int(lines, "parameter lines (the bundle is lines x lines)", 1)
        self.directions = check_int(directions, "parameter directions (bundles per step)", 1)
        self.offset = check_choice(offset, "parameter offset", OFFSETS)
        # The scene through the atlas's link (lines.SceneLink), its extent the atlas's.
        self.link: SceneLink = atlas.link
        self.atlas = atlas
        extent: SceneExtent = atlas.extent
        self.center, self.radius, self.eps = extent.center, extent.radius, extent.eps
        self.cell_area = (2 * self.radius / self.lines) ** 2
        self.axes = mi.Vector3f(*[axis_set(self.directions)[:, k].astype(np.float32) for k in range(3)])
        self.environment = self.link.scene.environment()

        # 2 rho / (D A) per patch; a patch of zero area (never produced by
        # the atlas, guarded all the same) receives nothing.
        area64 = np.asarray(atlas.area64, dtype=np.float64)
        inv = np.divide(2.0 / self.directions, area64, out=np.zeros_like(area64), where=area64 > 0)
        inv = np.minimum(inv, np.finfo(np.float32).max)
        # 2 / (D A) alone (the unit radiance's gain: it carries no rho).
        self.line_gain = mi.Float(inv.astype(np.float32))
        self.gain = atlas.rho * self.line_gain
        dr.eval(self.gain, self.line_gain)

    pairs = True  # apply_pair

    @property
    def bundles(self) -> RandomDirections:
        return self

    @property
    def scene(self) -> mi.Scene:
        return self.link.scene

    def follower(self) -> RandomDirections:
        """The operator for the tangent iteration and the gradients' chain: this one."""
        return self

    @property
    def adjoint_operator(self) -> RandomDirections:
        """The operator whose :meth:`apply_transposed` the adjoint iteration steps: this one."""
        return self

    def with_directions(self, directions: int) -> RandomDirections:
        """This operator with ``directions`` bundles a step (the same lines, offset and scene)."""
        return type(self)(self.scene, self.atlas, self.lines, directions, self.offset)

    @property
    def values_per_step(self) -> int:
        return values_per_step(self.directions, self.offset)

    def emission(self) -> mi.Color3f:
        return self.atlas.emission

    @property
    def lines_per_step(self) -> int:
        return self.lines * self.lines * self.directions

    # ------------------------------------------------------------ the step
    def draw(self, sampler: mi.Sampler):
        """One step's random values: the ``D`` directions and the grid offset,
        evaluated with the sampler's next state (one kernel a width: one
        lane, and with ``D > 1`` the ``D`` directions), so that the compiled
        kernels are reused every step."""
        dirs, jitter = drawn = self.draw_pending(sampler)
        dr.eval(dirs, jitter)
        return drawn

    def draw_pending(self, sampler: mi.Sampler):
        """:meth:`draw` not yet evaluated: for a wrapper that draws more
        values after these and evaluates them all in one kernel (what is
        pending is the sampler's scheduled state and arithmetic on it)."""
        u = mi.Point2f(sampler.next_2d())
        u3 = mi.Float(sampler.next_1d()) if self.directions > 1 else None
        jitter = mi.Point2f(sampler.next_2d()) if self.offset == "jitter" else mi.Point2f(0.5, 0.5)
        # The sampler's state must be evaluated with its values, or the next
        # step's kernel replays every earlier draw.
        sampler.schedule_state()
        # A sampler of wavefront 1 may hand out literals: made opaque before
        # any arithmetic, or each step compiles its own kernel. Values that
        # are not literals are computed in the kernel that evaluates the
        # directions (an opaque copy of them would be a kernel of its own).
        opaque_literals(u, u3, jitter)
        if self.directions == 1:
            dirs = uniform_direction(u)
        else:
            dirs = uniform_rotation(u, u3) @ self.axes
        return mi.Vector3f(dirs), clamp_unit(jitter)

    def bundle(self, dirs: mi.Vector3f, jitter: mi.Point2f):
        """Origins, directions and mask of the ``D * N * N`` lines of one step."""
        n = self.lines
        idx = dr.arange(mi.UInt32, self.lines_per_step)
        which, cell = idx // (n * n), idx % (n * n)
        w = dr.gather(mi.Vector3f, dirs, which)
        e1, e2 = mi.coordinate_system(w)
        h = 2 * self.radius / n
        x = (mi.Float(cell % n) + jitter.x) * h - self.radius
        y = (mi.Float(cell // n) + jitter.y) * h - self.radius
        # Lines outside the disc of the bounding sphere cannot meet the scene.
        active = dr.fma(x, x, y * y) <= self.radius * self.radius
        o = self.center + x * e1 + y * e2 - w * (1.01 * self.radius)
        return mi.Point3f(o), w, active

    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        return self.gain * self.flux(L, *self.bundle(*self.draw(sampler)))

    def apply_transposed(self, mu: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        """``(T*)^T mu`` for one step (:mod:`~si_mitsuba.transport.gradients.adjoint`):
        the step's lines from ``sampler``, carrying ``k mu`` by
        :meth:`transposed_flux` (without the environment's light)."""
        return self.transposed_flux(self.gain * mu, *self.bundle(*self.draw(sampler)))

    def apply_pair(self, L: mi.Color3f, direct: mi.Color3f, sampler: mi.Sampler):
        """``(T* L, T* direct)``: one step's operator applied to ``L`` and to
        ``direct`` (the area emission: what the step's lines carry of it is the
        direct light each patch reflects) along the same lines, in one walk.
        ``T*`` is linear, so the mean of ``T*_m Le_area`` over the steps is the
        direct part of the solution's mean (the ``smooth`` display's
        accumulator); the environment's light, direct too, enters both."""
        phi, phi_direct = self.flux(L, *self.bundle(*self.draw(sampler)), direct=direct)
        return self.gain * phi, self.gain * phi_direct

    def apply_unit(self, L: mi.Color3f, sampler: mi.Sampler, direct: mi.Color3f | None = None):
        """``(T* L, z)`` (with ``direct``: ``(T* L, T* direct, z)``) along one
        step's lines: ``z = 2 Phi_1 / (D A)`` per patch, the step's estimate
        of ``1 - e`` (``E[z_i] = 1 - e_i``, the cosine-weighted share of the
        patch's hemisphere that sees a patch), from the same walk
        (:meth:`flux` with ``unit``)."""
        return self.transport_unit(L, self.draw(sampler), direct)

    def transport_unit(self, L: mi.Color3f, drawn, direct: mi.Color3f | None = None):
        """:meth:`apply_unit` along the lines of ``drawn`` (what :meth:`draw`
        returned): the walk after the draw, for a caller that queues work
        between the two (what is pending then is computed in the walk's
        first kernel over the patches)."""
        out = self.flux(L, *self.bundle(*drawn), direct=direct, unit=True)
        return (*(self.gain * phi for phi in out[:-1]), self.line_gain * out[-1])

    # ------------------------------------------------------------ the line walk

    def flux(
        self,
        L: mi.Color3f,
        o: mi.Point3f,
        w: mi.Vector3f,
        active: mi.Bool,
        direct: mi.Color3f | None = None,
        unit: bool = False,
    ):
        """``Phi`` per patch: the radiance each patch receives along the lines,
        times the cell area. With ``direct`` (a second radiance over the
        patches), ``(Phi, Phi_direct)``: the same lines carry both, in one
        walk (:meth:`apply_pair`). With ``unit``, also (last) ``Phi_1``
        (``mi.Float``): the flux of the unit radiance on every patch along
        the same lines, i.e. ``dA`` times the lines that reach the patch
        from another patch, carried in the fourth float of the packet
        ``L`` already fills (no access of its own; the control variate's
        ``T* 1``, :mod:`.control`)."""
        return self._flux(L, o, w, active, direct, self._walk, unit)

    def transposed_flux(self, L: mi.Color3f, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool) -> mi.Color3f:
        """``Phi^T`` along the lines: the transpose of :meth:`flux`'s linear
        part, ``dA (S + G)^T L``, on the same lines (the gradients' adjoint
        step, :mod:`~si_mitsuba.transport.gradients.adjoint`). ``S`` (the
        free segments, straight or through delta chains, which carry light
        both ways with one weight) is symmetric; ``G`` (a glossy hit's
        gathered chain: its receiver ``i`` gets ``t L_k`` from the diffuse
        or mixed hit ``k`` it reads, one sense only) is not, so on a gathered
        chain ``k`` receives ``t L_i`` instead. What does not depend on ``L``
        (the environment's light, the point lights a chain's vertex
        reflects) is left out: it belongs to the source, not to the linear
        map."""
        return self._flux(L, o, w, active, None, self._walk, transposed=True)

    def _walk(self, o, w, active, visit, state):
        """``(state, throughput, w)`` after the straight walk of the lines
        (``throughput`` None: the lines carry radiance unchanged)."""

        def straight(ray, pi, hit, state):
            return visit(ray, pi, hit, None, state)

        return walk_lines(self.scene, o, w, active, self.eps, straight, state), None, w

    def _flux(self, L, o, w, active, direct, walk, unit=False, transposed=False):
        """:meth:`flux` along the walk ``walk`` (:meth:`_walk`'s signature);
        with ``transposed``, :meth:`transposed_flux` (no ``direct``, no ``unit``).
        The walk records nothing for AD, whoever calls it (the operator is
        never differentiated, design 5.13): its BSDF calls (a delta or glossy
        chain's) trace every registered instance, and would otherwise record
        any live scene's parameters that have gradients enabled into nodes
        of the walk's loop that outlive it, which a later forward pass then
        meets outside its virtual calls' ``dr.isolate_grad()`` scope."""
        with dr.suspend_grad():
            return self._walked_flux(L, o, w, active, direct, walk, unit, transposed)

    def _walked_flux(self, L, o, w, active, direct, walk, unit, transposed):
        """:meth:`_flux`'s walk, AD suspended by the caller."""
        atlas, dA = self.atlas, self.cell_area
        if atlas.count == 0:  # nothing reflects or emits: nothing to carry
            empty = dr.zeros(mi.Color3f, 0)
            out = (empty,) if direct is None else (empty, dr.zeros(mi.Color3f, 0))
            out += (dr.zeros(mi.Float, 0),) if unit else ()
            return out[0] if len(out) == 1 else out
        # Inside the walk the radiance (times dA) and Phi are kept packed, four
        # floats per patch: each gather and scatter-add of a hit is then one
        # packet access of a patch's colour instead of three separate ones
        # (the scatter-adds are what a step spends beyond the bare walk). The
        # loop carries the patch behind, not its radiance: a gather from the
        # small table is cheaper than four more floats of loop state. With a
        # second radiance the two are interleaved (row 2p: L, row 2p + 1:
        # direct), so a hit's two packets lie side by side in memory.
        rows = 1 if direct is None else 2
        fourth = dA if unit else 0.0  # the unit radiance rides in the packet's spare float
        L4 = pack_rgb(L * dA, fourth) if direct is None else pack_rgb_pair(L * dA, direct * dA, fourth)
        phi = dr.zeros(mi.Float, 4 * rows * atlas.count)
        env = self.environment is not None and not transposed
        env_behind = environment_radiance(self.environment, -w, active) * dA if env else None
        # The direct row moves only what emitting patches send (few of them): its gather and
        # scatter-add are masked to those, so the second row costs little beyond a lookup.
        emits = None if direct is None else (direct[0] > 0) | (direct[1] > 0) | (direct[2] > 0)

        def exchange(into, source, ok, throughput):
            # Phi[into] += (the table's rows of) L[source] (times the throughput between), for every row.
            for r in range(rows):
                if r == 1:
                    ok = ok & dr.gather(mi.Bool, emits, source, ok)
                sent = dr.gather(mi.Vector4f, L4, source * rows + r, ok)
                if throughput is not None:
                    sent *= _rgb0(throughput)
                dr.scatter_reduce(dr.ReduceOp.Add, phi, sent, into * rows + r, ok)

        def receive(into, radiance, ok):
            # Phi[into] += radiance in every row: light from the environment is direct in both.
            for r in range(rows):
                dr.scatter_reduce(dr.ReduceOp.Add, phi, _rgb0(radiance), into * rows + r, ok)

        def visit(ray, pi, hit, throughput, state, gathered=None):
            first, prev, prev_ok = state
            # The side the line arrives on faces the segment behind the hit,
            # the other side the segment ahead.
            arrive, arrive_ok, ahead, ahead_ok = atlas.lookup_sides(pi, ray, hit)
            arrive_ok &= hit
            ahead_ok &= hit
            # On a gathered chain (DeltaSurfaces.gathered_walk) only the receiver, the patch behind, gets light.
            line = hit if gathered is None else hit & ~gathered[0]

            # ------------------------------------------------------------ exchange across the segment behind
            pair = arrive_ok & prev_ok
            if transposed:  # a gathered chain's hit receives from its receiver instead
                exchange(prev, arrive, pair & line, throughput)
                exchange(arrive, prev, pair, throughput)
            else:
                exchange(prev, arrive, pair, throughput)
                exchange(arrive, prev, pair & line, throughput)
            if env:
                receive(arrive, weighted(throughput, env_behind), arrive_ok & first & line)
                if gathered is not None:
                    escaped = gathered[1] & prev_ok
                    receive(prev, throughput * environment_radiance(self.environment, ray.d, escaped) * dA, escaped)

            if gathered is not None and not transposed:  # point lights reflected to the receiver by a chain's vertex
                light = gathered[2]
                receive(prev, light * dA, prev_ok & dr.any(light > 0))

            # ------------------------------------------------------------ the hit becomes the segment's start
            prev = dr.select(line, ahead, prev)
            prev_ok = dr.select(line, ahead_ok, prev_ok)
            if env:
                first = first & ~line
            return first, prev, prev_ok

        state = (
            mi.Bool(True) if env else None,  # no hit yet on this line (read only with an environment)
            mi.UInt32(0),  # patch facing the segment ahead of the last hit
            mi.Bool(False),
        )  # ... and whether that side has a patch
        state, throughput, w_end = walk(o, w, active, visit, state)

        if env:
            # The side facing +w at a line's last hit sees the environment.
            _, prev, prev_ok = state
            L_ahead = environment_radiance(self.environment, w_end, prev_ok) * dA
            receive(prev, weighted(throughput, L_ahead), prev_ok)
        out = (unpack_rgb(phi, atlas.count, rows, 0),)
        if direct is not None:
            out += (unpack_rgb(phi, atlas.count, rows, 1),)
        if unit:
            out += (dr.gather(mi.Float, phi, dr.arange(mi.UInt32, atlas.count) * (4 * rows) + 3),)
        return out[0] if len(out) == 1 else out

    def hit_counts(self, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool) -> mi.UInt32:
        """The bare walk: the number of hits of each line (no patches, no transport)."""
        return bare_walk(self.scene, o, w, active, self.eps)


class DeltaDirections(RandomDirections):
    """:class:`RandomDirections` in a scene with delta surfaces
    (:mod:`~si_mitsuba.transport.delta`): the lines go on through them, and
    the patches before and after a chain exchange radiance times the chain's
    throughput, both ways. One more sampler value a step: the seed of the
    lines' own random numbers (a PCG32 stream a line), which choose the
    branch at each dielectric."""

    @property
    def values_per_step(self) -> int:
        return values_per_step(self.directions, self.offset) + 1

    def draw(self, sampler: mi.Sampler):
        dirs, jitter = super().draw_pending(sampler)
        seed = mi.Float(sampler.next_1d())
        sampler.schedule_state()
        opaque_literals(seed)
        dr.eval(dirs, jitter, seed)
        return dirs, jitter, seed

    def bundle(self, dirs: mi.Vector3f, jitter: mi.Point2f, seed: mi.Float):
        """Origins, directions, mask and the seed of the lines' random numbers."""
        return (*super().bundle(dirs, jitter), seed)

    def flux(self, L, o, w, active, seed, direct=None, unit=False):
        return self._flux(L, o, w, active, direct, self._delta_walk(seed), unit)

    def transposed_flux(self, L, o, w, active, seed):
        return self._flux(L, o, w, active, None, self._delta_walk(seed), transposed=True)

    def _delta_walk(self, seed):
        """The walk through the delta and glossy surfaces (``DeltaSurfaces.walk``), the lines' random numbers
        from ``seed``: the same chains for every call with the same lines."""

        def walk(o, w, active, visit, state):
            rng = lane_streams(clamp_unit(seed), dr.width(o))
            return self.atlas.delta.walk(self.scene, o, w, active, self.eps, rng, visit, state)

        return walk


# ------------------------------------------------------------ packed colours
def _rgb0(c, fourth=0.0) -> mi.Vector4f:
    return mi.Vector4f(c[0], c[1], c[2], fourth)


def pack_rgb(c: mi.Color3f, fourth=0.0) -> mi.Float:
    """``c`` as one flat array of four floats per entry (r, g, b, ``fourth``),
    the layout of a packet gather or scatter of ``mi.Vector4f``. Every float
    is written, so the array starts uncleared (no memset of its own)."""
    n = dr.width(c)
    flat = dr.empty(mi.Float, 4 * n)
    dr.scatter(flat, _rgb0(c, fourth), dr.arange(mi.UInt32, n))
    return flat


def pack_rgb_pair(a: mi.Color3f, b: mi.Color3f, fourth=0.0) -> mi.Float:
    """``a`` and ``b`` interleaved in the :func:`pack_rgb` layout: entry ``i``
    of ``a`` in packet ``2 i`` (``fourth`` in its spare float), of ``b`` in
    packet ``2 i + 1`` (every float written, as :func:`pack_rgb`'s)."""
    n = dr.width(a)
    flat = dr.empty(mi.Float, 8 * n)
    index = dr.arange(mi.UInt32, n)
    dr.scatter(flat, _rgb0(a, fourth), 2 * index)
    dr.scatter(flat, _rgb0(b), 2 * index + 1)
    return flat


def unpack_rgb(flat: mi.Float, n: int, rows: int = 1, row: int = 0) -> mi.Color3f:
    """The ``n`` colours of a :func:`pack_rgb` layout (``rows`` > 1: row
    ``row`` of an interleaved one, :func:`pack_rgb_pair`)."""
    v = dr.gather(mi.Vector4f, flat, dr.arange(mi.UInt32, n) * rows + row)
    return mi.Color3f(v.x, v.y, v.z)
