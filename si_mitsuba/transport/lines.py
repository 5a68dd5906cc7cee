"""The lowest layer of the transport: the scene a transport works on, its
extent, and the line walk every operator, the start and the displays use
(docs/design.md section 2).

:class:`SceneLink` is how a transport holds its scene. A scene loaded with
its own ``<integrator type="stochastic_iteration">`` holds the integrator,
and the integrator holds the transport: if the transport held the scene too,
the cycle would run through Mitsuba's C++ objects, which Python's collector
cannot see, and no such scene would ever be freed (a process loading many
scenes kept them all). For such a scene the link holds it only during a
call (:meth:`SceneLink.bound`); for any other it holds it as a plain
reference.

:class:`SceneExtent` is the scene's bounding box, the sphere the line
bundles cover and ``eps``, the distance along a line within which hits are
one: computed once, when the atlas is built, and held by it.

:func:`shape_name` and :func:`shape_label` name a shape as the user finds
it in the scene's XML: its id, else its file, type, BSDF and place (a mesh
Mitsuba merged by its parts' files); :func:`member_label` a shape of a
shape group with its group and the instance that places it.

:class:`ShapeSlots` numbers the surfaces a hit can be on: the scene's
shapes, then the shapes of every instance's group, instance by instance
(a hit on an instance reports the shape's index within its group), so that
tables indexed by shape give each instance entries of its own.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import TransportError

# Hits closer than this fraction of the scene's size along a line are one hit.
_EPS_SCALE = 2.0**-16


# ------------------------------------------------------------ the scene
class SceneLink:
    """The scene of one transport (module docstring): held by a plain
    reference until :meth:`release`, then only inside :meth:`bound`."""

    def __init__(self, scene: mi.Scene):
        self._scene = scene
        self._held = True
        # What tells the scene apart once it is no longer held: its address
        # and its shapes and sensors (held: a new scene at a freed scene's
        # address has shapes of its own).
        self._id = id(scene)
        self._parts = (tuple(scene.shapes()), tuple(scene.sensors()))

    @staticmethod
    def of(scene) -> SceneLink:
        """``scene`` if it is a link already, else a link that holds it."""
        return scene if isinstance(scene, SceneLink) else SceneLink(scene)

    @property
    def scene(self) -> mi.Scene:
        """The scene; outside :meth:`bound` a released link has none."""
        if self._scene is None:
            raise TransportError(
                "stochastic_iteration: this transport belongs to a scene that holds its integrator (its own "
                "<integrator>), which it holds only during a call (a reference would keep the scene alive "
                "forever); call it inside `with integrator.in_scene(scene):`"
            )
        return self._scene

    @property
    def held_scene(self) -> mi.Scene | None:
        """The scene while it is held by a plain reference, else None."""
        return self._scene if self._held else None

    def release(self) -> None:
        """Hold the scene only during calls from now on."""
        self._held = False
        self._scene = None

    def is_for(self, scene: mi.Scene) -> bool:
        """Whether ``scene`` is this link's scene."""
        if self._held:
            return scene is self._scene
        return id(scene) == self._id and self._parts == (tuple(scene.shapes()), tuple(scene.sensors()))

    @staticmethod
    def sensor(scene: mi.Scene, sensor) -> mi.Sensor:
        """The Sensor ``sensor`` names: one of the scene's by index, or itself
        (what ``mi.render``'s ``sensor`` argument may be)."""
        return scene.sensors()[sensor] if isinstance(sensor, int) else sensor

    @contextmanager
    def bound(self, scene: mi.Scene):
        """The scene held for the duration of a call (a no-op while held)."""
        if self._held:
            yield self
            return
        before, self._scene = self._scene, scene
        try:
            yield self
        finally:
            self._scene = before


def view_key(view):
    """The key of a view in a round and of its adjoint iterate: a Sensor by
    its identity, anything else (a surface objective's ``("surface", names)``)
    by its value."""
    return id(view) if isinstance(view, mi.Sensor) else view


def shape_name(shape) -> str:
    """A short name of ``shape`` (its record's ``name``): its id; else the
    file it was loaded from; for a mesh Mitsuba merged from meshes that share
    a BSDF (an optimised load does so and drops their ids),
    ``merged mesh of BSDF '...'``; else its type and BSDF. Messages use
    :func:`shape_label`, which says more."""
    if shape.id():
        return shape.id()
    if is_instance(shape):
        return f"instance of shape group '{plugin_name(shape)}'"
    bsdf = _bsdf_name(shape)
    parts = _merged_parts(shape)
    if parts is not None:
        return f"merged mesh of BSDF {bsdf}"
    file = _file_name(shape)
    return file if file else f"{shape_kind(shape)} of BSDF {bsdf}"


