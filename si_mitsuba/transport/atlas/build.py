"""The build of the patch atlas (:class:`~si_mitsuba.transport.atlas.patches.PatchAtlas`),
on the host: how the shapes of a scene are cut into exact-area patches.

Every shape that reflects (non-black diffuse reflectance) or emits (an area
emitter) gets patches (see :mod:`si_mitsuba.transport.atlas.geometry` for the
parametrisations): meshes of every kind Mitsuba loads (``rectangle`` and
``cube`` are meshes; so are ``obj``, ``ply``, ``serialized`` and the merged
meshes of an optimised load) are split per triangle into ``n^2``
sub-triangles, ``n`` from the triangle's area and the budget, and a dense
mesh's triangles smaller than half a patch are grouped into patches of
about a patch's area (:func:`~si_mitsuba.transport.atlas.geometry.group_triangles`),
so the budget holds however many triangles the scene has; ``sphere``,
``disk`` and ``cylinder`` get equal-area (u, v) grids. The budget
``patches`` is for the whole scene, over all layers: the resolution is set
so that patches have roughly equal area ``a = (sum of layer areas) /
patches``. Rectangles therefore get two triangles each split regularly,
not square texels.

A shape with a twosided BSDF gets a second layer for its back side; a
one-sided shape has none (Mitsuba's one-sided diffuse is black from the
back, although ``eval_diffuse_reflectance`` returns the albedo there). A
layer that is black and emits nothing is left out; a shape without any
layer gets no patches but still blocks lines.

Per patch: area (exact, float64 on the numpy side), reflectance ``rho``
(the BSDF's diffuse reflectance on the patch's side), emission ``Le`` (the
area emitter's radiance, for that side), plus — with ``first_shot`` — the light of
point, spot and directional emitters reflected once (``rho / pi * E``,
see :mod:`si_mitsuba.transport.atlas.first_shot`).

A shape whose BSDF is delta (an ideal mirror, a smooth or thin dielectric,
``null``; :mod:`si_mitsuba.transport.delta`) gets no patches: the lines go
on through it (``atlas.delta``), unless ``diffuse_approximation`` takes its
diffuse part as before. A glossy BSDF without a diffuse-reflection lobe
(``GLOSSY``: rough conductors and dielectrics, ``principled``) gets no
patches either; one with such a lobe beside others (``MIXED``: plastic,
rough plastic, a blend or mask over a diffuse BSDF) gets patches whose
``rho`` is that lobe's albedo (:func:`~si_mitsuba.transport.delta.diffuse_lobe_albedo`);
the lines gather the rest (:mod:`si_mitsuba.transport.delta`).

The shapes of a shape group get patches per instance (one set each, in
the slots of :class:`~si_mitsuba.transport.lines.ShapeSlots`): a mesh's
vertices are mapped by the instance's ``to_world`` before it is cut, an
analytic shape's frame is the instance's ``to_world`` times its own, and
its materials are evaluated through the instance.

What it leaves out: an area emitter on a delta or ``GLOSSY`` surface
(refused by name), curves, SDF grids and ellipsoids (refused when they
reflect or emit, in a group or not), medium boundaries in a group
(refused), spectral variants (RGB only).
A uniform material (an ``rgb`` value; also vertex colours, linear per
triangle, whose centroid value is the exact average) is evaluated once, at
the patch centre. A spatially varying one (a bitmap or any texture with a
uv transform, of the BSDF or of the area emitter) is averaged over each
patch: ``m x m`` jittered strata of the patch's area-uniform (s, t), ``m =
ceil(2 sqrt(texels / patches of the layer))`` clipped to [2, 64] and to
2^24 samples per layer (:func:`patch_samples`; a procedural texture counts
as 64^2 texels), from a fixed seed. Every texel of the textures is checked
first (finite; a reflectance in [0, 1], a radiance >= 0), naming the shape
and the texture: an average would dilute a bad texel, a centre miss it.

Usage::

    atlas = build_atlas(scene, patches=16384)
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int
from ...errors import AtlasError
from ..delta import KIND_NAMES, MIXED, DeltaShape, DeltaSurfaces, diffuse_lobe_albedo, is_delta_bsdf, surface_kind
from ..lines import ShapeSlots, is_instance, shape_label, shape_name
from ..media.volume import is_medium_boundary
from ..textures import check_data, data_parameters, is_spatially_varying, texel_count
from . import geometry as g
from .first_shot import first_shot_irradiance
from .patches import INVALID, PatchAtlas, PatchLayout, ShapeRecord

# BSDF lobes other than diffuse reflection: any of them makes a BSDF
# non-diffuse for the atlas.
NON_DIFFUSE_LOBES = int(mi.BSDFFlags.All) & ~int(mi.BSDFFlags.DiffuseReflection)

# What a refusal adds for a BSDF that is not delta either.
_NOT_DELTA = " and not delta (ideal mirrors, smooth and thin dielectrics and null surfaces are carried by the lines)"

# Shape types the atlas parametrises.
_SHAPE_KINDS = {
    mi.ShapeType.Mesh: g.KIND_MESH,
    mi.ShapeType.Rectangle: g.KIND_MESH,
    mi.ShapeType.Sphere: g.KIND_SPHERE,
    mi.ShapeType.Disk: g.KIND_DISK,
    mi.ShapeType.Cylinder: g.KIND_CYLINDER,
}

# Relative tolerance for the similarity checks of analytic transforms.
_SIMILARITY_TOLERANCE = 1e-4

# A layer's share of the area that may turn out black before the resolution
# is recomputed for the layers that remain.
_REBUDGET_FRACTION = 0.05


def build_atlas(
    scene: mi.Scene,
    patches: int = 16384,
    diffuse_approximation: bool = False,
    first_shot: bool = True,
    first_shot_points: int = 4,
    link=None,
    group_triangles: bool = True,
) -> PatchAtlas:
    """The patch atlas of ``scene`` (module docstring).

    ``patches``: the budget for the whole scene (all layers);
    ``diffuse_approximation``: accept non-diffuse BSDFs through their diffuse
    reflectance (with a warning) instead of refusing them;
    ``first_shot``: add the once-reflected light of point, spot and
    directional emitters to ``emission``; ``first_shot_points``: m, the
    shadow-ray points per patch are m^2 (stratified); ``link``: the
    :class:`~si_mitsuba.transport.lines.SceneLink` the atlas holds the scene
    by (default: a plain reference); ``group_triangles``: group a dense
    mesh's small triangles into patches (False: every triangle is at least
    one patch, the atlas before grouping, kept for comparisons).
    """
    patches = check_int(patches, "parameter patches", 1, error=AtlasError)
    first_shot_points = check_int(first_shot_points, "parameter first_shot_points", 1, error=AtlasError)
    entries, delta = _classify(scene, diffuse_approximation)
    if len(scene.emitters()) == 0:
        warnings.warn("build_atlas: the scene has no emitter; the solution is zero everywhere", stacklevel=2)

    # Resolution from the budget; layers found black are dropped, and
    # the budget is spread again if they held a noticeable share.
    for attempt in range(2):
        atlas = PatchAtlas(
            link or scene, _assemble(scene, entries, _target_area(entries, patches), group_triangles), patches
        )
        atlas.delta = surfaces = DeltaSurfaces(atlas.slots, delta) if delta else None
        rho, le = _evaluate_materials(atlas, entries)
        kept, dropped_area = _drop_black_layers(atlas, entries, rho, le)
        total_area = sum(e.area * len(e.layers) for e in entries)
        if dropped_area <= _REBUDGET_FRACTION * (total_area + dropped_area) or attempt == 1:
            break
        entries = [e for e in entries if e.layers]
    entries = [e for e in entries if e.layers]
    rho, le = rho[kept], le[kept]
    atlas = PatchAtlas(link or scene, _assemble(scene, entries, None), patches)
    _validate(atlas, rho, le, {e.name: e.approximated for e in entries if e.approximated})
    irradiance = first_shot_irradiance(scene, atlas, first_shot_points) if first_shot else None
    atlas.set_materials(rho, le, irradiance)
    atlas.delta = surfaces
    if atlas.count > 2 * patches:
        # Every triangle gets at least one patch (without grouping).
        warnings.warn(
            f"build_atlas: {atlas.count} patches for a budget "
            f"(parameter patches) of {patches}: the scene "
            f"has more triangles than the budget",
            stacklevel=2,
        )
    if atlas.skipped_zero_area:
        mi.Log(mi.LogLevel.Warn, f"build_atlas: skipped {atlas.skipped_zero_area} zero-area triangles")
    return atlas


# ------------------------------------------------------------ shapes and layers
@dataclass
class _Entry:
    """Build-time state of one shape (before the patch numbering exists)."""

    index: int
    shape: object
    name: str
    kind: int
    layers: list
    area: float
    grid: object = None  # TriangleGrid or (n_u, n_v)
    local_frame: tuple = None  # mesh: (vertices, faces); analytic:
    #   (to_world, normal matrix, to_local)
    approximated: str = None  # a non-diffuse BSDF taken by diffuse_approximation: which
    label: str = ""  # how messages name the shape (shape_label)
    instance: object = None  # lines.InstanceSlot of a shape of a group as an instance places it, else None

    @property
    def placement(self) -> np.ndarray:
        """The 4x4 map (float64) from the shape's own space to the world: its
        instance's ``to_world`` (identity for a shape of the scene)."""
        if self.instance is None:
            return np.eye(4)
        return _numpy(mi.traverse(self.instance.instance)["to_world"].matrix).reshape(4, 4)

    @property
    def flipped(self) -> bool:
        """Whether the front side of a mesh is opposite to its world
        triangles' winding (``cross(p1 - p0, p2 - p0)``): its
        ``flip_normals``, and under an instance's mirroring ``to_world``
        (Mitsuba maps the group's normal by the inverse transpose, which does
        not flip, while the triangles' winding does)."""
        mirrored = self.instance is not None and np.linalg.det(self.placement[:3, :3]) < 0
        return bool(self.shape.has_flipped_normals()) != bool(mirrored)