def shape_label(shape) -> str:
    """``shape`` as a message names it, so that the user finds it in the
    scene's XML: ``shape 'id'``; without an id, the file it came from (for
    a mesh Mitsuba merged, the files of its parts and how to keep them
    apart), its type and BSDF, and where it is (its bounding box's centre)."""
    if shape.id():
        return f"shape '{shape.id()}'"
    box = shape.bbox()
    centre = ", ".join(f"{0.5 * (float(a) + float(b)):.3g}" for a, b in zip(box.min, box.max))
    around = f", around ({centre})" if box.valid() else ""
    if is_instance(shape):
        return f"instance of shape group '{plugin_name(shape)}' (no id{around})"
    bsdf = _bsdf_name(shape)
    where = f", BSDF {bsdf}{around}"
    parts = _merged_parts(shape)
    if parts is not None:
        named = [f"'{p}'" for p in parts if p]
        unnamed = len(parts) - len(named)
        listed = ", ".join(named + ([f"{unnamed} unnamed"] if unnamed else []))
        return (
            f"the mesh Mitsuba merged from {len(parts)} meshes that share a BSDF ({listed}{where}; "
            f"the merge drops their ids: mi.load_file(..., optimize=False) keeps them apart)"
        )
    file = _file_name(shape)
    source = f" from file '{file}'" if file else ""
    if shape.class_name() == "SerializedMesh" and "@" in file:  # Mitsuba names it file@shape_index
        file, index = file.rsplit("@", 1)
        source = f" from file '{file}' (shape_index {index})"
    return f"{shape_kind(shape)} shape{source} (no id{where})"


def is_instance(shape) -> bool:
    """Whether ``shape`` is an instance of a shape group."""
    return shape.class_name() == "Instance"


def _bsdf_name(shape) -> str:
    """The shape's BSDF as a message names it: its id, else its type."""
    bsdf = shape.bsdf()
    if bsdf is None:
        return "none"
    return f"'{bsdf.id()}'" if bsdf.id() else f"of type {bsdf.class_name()}"


def plugin_name(shape) -> str:
    """The ``name`` a shape prints (a mesh's file, a merged mesh's parts' names, a shape group's id), or ''."""
    # The shape's own fields are indented by two spaces (nested objects by more).
    match = re.search(r'^ {2,4}name = "(.*)",?$', str(shape), re.MULTILINE)
    return match.group(1) if match else ""


def _file_name(shape) -> str:
    """The file a mesh was loaded from ('' for a shape of no file)."""
    if not shape.class_name().endswith("Mesh") or shape.class_name() == "Mesh":
        return ""
    return plugin_name(shape)


def _merged_parts(shape):
    """The names of the parts of a mesh Mitsuba merged (files; '' for a part
    without one), or None for a shape that is not such a mesh."""
    if shape.class_name() != "Mesh" or shape.id():
        return None
    name = plugin_name(shape)
    return [p.strip() for p in name.split(" + ")] if " + " in name else None


def shape_kind(shape) -> str:
    """A shape's plugin type as the XML writes it (``obj``, ``rectangle``, ``bsplinecurve``)."""
    kind = shape.class_name()
    for suffix in ("Mesh", "Shape"):
        if kind.endswith(suffix) and kind != suffix:
            kind = kind[: -len(suffix)]
    return kind.lower()


# ------------------------------------------------------------ instances
def group_members(scene: mi.Scene) -> dict:
    """``{group id: its shapes}`` of every shape group of the scene, each in
    the group's own order (the order Mitsuba gives them in its ray tracing
    scene, so the ``k``-th is the one a hit on an instance of the group
    reports as ``pi.shape_index = k``): a group has no accessor for its
    shapes, and ``mi.traverse`` visits them in that order."""
    params = mi.traverse(scene)
    groups = {}
    for _, _, node, _ in params.properties.values():
        parent = params.hierarchy.get(node, (None, 0))[0]
        if isinstance(node, mi.Shape) and parent is not None and parent.class_name().startswith("ShapeGroup"):
            groups.setdefault(parent.id(), {}).setdefault(id(node), node)
    return {group: list(members.values()) for group, members in groups.items()}


def member_label(instance, member) -> str:
    """How messages name the shape ``member`` of a shape group as the
    instance ``instance`` places it: the shape, its group and the instance."""
    placed = f"instance '{instance.id()}'" if instance.id() else shape_label(instance)
    return f"{shape_label(member)} in shape group '{plugin_name(instance)}', as placed by {placed}"


def registry_id(shape) -> int:
    """The Dr.Jit registry id of ``shape``: what a ``mi.ShapePtr`` holding it
    reads as, reinterpreted as an integer (0 is no shape)."""
    return int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])


@dataclass(frozen=True)
class InstanceSlot:
    """One shape of a shape group as one instance places it."""

    slot: int  # its slot (ShapeSlots.of)
    instance: object  # the Instance shape (a shape of the scene)
    instance_index: int  # the instance's index into scene.shapes()
    member: object  # the group's shape
    member_index: int  # its index in the group (a hit's pi.shape_index)

    @property
    def label(self) -> str:
        """How messages name it (:func:`member_label`)."""
        return member_label(self.instance, self.member)

    @property
    def name(self) -> str:
        """A short name (a record's ``name``): the instance's and the shape's."""
        return f"{shape_name(self.instance)} / {shape_name(self.member)}"


class ShapeSlots:
    """The surfaces a hit can be on, numbered: slot ``i < len(scene.shapes())``
    is the scene's shape ``i``; then every instance's group members follow,
    instance by instance (:class:`InstanceSlot`), one slot each, so that the
    same group instanced twice has two sets of slots.

    On Mitsuba 3.9.1 (LLVM, Embree) a hit on an instance reports
    ``pi.instance`` = the instance, ``pi.shape`` = None and
    ``pi.shape_index`` = the hit shape's index *within its group* (not into
    ``scene.shapes()``), ``pi.prim_index`` its triangle within that shape.
    On OptiX (``cuda_*`` variants) ``pi.shape_index`` is always 0 and
    ``pi.shape`` is the hit shape (a group's member on an instance): so
    :meth:`of` reads no index from the hit, only registry ids: the hit
    shape's (a table to its slot, or to its index within its group) and the
    instance's (a table to its first slot)."""

    def __init__(self, scene: mi.Scene):
        shapes = scene.shapes()
        self.shape_count = len(shapes)
        self.instances = []
        bases = {}
        slot = self.shape_count
        groups = group_members(scene) if any(is_instance(shape) for shape in shapes) else {}
        for index, shape in enumerate(shapes):
            if not is_instance(shape):
                continue
            group = plugin_name(shape)
            members = groups.get(group, [])
            found = sum(int(m.primitive_count()) for m in members)
            # (the group's count as the instance prints it: its primitive_count() reads 1)
            counted = re.search(r"prim_count = (\d+)", str(shape))
            expected = int(counted.group(1)) if counted else found
            if found != expected:
                raise TransportError(
                    f"{shape_label(shape)}: of the {expected} primitives of its shape group "
                    f"'{group}', only {found} were found among the group's shapes; give the group an id of its own "
                    '(<shape type="shapegroup" id="...">) or flatten it into plain shapes'
                )
            bases[registry_id(shape)] = slot
            for k, member in enumerate(members):
                self.instances.append(InstanceSlot(slot + k, shape, index, member, k))
            slot += len(members)
        self.count = slot
        # Whether a hit's pi.shape_index is its shape's index into scene.shapes() (Embree, the CPU
        # backend, for a hit on a plain shape; on OptiX it is always 0).
        self._index_is_slot = mi.variant().startswith(("llvm_", "scalar_"))
        # Registry id of a shape -> its slot (the scene's shapes), or its index
        # within its group (the members of a group).
        local = {registry_id(shape): index for index, shape in enumerate(shapes)}
        for member in self.instances:
            local[registry_id(member.member)] = member.member_index
        table = np.zeros(max(local, default=0) + 1, np.uint32)
        for rid, index in local.items():
            table[rid] = index
        self._local = mi.UInt32(table)
        dr.make_opaque(self._local)
        self._base = None
        if bases:
            table = np.zeros(max(bases) + 1, np.uint32)
            for rid, base in bases.items():
                table[rid] = base
            self._base = mi.UInt32(table)
            dr.make_opaque(self._base)

    def of(self, pi: mi.PreliminaryIntersection3f, active) -> mi.UInt32:
        """The slot of each hit (0 where ``active`` is False). On the CPU
        backend in a scene without instances that is ``pi.shape_index``
        itself (Embree's geometry id, the shape's index into
        ``scene.shapes()``), which spares the lookup of the shape's
        registry id (a gather) that Mitsuba makes for ``pi.shape``."""
        active = mi.Bool(active)
        if self._base is None and self._index_is_slot:
            return dr.select(active, pi.shape_index, 0)
        rid = dr.reinterpret_array(mi.UInt32, pi.shape)
        # (Embree reports no shape on an instance's hit, but its index in the group)
        plain = dr.select(rid != 0, dr.gather(mi.UInt32, self._local, rid, active & (rid != 0)), pi.shape_index)
        plain = dr.select(active, plain, 0)
        if self._base is None:
            return plain
        rid = dr.reinterpret_array(mi.UInt32, pi.instance)
        on_instance = active & (rid != 0)
        base = dr.gather(mi.UInt32, self._base, rid, on_instance)
        return dr.select(on_instance, base + pi.shape_index, plain)