def _numpy(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _classify(scene, diffuse_approximation):
    """``(entries, delta)``: one entry per shape that reflects or emits, with
    its layers, and the shapes whose BSDF is delta (no patches: lines go on
    through them; without ``diffuse_approximation`` only), as
    :class:`~si_mitsuba.transport.delta.DeltaShape`."""
    entries, delta = [], []
    slots = ShapeSlots(scene)
    for index, shape, instance in _surfaces(scene, slots):
        if instance is None:
            name, label = shape_name(shape), shape_label(shape)
        else:
            name, label = instance.name, instance.label
        bsdf = shape.bsdf()
        emitter = shape.emitter()
        if emitter is not None and not mi.has_flag(emitter.flags(), mi.EmitterFlags.Surface):
            emitter = None
        if is_medium_boundary(shape) and emitter is None:
            if instance is not None:
                raise AtlasError(
                    f"{label}: a medium boundary in a shape group is not supported; flatten the instance "
                    "(copies of the group's shapes, each with to_world = the instance's to_world times its own)"
                )
            continue  # an index-matched medium boundary: lines pass it
        surface = surface_kind(bsdf) if bsdf is not None and not diffuse_approximation else 0
        if surface:
            kind_of = f"BSDF '{bsdf.id() or '(no id)'}' of type {bsdf.class_name()}"
            record = DeltaShape(index, name, kind_of, surface, "" if shape.id() and instance is None else label)
            delta.append(record)
            if surface != MIXED:
                if emitter is not None:
                    raise AtlasError(
                        f"{label}: an area emitter on a {KIND_NAMES[surface]} surface ({record.bsdf}, which "
                        "has no diffuse reflection the patches could hold) is not supported; put the emitter "
                        "on a shape of its own"
                    )
                continue
        kind = _SHAPE_KINDS.get(shape.shape_type())
        if kind is None:
            if bsdf is not None or emitter is not None:
                raise AtlasError(f"{label}: {_unsupported(shape)}")
            continue
        flags = int(bsdf.flags()) if bsdf is not None else 0
        if bsdf is not None and flags & NON_DIFFUSE_LOBES and not surface:
            bsdf_name = _bsdf_phrase(bsdf)
            lobes = [
                k
                for k, v in mi.BSDFFlags.__members__.items()
                if k
                in (
                    "Null",
                    "DiffuseTransmission",
                    "GlossyReflection",
                    "GlossyTransmission",
                    "DeltaReflection",
                    "DeltaTransmission",
                )
                and flags & int(v)
            ]
            message = (
                f"{label}: {bsdf_name} is not diffuse (lobes: "
                f"{', '.join(lobes)}){'' if is_delta_bsdf(bsdf) else _NOT_DELTA}; give the shape a diffuse BSDF, "
                f"or parameter "
                f"diffuse_approximation=True uses its diffuse "
                f"reflectance instead"
            )
            if not diffuse_approximation:
                raise AtlasError(message)
            warnings.warn(message.replace("parameter diffuse_approximation=True uses", "using"), stacklevel=3)
        approximated = _bsdf_phrase(bsdf) if bsdf is not None and flags & NON_DIFFUSE_LOBES and not surface else None
        layers = ["front"]
        if bsdf is not None and mi.has_flag(bsdf.flags(), mi.BSDFFlags.BackSide):
            layers.append("back")
        entry = _Entry(
            index=index,
            shape=shape,
            name=name,
            kind=kind,
            layers=layers,
            area=0.0,
            approximated=approximated,
            label=label,
            instance=instance,
        )
        _prepare_geometry(entry)
        entries.append(entry)
    # Mitsuba loads a scene's shapes in parallel, so scene.shapes() comes in
    # an order that can change from one load of the same file to the next;
    # patches are laid out in an order of the shapes' own, so that the same
    # scene always gets the same atlas (state files, cached references and
    # pieces computed in other processes depend on it).
    entries.sort(key=_load_order_free_key)
    return entries, delta


def _surfaces(scene, slots: ShapeSlots):
    """``(slot, shape, instance)`` of every surface a hit can be on: the
    scene's shapes (``instance`` None), an instance's by the shapes of its
    group (:class:`~si_mitsuba.transport.lines.InstanceSlot` each), in slot
    order (:class:`~si_mitsuba.transport.lines.ShapeSlots`)."""
    for index, shape in enumerate(scene.shapes()):
        if not is_instance(shape):
            yield index, shape, None
    for member in slots.instances:
        yield member.slot, member.member, member


def _bsdf_phrase(bsdf) -> str:
    """``BSDF 'id' of type T``, or ``BSDF of type T (no id)``."""
    if bsdf.id():
        return f"BSDF '{bsdf.id()}' of type {bsdf.class_name()}"
    return f"BSDF of type {bsdf.class_name()} (no id)"


def _unsupported(shape) -> str:
    """Why the atlas cannot take ``shape`` (a curve, an SDF grid,
    ellipsoids) and what to do instead."""
    kind = shape.class_name()
    if shape.shape_type() in (mi.ShapeType.BSplineCurve, mi.ShapeType.LinearCurve):
        todo = "replace it by a mesh (a tube around the curve, e.g. written as a .ply), or remove it"
    elif shape.shape_type() == mi.ShapeType.SDFGrid:
        todo = "replace it by a mesh of its zero level set (e.g. marching cubes, written as a .ply)"
    elif shape.shape_type() in (mi.ShapeType.Ellipsoids, mi.ShapeType.EllipsoidsMesh):
        todo = "replace them by spheres or a mesh"
    else:
        todo = "replace it by a mesh"
    return (
        f"{kind} shapes are not supported by the patch atlas (meshes, rectangle, cube, sphere, disk and "
        f"cylinder are); {todo}"
    )


def _load_order_free_key(e: _Entry):
    """A key of a shape that does not depend on the order of loading: its
    id, its kind, its size and where it is (a shape of a group: also its
    instance's id and box)."""
    box = e.shape.bbox()
    placed = ()
    if e.instance is not None:
        inst = e.instance.instance.bbox()
        placed = (e.instance.instance.id(), tuple(round(float(c), 9) for c in (*inst.min, *inst.max)))
    return (
        e.shape.id(),
        e.kind,
        int(e.shape.primitive_count()),
        round(e.area, 9),
        tuple(round(float(c), 9) for c in (*box.min, *box.max)),
        e.name,
        placed,
    )


def _prepare_geometry(e: _Entry):
    """Exact area (float64) and, for analytic shapes, the local frame."""
    shape = e.shape
    place = e.placement
    if e.kind == g.KIND_MESH:
        v = _numpy(shape.vertex_positions_buffer()).reshape(-1, 3) @ place[:3, :3].T + place[:3, 3]
        f = np.asarray(shape.faces_buffer(), dtype=np.int64).reshape(-1, 3)
        e.local_frame = (v, f)
        a, _ = g.triangle_areas(v[f[:, 0]], v[f[:, 1]], v[f[:, 2]])
        e.area = float(a.sum())
        return
    m = place @ _numpy(mi.traverse(shape)["to_world"].matrix).reshape(4, 4)
    lin = m[:3, :3]
    cols = [lin[:, 0], lin[:, 1], lin[:, 2]]
    lens = [float(np.linalg.norm(c)) for c in cols]
    tol = _SIMILARITY_TOLERANCE

    def orthogonal(a, b):
        return abs(float(np.dot(a, b))) <= tol * np.linalg.norm(a) * np.linalg.norm(b)

    if e.kind == g.KIND_SPHERE:
        if not (
            np.allclose(lens, lens[0], rtol=tol)
            and orthogonal(cols[0], cols[1])
            and orthogonal(cols[1], cols[2])
            and orthogonal(cols[0], cols[2])
        ):
            raise AtlasError(f"{e.label}: to_world of a sphere must be a similarity (no non-uniform scale or shear)")
        e.area = 4.0 * math.pi * lens[0] ** 2
    elif e.kind == g.KIND_DISK:
        e.area = math.pi * float(np.linalg.norm(np.cross(cols[0], cols[1])))
    else:
        if not (
            math.isclose(lens[0], lens[1], rel_tol=tol)
            and orthogonal(cols[0], cols[1])
            and orthogonal(cols[0], cols[2])
            and orthogonal(cols[1], cols[2])
        ):
            raise AtlasError(f"{e.label}: to_world of a cylinder must keep its cross-section circular")
        e.area = 2.0 * math.pi * lens[0] * lens[2]
    if not (e.area > 0 and math.isfinite(e.area)):
        raise AtlasError(f"{e.label}: to_world gives area {e.area}")
    normal = np.linalg.inv(lin).T
    if shape.has_flipped_normals():
        normal = -normal
    e.local_frame = (m[:3, :], normal, np.linalg.inv(m)[:3, :])


# ------------------------------------------------------------ the patch numbering
def _target_area(entries, budget):
    total = sum(e.area * len(e.layers) for e in entries)
    return total / budget if total > 0 else 1.0


def _assemble(scene, entries, target_area, group: bool = True) -> PatchLayout:
    """Per-shape grids (when target_area is given, triangles grouped where
    ``group``; else the entries' own) and the tables of the patch numbering."""
    slots = ShapeSlots(scene)
    n_shapes = slots.count
    kind = np.zeros(n_shapes, np.uint32)
    front_base = np.full(n_shapes, INVALID, np.uint32)
    back_base = np.full(n_shapes, INVALID, np.uint32)
    tri_offset = np.zeros(n_shapes, np.uint32)
    n_u = np.ones(n_shapes, np.uint32)
    n_v = np.ones(n_shapes, np.uint32)
    to_world = np.zeros((n_shapes, 3, 4))
    to_local = np.zeros((n_shapes, 3, 4))
    normal_m = np.zeros((n_shapes, 3, 4))
    flipped = np.zeros(n_shapes, np.uint32)
    tri_n, tri_first, tri_normal, tri_p, tri_shape = [], [], [], [], []
    p_shape, p_elem, p_code, p_area = [], [], [], []
    p_members, member_tri, member_cdf = [], [], []
    member_count = 0
    records = []
    first, tri_count, skipped = 0, 0, 0
    for e in entries:
        if target_area is not None:
            e.grid = _grid(e, target_area, group)
        i = e.index
        kind[i] = e.kind
        if e.kind == g.KIND_MESH:
            grid = e.grid
            v, f = e.local_frame
            skipped += grid.skipped
            tri_offset[i] = tri_count
            tri_n.append(grid.n)
            tri_first.append(grid.first)
            tri_normal.append(grid.normal)
            tri_shape.append(np.full(grid.n.size, i, np.uint32))
            tri_p.append(np.stack([v[f[:, 0]], v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]], axis=1))
            count = grid.count
            elem = grid.patch_tri.astype(np.int64) + tri_count
            code = grid.patch_code
            area = grid.patch_area
            used = grid.n[grid.n > 0]
            resolution = (int(used.min()), int(used.max())) if used.size else (0, 0)
            members = grid.patch_members.astype(np.int64)
            members[:, 0] += member_count
            member_tri.append(grid.member_tri.astype(np.int64) + tri_count)
            member_cdf.append(grid.member_cdf)
            member_count += grid.member_tri.size
            tri_count += grid.n.size
        else:
            nu, nv = e.grid
            n_u[i], n_v[i] = nu, nv
            to_world[i], normal_m[i, :, :3], to_local[i] = e.local_frame
            flipped[i] = e.shape.has_flipped_normals()
            count = nu * nv
            cells = np.arange(count, dtype=np.int64)
            elem = np.zeros(count, np.int64)
            code = ((cells % nu) | ((cells // nu) << g.CELL_BITS)).astype(np.uint32)
            area = np.full(count, e.area / count)
            members = np.zeros((count, 2), np.int64)
            resolution = (nu, nv)
        base = first
        for layer in e.layers:
            if layer == "front":
                front_base[i] = first
                layer_code = code
            else:
                back_base[i] = first
                layer_code = code | np.uint32(g.BACK_BIT)
            p_shape.append(np.full(count, i, np.uint32))
            p_elem.append(elem.astype(np.uint32))
            p_code.append(layer_code.astype(np.uint32))
            p_area.append(area)
            p_members.append(members)
            first += count
        records.append(
            ShapeRecord(
                index=i,
                name=e.name,
                label=e.label,
                type=g.KIND_NAMES[e.kind],
                first=base,
                count=count,
                layers=tuple(e.layers),
                resolution=resolution,
                area=e.area,
            )
        )

    def cat(parts, dtype, shape=(0,)):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)

    tp = cat(tri_p, np.float64, (0, 3, 3))
    return PatchLayout(
        shapes=records,
        skipped_zero_area=skipped,
        area64=cat(p_area, np.float64),
        patch_shape=cat(p_shape, np.uint32),
        patch_elem=cat(p_elem, np.uint32),
        patch_code=cat(p_code, np.uint32),
        shape_table=np.stack([kind, tri_offset, front_base, back_base], 1),
        grid_table=np.stack([n_u, n_v, flipped, np.zeros_like(n_u)], 1),
        tri_table=np.stack([cat(tri_n, np.uint32), cat(tri_first, np.uint32)], 1),
        tri_normal=cat(tri_normal, np.float64, (0, 3)),
        tri_shape=cat(tri_shape, np.uint32),
        tri_p=tp,
        frames=np.concatenate([to_world, normal_m, to_local], axis=1),
        kinds=frozenset(int(e.kind) for e in entries),
        slots=slots,
        patch_members=cat(p_members, np.uint32, (0, 2)),
        member_tri=cat(member_tri, np.uint32),
        member_cdf=cat(member_cdf, np.float64),
    )


def _grid(e: _Entry, target_area, group: bool):
    if e.kind == g.KIND_MESH:
        v, f = e.local_frame
        return g.triangle_grid(v, f, e.flipped, target_area, group)
    k = e.area / target_area
    tw = e.local_frame[0]
    if e.kind == g.KIND_SPHERE:
        # Equal-height zones: the equator's cells are square for n_u = pi n_v.
        aspect = math.pi
    elif e.kind == g.KIND_DISK:
        # Equal-area annuli: the outer ring's cells are square for
        # n_u = 4 pi n_v.
        aspect = 4.0 * math.pi
    else:
        r = np.linalg.norm(tw[:, 0])
        h = np.linalg.norm(tw[:, 2])
        aspect = 2.0 * math.pi * r / h
    return g.grid_resolution(k, aspect)


# ------------------------------------------------------------ live materials
def atlas_entries(scene: mi.Scene, atlas: PatchAtlas) -> list:
    """The build-time entries of ``atlas``'s shapes, taken from ``scene``
    (the scene the atlas was built for, whose shapes' order it records): what
    re-evaluating the materials on the same patches needs."""
    shapes = scene.shapes()
    members = {m.slot: m for m in atlas.slots.instances}
    kinds = {name: kind for kind, name in g.KIND_NAMES.items()}
    return [
        _Entry(
            index=rec.index,
            shape=members[rec.index].member if rec.index in members else shapes[rec.index],
            name=rec.name,
            label=rec.label,
            kind=kinds[rec.type],
            layers=list(rec.layers),
            area=rec.area,
            instance=members.get(rec.index),
        )
        for rec in atlas.shapes
    ]


def layers_unchanged(scene: mi.Scene, atlas: PatchAtlas) -> bool:
    """Whether every shape that now reflects or emits has the layers its BSDF
    asks for in ``atlas``: False where a layer was left out as black at the
    build (or a BSDF became two-sided), which new materials can only bring
    back by a rebuild."""
    have = {rec.index: len(rec.layers) for rec in atlas.shapes}
    delta = set() if atlas.delta is None else {s.index for s in atlas.delta.shapes if s.kind != MIXED}
    for index, shape, _ in _surfaces(scene, atlas.slots):
        if index in delta:
            continue  # (no patches: the lines sample its BSDF as it is)
        bsdf, emitter = shape.bsdf(), shape.emitter()
        if emitter is not None and not mi.has_flag(emitter.flags(), mi.EmitterFlags.Surface):
            emitter = None
        if (bsdf is None and emitter is None) or shape.shape_type() not in _SHAPE_KINDS:
            continue
        if is_medium_boundary(shape) and emitter is None:
            continue
        wanted = 2 if bsdf is not None and mi.has_flag(bsdf.flags(), mi.BSDFFlags.BackSide) else 1
        if have.get(index, 0) < wanted:
            return False
    return True


def refresh_materials(
    scene: mi.Scene,
    atlas: PatchAtlas,
    first_shot: bool,
    delta_changed: bool,
    first_shot_points: int = 4,
    changed: list | None = None,
) -> None:
    """Evaluate ``rho`` and ``Le`` again on the same patches (the scene's
    materials changed, not its geometry: check :func:`layers_unchanged`
    first), with the build's checks, and set them on ``atlas``; the first
    shot's irradiance is computed again when a delta emitter changed
    (``delta_changed``), else kept (it does not depend on ``rho``).
    ``changed``: the Mitsuba objects whose parameters changed
    (:meth:`~si_mitsuba.transport.live.SceneWatch.changed_objects`); where
    given, only the shapes whose BSDF or area emitter reads one of them
    (:func:`material_objects`) are evaluated again, the others keep the
    atlas's values (an optimiser's lamp: one shape of the scene's)."""
    with dr.suspend_grad():
        entries = atlas_entries(scene, atlas)
        stale = None
        if changed is not None:
            reads = material_objects(atlas, entries)
            stale = [any(o is c for o in objects for c in changed) for objects in reads]
        rho, le = _evaluate_materials(atlas, entries, stale)
        _validate(atlas, rho, le, {})
        irradiance = atlas.first_shot_irradiance
        if first_shot and delta_changed:
            irradiance = first_shot_irradiance(scene, atlas, first_shot_points)
    atlas.set_materials(rho, le, irradiance)


def material_arrays(
    scene: mi.Scene, atlas: PatchAtlas, only_differentiated: bool = False
) -> tuple[mi.Color3f, mi.Color3f]:
    """``(rho, Le)`` of every patch as Dr.Jit ``mi.Color3f``, evaluated at the
    same points as the build's (:func:`_patch_points`) but kept on the
    device, so that gradients of the scene's parameters flow through the
    patch means (a bitmap's texels receive theirs through each patch's
    average). With ``only_differentiated``, a shape whose BSDF (emitter)
    has no parameter with gradients enabled (:func:`has_gradients`) keeps
    the atlas's own ``rho`` (``Le``) instead, with nothing for AD to record
    (the same means, refreshed with the materials, summed in float64)."""
    rho, le = dr.zeros(mi.Color3f, atlas.count), dr.zeros(mi.Color3f, atlas.count)
    kept = {"rho": [], "le": []}  # the patches that keep the atlas's rho, and Le (only_differentiated)
    differentiated = {}  # has_gradients by object (shapes share BSDFs): mi.traverse is slow

    def has(obj) -> bool:
        if id(obj) not in differentiated:
            differentiated[id(obj)] = has_gradients(obj)
        return differentiated[id(obj)]

    for rec, e in zip(atlas.shapes, atlas_entries(scene, atlas)):
        bsdf, emitter = e.shape.bsdf(), e.shape.emitter()
        if emitter is not None and not mi.has_flag(emitter.flags(), mi.EmitterFlags.Surface):
            emitter = None
        if only_differentiated and rec.count:
            whole = np.arange(rec.first, rec.first + len(rec.layers) * rec.count, dtype=np.uint32)
            if bsdf is not None and not has(bsdf):
                kept["rho"].append(whole)
                bsdf = None
            if emitter is not None and not has(emitter):
                kept["le"].append(whole)
                emitter = None
        for k in range(len(rec.layers)):
            start = rec.first + k * rec.count
            index = dr.arange(mi.UInt32, start, start + rec.count)
            if bsdf is not None and rec.count:
                dr.scatter(rho, _patch_means_dr(atlas, e, start, rec.count, bsdf, _reflectance(atlas, e, bsdf)), index)
            if emitter is not None and rec.count:
                dr.scatter(le, _patch_means_dr(atlas, e, start, rec.count, emitter, emitter.eval), index)
    for target, source, parts in ((rho, atlas.rho, kept["rho"]), (le, atlas.emission_area, kept["le"])):
        if parts:  # one gather and scatter for all the kept patches
            index = mi.UInt32(np.concatenate(parts))
            dr.scatter(target, dr.gather(mi.Color3f, source, index), index)
    return rho, le


# ------------------------------------------------------------ materials
def _reflectance(atlas: PatchAtlas, e: _Entry, bsdf):
    """What gives a patch's ``rho`` at a SurfaceInteraction: the albedo of the diffuse lobe alone on a
    ``MIXED`` surface (:func:`~si_mitsuba.transport.delta.diffuse_lobe_albedo`), else the BSDF's
    diffuse reflectance."""
    if atlas.delta is not None and any(s.index == e.index and s.kind == MIXED for s in atlas.delta.shapes):
        return lambda si: diffuse_lobe_albedo(bsdf, si)
    return bsdf.eval_diffuse_reflectance


def material_objects(atlas: PatchAtlas, entries) -> list:
    """Per shape of ``atlas`` (``entries``: :func:`atlas_entries`), the Mitsuba
    objects its materials read: its BSDF and area emitter and every object
    below them (nested BSDFs, textures, a texture shared with another
    material's included). Found once per atlas (``SceneParameters`` sets
    values, it never adds or removes an object) and kept on it, which keeps
    the objects' Python handles, and so their identity, alive."""
    if getattr(atlas, "_material_objects", None) is None:
        reads = []
        for e in entries:
            objects = []
            for top in (e.shape.bsdf(), e.shape.emitter()):
                if top is not None:
                    objects.append(top)
                    objects.extend(node for _, _, node, _ in mi.traverse(top).properties.values())
            reads.append(tuple(objects))
        atlas._material_objects = reads
    return atlas._material_objects


def _evaluate_materials(atlas: PatchAtlas, entries, stale=None):
    """rho and Le (numpy (P, 3) float64) per patch: at the patch centre for
    uniform materials, the patch's average of the texture otherwise
    (:func:`patch_samples`). ``stale``: per shape, whether to evaluate it
    (else it keeps the atlas's values); None: every shape."""
    if stale is None:
        rho, le = np.zeros((atlas.count, 3)), np.zeros((atlas.count, 3))
    else:
        rho = np.asarray(atlas.rho, np.float64).T.copy()
        le = np.asarray(atlas.emission_area, np.float64).T.copy()
    for i, (rec, e) in enumerate(zip(atlas.shapes, entries)):
        if stale is not None and not stale[i]:
            continue
        bsdf, emitter = e.shape.bsdf(), e.shape.emitter()
        if emitter is not None and not mi.has_flag(emitter.flags(), mi.EmitterFlags.Surface):
            emitter = None
        _check_textures(e, bsdf, emitter)
        if rec.count == 0:  # a mesh of zero-area triangles only
            continue
        for k in range(len(rec.layers)):
            start = rec.first + k * rec.count
            sl = slice(start, start + rec.count)
            if bsdf is not None:
                rho[sl] = _patch_means(atlas, e, start, rec.count, bsdf, _reflectance(atlas, e, bsdf))
            if emitter is not None:
                le[sl] = _patch_means(atlas, e, start, rec.count, emitter, emitter.eval)
    return rho, le


# A textured material's samples per patch side: at least this many per texel
# side the patch covers (four per texel: stratified, they average a texel's
# value instead of point-sampling it), and at most _SAMPLES_MAX per side.
_SAMPLES_PER_TEXEL_SIDE = 2
_SAMPLES_MAX = 64
# The most samples of one layer (its SurfaceInteractions are built in chunks
# of _SAMPLES_CHUNK): a finer layer gets fewer per patch.
_SAMPLES_LAYER = 1 << 24
_SAMPLES_CHUNK = 1 << 20
# The fixed seed of the samples' jitter: the atlas never draws from the transport's sampler.
_SAMPLES_SEED = 0x5EED


def patch_samples(texels: int, count: int) -> int:
    """``m``: a textured layer of ``count`` patches is averaged over ``m x m``
    stratified samples per patch (on a dense mesh at least
    ``ceil(sqrt(members))`` for its largest group of triangles). A texture of ``texels`` texels over the uv
    square puts about ``texels / count`` of them on a patch, so ``m =
    ceil(2 sqrt(texels / count))`` (two samples per texel side), clipped to
    [2, 64] and to at most 2^24 samples per layer (at least 1: the centre)."""
    m = math.ceil(_SAMPLES_PER_TEXEL_SIDE * math.sqrt(max(texels, 1) / max(count, 1)))
    m = min(max(m, 2), _SAMPLES_MAX)
    return max(1, min(m, math.isqrt(_SAMPLES_LAYER // max(count, 1))))


def _patch_means(atlas: PatchAtlas, e: _Entry, start: int, count: int, material, evaluate) -> np.ndarray:
    """numpy (count, 3): ``evaluate`` (a BSDF's diffuse reflectance or an
    emitter's radiance) at the centres of the patches ``start ..
    start + count``, or for a spatially varying ``material`` its mean over
    ``m x m`` jittered strata of each patch (:func:`patch_samples`; a patch's
    (s, t) are area-uniform, so the mean is the patch's area average); summed
    in float64 on the host."""
    sums, per_patch = np.zeros((count, 3)), 1
    for first, n, per_patch, si in _patch_points(atlas, e, start, count, material):
        # (a uniform value may come back as one entry for all points)
        values = np.broadcast_to(_numpy(evaluate(si)).T, (n * per_patch, 3))
        sums[first : first + n] = values.reshape(n, per_patch, 3).sum(axis=1)
    return sums / per_patch


def _patch_means_dr(atlas: PatchAtlas, e: _Entry, start: int, count: int, material, evaluate) -> mi.Color3f:
    """:func:`_patch_means` as a Dr.Jit ``mi.Color3f`` of ``count`` entries,
    the same points summed on the device in float32, so that Dr.Jit's AD
    follows the material's parameters into the patch means."""
    out = dr.zeros(mi.Color3f, count)
    for first, n, per_patch, si in _patch_points(atlas, e, start, count, material):
        index = dr.arange(mi.UInt32, n * per_patch)
        dr.scatter_reduce(dr.ReduceOp.Add, out, mi.Color3f(evaluate(si)) / per_patch, first + index // per_patch)
    return out


def _patch_points(atlas: PatchAtlas, e: _Entry, start: int, count: int, material):
    """The points a material is averaged over: ``(first, n, per_patch, si)``
    per chunk, ``si`` the SurfaceInteractions of patches ``start + first ..
    start + first + n``, ``per_patch`` consecutive points each (the centre
    of a uniform material; ``m x m`` strata of a spatially varying one)."""
    if not is_spatially_varying(material):
        patch = dr.arange(mi.UInt32, start, start + count)
        centre = mi.Float(1.0 / 3.0 if e.kind == g.KIND_MESH else 0.5)
        yield 0, count, 1, _interaction(atlas, patch, e, centre, centre)
        return
    m = patch_samples(texel_count(material) or _SAMPLES_MAX**2, count)
    if e.kind == g.KIND_MESH:
        # A group of triangles: at least one sample per member on average.
        members = int(atlas.patch_triangles()[0][start : start + count, 1].max(initial=1))
        m = max(m, min(math.isqrt(members - 1) + 1, _SAMPLES_MAX, math.isqrt(_SAMPLES_LAYER // max(count, 1))))
    per_patch = m * m
    chunk = max(1, _SAMPLES_CHUNK // per_patch)
    for first in range(0, count, chunk):
        n = min(chunk, count - first)
        index = dr.arange(mi.UInt32, n * per_patch)
        patch = start + first + index // per_patch
        stratum = index % per_patch
        # Per-lane jitter from a counter-based stream: deterministic for the layer.
        rng = mi.PCG32(
            size=n * per_patch, initstate=_SAMPLES_SEED, initseq=mi.UInt64(start + first) * per_patch + mi.UInt64(index)
        )
        u = mi.Point2f(
            (mi.Float(stratum % m) + rng.next_float32()) / m, (mi.Float(stratum // m) + rng.next_float32()) / m
        )
        if e.kind == g.KIND_MESH:
            u = mi.warp.square_to_uniform_triangle(u)
        yield first, n, per_patch, _interaction(atlas, patch, e, u.x, u.y)


def _check_textures(e: _Entry, bsdf, emitter):
    """Every texel of the shape's textures (bitmaps and grids of its BSDF and
    emitter): finite; a reflectance texture's in [0, 1], a radiance's >= 0.
    Patch averages would dilute a bad texel and centres could miss it."""
    for material, role in ((bsdf, "BSDF"), (emitter, "emitter")):
        for parameter, source, data in data_parameters(material):
            if role == "emitter":
                lo, hi = 0.0, None
            elif "reflectance" in parameter.split(".")[-1]:
                lo, hi = 0.0, 1.0
            else:  # roughness, index of refraction: only finite
                lo, hi = None, None
            owner = f"{role} '{material.id() or material.class_name()}'"
            check_data(data, f"{e.label}: texture '{parameter}' ({source}) of {owner}", AtlasError, lo, hi)


def _interaction(atlas: PatchAtlas, patch, e: _Entry, s, t):
    """A SurfaceInteraction at the patch points (s, t) (``PatchAtlas.locate``),
    seen from the patch's side."""
    p, n, prim_uv, prim_index = atlas.locate(patch, s, t)
    # A ray arriving along -n (the side's normal) at distance delta.
    delta = dr.maximum(dr.sqrt(dr.gather(mi.Float, atlas.area, patch)), 1e-4) * 1e-2
    ray = mi.Ray3f(p + n * delta, -n)
    pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(patch))
    pi.t = delta
    pi.prim_uv = prim_uv
    pi.prim_index = prim_index
    pi.shape_index = mi.UInt32(e.index if e.instance is None else e.instance.member_index)
    pi.shape = mi.ShapePtr(e.shape)
    # The shape's own routine (the preliminary intersection's one needs
    # fields only a traced ray sets); it leaves wi to the caller. A shape of
    # a group: its instance's, which maps the ray into the group and finds
    # the shape by its index there (pi.shape_index), as for a traced hit.
    owner = e.shape if e.instance is None else e.instance.instance
    si = owner.compute_surface_interaction(ray, pi, mi.RayFlags.All)
    si.t = pi.t
    si.shape = pi.shape
    si.prim_index = pi.prim_index
    si.wi = si.to_local(-ray.d)
    return si


def has_gradients(obj) -> bool:
    """Whether any parameter of ``obj`` (a BSDF or an emitter, or None) has
    gradients enabled (asked with gradients resumed: ``mi.render`` builds the
    transport inside ``dr.suspend_grad``, where every answer is no)."""
    if obj is None:
        return False
    params = mi.traverse(obj)
    with dr.resume_grad():
        return any(dr.is_array_v(params[k]) and dr.grad_enabled(params[k]) for k in params.keys())


def _drop_black_layers(atlas: PatchAtlas, entries, rho, le):
    """Leave out layers that are black and emit nothing, unless their BSDF or
    emitter has gradients enabled: a black wall's reflectance still has a
    derivative, which needs the wall's patches (the transport's term)."""
    keep = np.zeros(atlas.count, bool)
    dropped_area = 0.0
    for rec, e in zip(atlas.shapes, entries):
        layers = []
        differentiable = has_gradients(e.shape.bsdf()) or has_gradients(e.shape.emitter())
        for k, layer in enumerate(rec.layers):
            sl = slice(rec.first + k * rec.count, rec.first + (k + 1) * rec.count)
            # NaN counts as not black, so validation reports it.
            live = differentiable or not ((rho[sl] == 0).all() and (le[sl] == 0).all())
            if live:
                layers.append(layer)
                keep[sl] = True
            else:
                dropped_area += e.area
        e.layers = layers
    return keep, dropped_area


def _validate(atlas: PatchAtlas, rho, le, approximated):
    """Refuse NaN, negative and (for rho) above-1 values per shape;
    ``approximated``: ``{shape name: BSDF}`` of the shapes whose rho is a
    non-diffuse BSDF's diffuse approximation, which need not be a
    reflectance at all: the message says so and what to use instead."""
    for rec in atlas.shapes:
        sl = slice(rec.first, rec.first + rec.total)
        bsdf = approximated.get(rec.name)
        source = f" (the diffuse approximation of {bsdf})" if bsdf else ""
        for what, values in (("reflectance" + source, rho[sl]), ("radiance", le[sl])):
            if not np.isfinite(values).all():
                raise AtlasError(f"{rec.label}: {what} is NaN or Inf on some patches")
            if (values < 0).any():
                raise AtlasError(f"{rec.label}: negative {what} ({values.min():g})")
        if (rho[sl] > 1).any() and bsdf:
            raise AtlasError(
                f"{rec.label}: the diffuse approximation of {bsdf} gives {rho[sl].max():g} on some "
                f"patches, which is not a reflectance (a non-diffuse BSDF's diffuse reflectance need not be "
                f"at most 1) and makes the transport no contraction; use a diffuse BSDF, or a BSDF whose "
                f"diffuse reflectance is at most 1"
            )
        if (rho[sl] > 1).any():
            raise AtlasError(f"{rec.label}: reflectance above 1 ({rho[sl].max():g}) makes the transport no contraction")