# ------------------------------------------------------------ its extent
def scene_bounds(scene: mi.Scene):
    """``(lo, hi)`` corners of the box of every shape of the scene, float64:
    the scene's own box joined with each shape's (a mesh's from its
    vertices where its box is invalid). Mitsuba 3.9's scene box can leave
    out a merged mesh (seen: rectangles sharing a BSDF, merged by an
    optimised load, whose box came out valid but held only the other
    shapes), and can come out invalid (two facing rectangles merged): with
    the scene's box alone the line bundles covered only part of the scene
    and the patches outside it received nothing (a floor 24 % dark)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)

    def join(box_lo, box_hi):
        nonlocal lo, hi
        lo, hi = np.minimum(lo, np.asarray(box_lo, np.float64)), np.maximum(hi, np.asarray(box_hi, np.float64))

    box = scene.bbox()
    if box.valid():
        join(box.min, box.max)
    for shape in scene.shapes():
        b = shape.bbox()
        if b.valid():
            join(b.min, b.max)
        elif shape.is_mesh():
            v = np.asarray(shape.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
            if len(v):
                join(v.min(axis=0), v.max(axis=0))
    return lo, hi


@dataclass(frozen=True)
class SceneExtent:
    """The scene's box (``lo``, ``hi``, float64), the sphere the bundles cover
    (``center``, ``radius``: the bounding sphere, enlarged slightly so
    tangent lines are kept) and ``eps``, the distance along a line within
    which hits count as one (``2^-16`` times the scene's size: about 250
    float32 ulps of the coordinates, far below any gap a patch solution
    resolves)."""

    lo: np.ndarray
    hi: np.ndarray
    center: mi.ScalarPoint3f
    radius: float
    eps: float

    @property
    def offset(self) -> float:
        """How far off a surface, along its normal, the rays that leave it
        start (shadow, escape and contraction rays): ``16 eps``."""
        return 16.0 * self.eps

    @staticmethod
    def of(scene: mi.Scene) -> SceneExtent:
        lo, hi = scene_bounds(scene)
        center = 0.5 * (lo + hi)
        radius = 0.5 * float(np.linalg.norm(hi - lo))
        scale = radius + float(np.abs(center).max())
        if not np.isfinite(scale) or scale <= 0:
            raise TransportError("scene: the bounding box is empty or not finite: nothing for the lines to meet")
        return SceneExtent(lo, hi, mi.ScalarPoint3f(*center), radius * (1 + 1e-4) + 1e-6 * scale, _EPS_SCALE * scale)


def bundle_sphere(scene: mi.Scene):
    """``(center, radius, eps)`` of :class:`SceneExtent` (for a scene without an atlas)."""
    e = SceneExtent.of(scene)
    return e.center, e.radius, e.eps


# ------------------------------------------------------------ the line walk
@dr.syntax
def walk_lines(scene: mi.Scene, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool, eps: float, visit, state):
    """Follow the lines ``o + t w`` through all their hits in one symbolic
    loop, calling ``state = visit(ray, pi, hit, state)`` at every hit (``hit``
    is the lane mask; ``pi`` the preliminary intersection of ``ray``). ``Ray3f`` has no
    ``mint``: each lane restarts at ``o + (t_hit + eps) w`` measured from its
    fixed origin, so hits within ``eps`` of the previous one are skipped and
    rounding does not accumulate along the line.

    The loop is traced once: Dr.Jit's loop optimisation
    (``JitFlag.OptimizeLoops``) traces a body twice to find state that the
    loop leaves unchanged, and the walk's state changes at every hit
    (a visitor's state that stays put costs a loop variable, never a
    wrong result), so the second trace would only double the Python
    time of every step's walk."""
    # ------------------------------------------------------------ loop state
    t = mi.Float(0)  # distance along the line where the search resumes
    active = mi.Bool(active)  # lines that may have further hits
    state = state  # the visitor's state

    with dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, False):
        while active:
            ray = mi.Ray3f(dr.fma(w, t, o), w)
            pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            hit = active & pi.is_valid()
            state = visit(ray, pi, hit, state)
            # Resume past the hit; never by less than 8 ulps of the distance, so
            # the walk ends whatever eps is.
            t_hit = t + pi.t
            t = dr.select(hit, t_hit + dr.maximum(eps, t_hit * 2.0**-20), t)
            active = hit
    return state


def bare_walk(scene: mi.Scene, o: mi.Point3f, w: mi.Vector3f, active: mi.Bool, eps: float) -> mi.UInt32:
    """The number of hits of each line, by the same walk the operator uses."""

    def count(ray, pi, hit, n):
        return n + dr.select(hit, 1, 0)

    return walk_lines(scene, o, w, active, eps, count, mi.UInt32(0))
