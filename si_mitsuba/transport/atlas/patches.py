"""The patch atlas: a radiance texture of exact-area patches over a scene,
and its Dr.Jit lookups (built by :func:`si_mitsuba.transport.atlas.build.build_atlas`).

Patches are numbered shape by shape and layer by layer (a shape's front
layer, then its back layer: :class:`ShapeRecord`). A mesh patch is a
sub-triangle of one triangle, or on a dense mesh a group of whole triangles
(:func:`~si_mitsuba.transport.atlas.geometry.group_triangles`): every
triangle of the group points to the group's patch in the per-triangle
table, so a hit on any of them finds it, and a point of the group is drawn
by area over its triangles (:meth:`PatchAtlas.locate`). Per patch the atlas holds
the area (exact, float64 on the numpy side: ``area64``), the reflectance
``rho``, the area emission ``emission_area`` and the emission ``emission``
(area emission plus the first shot of delta emitters), on the patch's side:
at the patch centre for uniform materials, the patch's average for
textured ones (``m x m`` stratified samples, ``m = ceil(2 sqrt(texels /
patches of the layer))`` in [2, 64], at most 2^24 samples per layer:
:func:`~si_mitsuba.transport.atlas.build.patch_samples`). The lookups map a ray hit to its patch
(:meth:`PatchAtlas.lookup`, :meth:`PatchAtlas.lookup_sides`) and a patch
parameter to a point (:meth:`PatchAtlas.locate`, :meth:`PatchAtlas.sample`),
by the closed forms of :mod:`si_mitsuba.transport.atlas.geometry`; they are
usable inside symbolic loops.

Usage::

    atlas = build_atlas(scene, patches=16384)
    pi = scene.ray_intersect_preliminary(ray, coherent=True)
    patch, valid = atlas.lookup(pi, ray, pi.is_valid())
    # a line walk: the patch the ray arrives on and the one facing beyond
    arrive, arrive_ok, beyond, beyond_ok = atlas.lookup_sides(pi, ray, True)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from ...errors import AtlasError
from ..lines import SceneExtent, SceneLink
from . import geometry as g
from .first_shot import reflected_first_shot

__all__ = ["AtlasError", "INVALID", "PatchAtlas", "PatchLayout", "ShapeRecord"]

INVALID = 0xFFFFFFFF

# Rows of the per-shape affine maps in PatchAtlas._frames.
_TO_WORLD, _NORMAL, _TO_LOCAL, _FRAME_ROWS = 0, 3, 6, 9


@dataclass
class ShapeRecord:
    """Patches of one scene shape."""

    index: int  # its slot (lines.ShapeSlots): index into scene.shapes(), then the shapes of groups per instance
    name: str  # shape_name: the shape's id, else its file, else what it is
    type: str  # mesh | sphere | disk | cylinder
    first: int  # first patch (front layer, else the back layer)
    count: int  # patches per layer
    layers: tuple  # ('front',), ('back',) or ('front', 'back')
    resolution: object  # meshes: (min n, max n) over triangles; grids: (n_u, n_v)
    area: float  # exact surface area of one layer (float64)
    label: str = ""  # how messages name the shape (shape_label: id, file, type, BSDF, place)

    @property
    def total(self) -> int:
        return self.count * len(self.layers)


@dataclass
class PatchLayout:
    """The numpy tables of one patch numbering, as the build assembles them
    (``S`` shapes of the scene, ``T`` triangles of all meshes with patches,
    ``P`` patches)."""

    shapes: list  # ShapeRecord per shape with patches
    skipped_zero_area: int  # zero-area triangles left without patches
    area64: np.ndarray  # (P,) exact patch areas
    patch_shape: np.ndarray  # (P,) slot (lines.ShapeSlots): index into scene.shapes(), then instances' shapes
    patch_elem: np.ndarray  # (P,) triangle (over all meshes) of a mesh patch, else 0
    patch_code: np.ndarray  # (P,) sub-triangle or grid cell, with geometry.BACK_BIT
    shape_table: np.ndarray  # (S, 4) kind, first triangle, front and back layer's first patch
    grid_table: np.ndarray  # (S, 4) n_u, n_v, flipped normals, 0
    tri_table: np.ndarray  # (T, 2) resolution n, first patch within the layer
    tri_normal: np.ndarray  # (T, 3) unit normal of the front side
    tri_shape: np.ndarray  # (T,) slot of the triangle's shape
    tri_p: np.ndarray  # (T, 3, 3) p0, p1 - p0, p2 - p0
    frames: np.ndarray  # (S, 9, 4) to_world, normal matrix, to_local
    kinds: frozenset  # the geometry.KIND_* present
    slots: object  # lines.ShapeSlots: how a hit finds its row of shape_table (S rows)
    # Groups of triangles (geometry.group_triangles), M member triangles in all:
    patch_members: np.ndarray = None  # (P, 2) first member, member count (0: not a group)
    member_tri: np.ndarray = None  # (M,) triangle (over all meshes) of each member
    member_cdf: np.ndarray = None  # (M,) cumulative area fraction in its group (1 at the last)

    @property
    def count(self) -> int:
        return int(self.area64.size)


class PatchPoint(NamedTuple):
    """A point on a patch (:meth:`PatchAtlas.locate`)."""

    p: mi.Point3f
    n: mi.Normal3f  # the side's normal
    prim_uv: mi.Point2f  # for the shape's own intersection routine
    prim_index: mi.UInt32


class PointLookup(NamedTuple):
    """A hit's patch and where in it the hit lies (:meth:`PatchAtlas.lookup_point`)."""

    patch: mi.UInt32
    valid: mi.Bool
    s: mi.Float
    t: mi.Float


class SideLookup(NamedTuple):
    """Both sides of a hit (:meth:`PatchAtlas.lookup_sides`)."""

    arrive: mi.UInt32  # the patch on the side the ray arrives on
    arrive_ok: mi.Bool
    ahead: mi.UInt32  # the patch on the opposite side, facing the segment beyond the hit
    ahead_ok: mi.Bool


class PatchAtlas:
    """Patches of a scene (module docstring): the device tables of a
    :class:`PatchLayout` and, once the build sets them
    (:meth:`set_materials`), ``rho``, ``emission_area``, ``emission`` and
    ``first_shot_irradiance`` (numpy ``(P, 3)`` or None). Use
    :func:`~si_mitsuba.transport.atlas.build.build_atlas`."""

    def __init__(self, scene: mi.Scene | SceneLink, layout: PatchLayout, budget: int):
        # The scene through a link (lines.SceneLink), and its extent, computed once.
        self.link = SceneLink.of(scene)
        self.extent = SceneExtent.of(self.link.scene)
        self.budget = budget
        self.count = layout.count
        self.shapes = layout.shapes
        # The surfaces a hit can be on (lines.ShapeSlots): the scene's shapes,
        # then the shapes of groups as each instance places them.
        self.slots = layout.slots
        self.skipped_zero_area = layout.skipped_zero_area
        self.area64 = layout.area64
        self.area = mi.Float(self.area64.astype(np.float32))
        self._patch_shape = mi.UInt32(layout.patch_shape)
        self._patch_elem = mi.UInt32(layout.patch_elem)
        self._patch_code = mi.UInt32(layout.patch_code)
        # Per-shape and per-triangle records are packed, so one gather of a
        # vector fetches a record (the lookup runs once per line hit).
        self._shape_kind = layout.shape_table[:, 0].copy()
        self._shape_table = mi.UInt32(layout.shape_table.ravel())
        self._grid_table = mi.UInt32(layout.grid_table.ravel())
        self._tri_table = mi.UInt32(layout.tri_table.ravel())
        self._tri_normal = _vector(layout.tri_normal)
        self._tri_p0 = _vector(layout.tri_p[:, 0])
        self._tri_e1 = _vector(layout.tri_p[:, 1])
        self._tri_e2 = _vector(layout.tri_p[:, 2])
        # What a line hit on a mesh needs, fused: per slot its first triangle, per
        # triangle one record of two packets (lookup_sides: two gathers a hit).
        self._slot_tri, self._tri_sides = _mesh_records(layout)
        # Rows of the analytic shapes' affine maps, _FRAME_ROWS per shape:
        # to_world (3 rows), normal matrix (3, w = 0), to_local (3).
        self._frames = mi.Float(layout.frames.astype(np.float32).ravel())
        self._has_mesh = g.KIND_MESH in layout.kinds
        self._has_analytic = bool(layout.kinds - {g.KIND_MESH})
        self._needs_point = self._has_analytic
        # Groups: per patch (first member, count), per member its triangle and
        # the cumulative area fraction (float32, the last of a group exactly 1).
        members = layout.patch_members if layout.patch_members is not None else np.zeros((self.count, 2), np.uint32)
        self._has_groups = bool(members.size and members[:, 1].max() > 0)
        self._group_steps = int(members[:, 1].max()).bit_length() if self._has_groups else 0
        self._patch_members = mi.UInt32(members.ravel() if self._has_groups else np.zeros(0, np.uint32))
        self._member_tri = mi.UInt32(layout.member_tri if self._has_groups else np.zeros(0, np.uint32))
        cdf = layout.member_cdf if self._has_groups else np.zeros(0)
        self._member_cdf = mi.Float(cdf.astype(np.float32))
        dr.make_opaque(*self._tables())
        self.rho = self.emission_area = self.emission = None
        self.first_shot_irradiance = None
        # The scene's delta surfaces (transport.delta.DeltaSurfaces), None without any: the build sets it.
        self.delta = None

    @property
    def scene(self) -> mi.Scene:
        """The scene (through :attr:`link`)."""
        return self.link.scene

    def set_materials(self, rho: np.ndarray, le: np.ndarray, first_shot_irradiance=None) -> None:
        """Set ``rho`` and the area emission ``le`` (numpy ``(P, 3)``
        float64) and, with the mean irradiance of delta emitters (numpy
        ``(P, 3)`` or None), the emission ``le + rho / pi * E``."""
        self.rho = mi.Color3f(rho.T.astype(np.float32))
        self.emission_area = mi.Color3f(le.T.astype(np.float32))
        emission = le
        self.first_shot_irradiance = first_shot_irradiance
        if first_shot_irradiance is not None:
            emission = le + reflected_first_shot(rho, first_shot_irradiance)
        self.emission = mi.Color3f(emission.T.astype(np.float32))
        dr.make_opaque(self.rho, self.emission_area, self.emission)

    # ------------------------------------------------------------ points on patches
    def locate(self, patch: mi.UInt32, s: mi.Float, t: mi.Float, active=True):
        """Point of patch parameter (s, t), the side's normal, and for the
        shape's intersection routine prim_uv and prim_index.

        (s, t) are barycentric in the sub-triangle (s, t >= 0, s + t <= 1)
        for meshes, and the cell's grid parameters in [0, 1]^2 otherwise.
        For a group of triangles (a dense mesh's patch) (s, t) are taken as
        barycentric in the unit triangle too and mapped onto the group by a
        map that preserves area: ``uniform_triangle_to_square`` gives ``(x,
        y)`` in the unit square, ``x`` picks the member whose cumulative area
        fraction interval holds it (and is rescaled to that interval), and
        ``square_to_uniform_triangle`` gives the point in the member. A
        uniform (s, t) is therefore a uniform point on the group, and
        stratified (s, t) are stratified over its area.
        """
        shape = dr.gather(mi.UInt32, self._patch_shape, patch, active)
        code = dr.gather(mi.UInt32, self._patch_code, patch, active)
        record = dr.gather(mi.Vector4u, self._shape_table, shape, active)
        kind = record.x
        p = dr.zeros(mi.Point3f, dr.width(patch))
        n = dr.zeros(mi.Vector3f, dr.width(patch))
        prim_uv = dr.zeros(mi.Point2f, dr.width(patch))
        prim_index = dr.zeros(mi.UInt32, dr.width(patch))
        if self._has_mesh:
            m = active & (kind == g.KIND_MESH)
            tri = dr.gather(mi.UInt32, self._patch_elem, patch, m)
            if self._has_groups:
                tri, code, s, t = self._group_member(patch, tri, code, s, t, m)
            res = mi.Float(dr.gather(mi.Vector2u, self._tri_table, tri, m).x)
            a, b, c = g.subtriangle_corners(code)
            bary = (a + (b - a) * s + (c - a) * t) / res
            p0 = dr.gather(mi.Point3f, self._tri_p0, tri, m)
            e1 = dr.gather(mi.Vector3f, self._tri_e1, tri, m)
            e2 = dr.gather(mi.Vector3f, self._tri_e2, tri, m)
            p[m] = p0 + e1 * bary.x + e2 * bary.y
            n[m] = dr.gather(mi.Vector3f, self._tri_normal, tri, m)
            prim_uv[m] = bary
            prim_index[m] = tri - record.y
        if self._has_analytic:
            m = active & (kind != g.KIND_MESH)
            grid = dr.gather(mi.Vector4u, self._grid_table, shape, m)
            nu, nv = grid.x, grid.y
            gu = (mi.Float(code & g.CELL_MAX) + s) / mi.Float(nu)
            gv = (mi.Float((code >> g.CELL_BITS) & g.CELL_MAX) + t) / mi.Float(nv)
            sin_phi, cos_phi = dr.sincos(dr.two_pi * gu)
            sphere = kind == g.KIND_SPHERE
            disk = kind == g.KIND_DISK
            z = dr.clip(2.0 * gv - 1.0, -1.0, 1.0)
            radial = dr.select(sphere, dr.safe_sqrt(1.0 - z * z), dr.select(disk, dr.safe_sqrt(gv), 1.0))
            local = mi.Point3f(radial * cos_phi, radial * sin_phi, dr.select(sphere, z, dr.select(disk, 0.0, gv)))
            n_local = _analytic_normal(local, sphere, disk)
            p[m] = mi.Point3f(self._affine(shape, _TO_WORLD, local, m))
            n[m] = dr.normalize(self._affine(shape, _NORMAL, n_local, m))
            prim_uv[m] = mi.Point2f(local.x, local.y)
        back = (code & g.BACK_BIT) != 0
        n = dr.select(back, -n, n)
        return PatchPoint(p, mi.Normal3f(n), prim_uv, prim_index)

    def _group_member(self, patch, tri, code, s, t, active):
        """For the patches that are groups of triangles: the member triangle
        holding the point ``(s, t)`` of :meth:`locate`, its cell code (the
        whole triangle, resolution 1, the layer's bit kept) and the point's
        barycentric coordinates in it; other patches pass unchanged. A
        binary search over the group's cumulative area fractions of
        ``_group_steps`` fixed steps (usable in symbolic loops)."""
        members = dr.gather(mi.Vector2u, self._patch_members, patch, active)
        grouped = active & (members.y > 0)
        # (Mitsuba's inverse warp divides by 1 - s: at the vertex s = 1, which a texture's
        # strata reach, it gives 0 / 0; any square.y is that vertex)
        square = mi.warp.uniform_triangle_to_square(mi.Point2f(s, t))
        square = mi.Point2f(square.x, dr.select(s < 1.0, dr.clip(square.y, 0.0, 1.0), 0.0))
        lo, hi = mi.UInt32(members.x), members.x + dr.maximum(members.y, 1) - 1
        for _ in range(self._group_steps):
            mid = (lo + hi) >> 1
            right = dr.gather(mi.Float, self._member_cdf, mid, grouped & (lo < hi)) <= square.x
            lo = dr.select(right & (lo < hi), mid + 1, lo)
            hi = dr.select(~right & (lo < hi), mid, hi)
        upper = dr.gather(mi.Float, self._member_cdf, lo, grouped)
        inner = lo > members.x
        lower = dr.select(inner, dr.gather(mi.Float, self._member_cdf, lo - 1, grouped & inner), 0.0)
        # (each member has area > 0, so upper > lower: the guard never acts)
        x = dr.clip((square.x - lower) / dr.maximum(upper - lower, 1e-30), 0.0, 1.0)
        bary = mi.warp.square_to_uniform_triangle(mi.Point2f(x, square.y))
        tri = dr.select(grouped, dr.gather(mi.UInt32, self._member_tri, lo, grouped), tri)
        code = dr.select(grouped, code & g.BACK_BIT, code)
        return tri, code, dr.select(grouped, bary.x, s), dr.select(grouped, bary.y, t)

    def _rows(self, shape, which, active):
        """The three rows (mi.Vector4f) of one of a shape's affine maps."""
        base = shape * _FRAME_ROWS + which
        return [dr.gather(mi.Vector4f, self._frames, base + r, active) for r in range(3)]

    def _affine(self, shape, which, p, active, rows=None, w=1.0):
        """Map p by one of the shape's maps (w = 0: its linear part)."""
        rows = rows or self._rows(shape, which, active)
        return mi.Vector3f(*[dr.fma(r.x, p.x, dr.fma(r.y, p.y, dr.fma(r.z, p.z, r.w * w))) for r in rows])

    def cosine_landing(self, patch: mi.UInt32, u_point: mi.Point2f, u_dir: mi.Point2f, active=True):
        """``(patch, valid)`` where a cosine-distributed ray from a uniform
        point of each ``patch`` (its side's hemisphere; ``u_point`` and
        ``u_dir`` in [0, 1)^2) lands: the escape rays of the ambient start
        and of the control variate, and the contraction's. The rays start
        ``extent.offset`` off the surface."""
        p, n = self.sample(patch, u_point, active)
        w = mi.Frame3f(n).to_world(mi.warp.square_to_cosine_hemisphere(u_dir))
        ray = mi.Ray3f(p + n * self.extent.offset, w)
        return self.lookup(self.scene.ray_intersect_preliminary(ray, active=active), ray, active)

    def sample(self, patch: mi.UInt32, u: mi.Point2f, active=True):
        """A uniform point on each patch and the normal of its side.

        The normal points into the half-space the patch's side sees.
        """
        if self.count == 0:
            raise AtlasError("sample: the atlas has no patches (no shape reflects or emits)")
        st = mi.Point2f(u)
        if self._has_mesh:
            shape = dr.gather(mi.UInt32, self._patch_shape, patch, active)
            kind = dr.gather(mi.Vector4u, self._shape_table, shape, active).x
            tri = mi.warp.square_to_uniform_triangle(u)
            st = dr.select(kind == g.KIND_MESH, tri, st)
        p, n, _, _ = self.locate(patch, st.x, st.y, active)
        return p, n

    # ------------------------------------------------------------ lookup of hits

    def lookup(self, pi: mi.PreliminaryIntersection3f, ray, active=True):
        """The patch a ray hits, and whether there is one on that side.

        ``ray`` is the ``mi.Ray3f`` that gave ``pi`` (or only its direction,
        a ``mi.Vector3f``, when all shapes with patches are meshes: the
        analytic shapes' patches need the hit point). The layer is the side
        the ray arrives on: front where ``dot(n, d) < 0`` with Mitsuba's
        geometric normal. ``valid`` is False where the surface has no patch
        on that side. Usable inside a symbolic ``dr.while_loop``.
        """
        record, local, front, active = self._hit(pi, ray, active)
        return _on_side(record, local, front, active)

    def lookup_point(self, pi: mi.PreliminaryIntersection3f, ray: mi.Ray3f, active=True):
        """:meth:`lookup` and where in its patch the hit lies: ``(patch,
        valid, s, t)`` with ``(s, t)`` the patch parameters of
        :meth:`locate` (barycentric in the sub-triangle for meshes, the
        cell's grid parameters in [0, 1]^2 otherwise), clamped to the patch:
        what interpolating between patches needs. For a group of triangles
        ``(s, t)`` are the hit's barycentric coordinates in the triangle hit,
        not :meth:`locate`'s parameter of the group."""
        record, local, front, active, x, y = self._hit(pi, ray, active, lattice=True)
        patch, valid = _on_side(record, local, front, active)
        code = dr.gather(mi.UInt32, self._patch_code, patch, valid)
        kind = record.x
        # Grid cells: the distance from the cell's lower corner (iu, iv).
        s = x - mi.Float(code & g.CELL_MAX)
        t = y - mi.Float((code >> g.CELL_BITS) & g.CELL_MAX)
        if self._has_mesh:
            # The sub-triangle's corners in lattice units; b - a and c - a are
            # (+-1, 0) and (0, +-1), so each parameter is one signed distance.
            a, b, c = g.subtriangle_corners(code)
            mesh = kind == g.KIND_MESH
            s = dr.select(mesh, (x - a.x) * (b.x - a.x), s)
            t = dr.select(mesh, (y - a.y) * (c.y - a.y), t)
            s, t = dr.clip(s, 0.0, 1.0), dr.clip(t, 0.0, 1.0)
            over = mesh & (s + t > 1)
            total = dr.maximum(s + t, 1e-12)  # (s + t > 1 here: the guard never acts)
            s, t = dr.select(over, s / total, s), dr.select(over, t / total, t)
        return PointLookup(patch, valid, dr.clip(s, 0.0, 1.0), dr.clip(t, 0.0, 1.0))

    def lookup_sides(self, pi: mi.PreliminaryIntersection3f, ray, active=True):
        """Both sides of a hit in one lookup: ``(patch, valid)`` of the side
        the ray arrives on (as :meth:`lookup`), then of the opposite side
        (the patch that faces the segment beyond the hit)."""
        if not self._has_analytic:  # meshes alone: the fused records (_mesh_records)
            return self._mesh_sides(pi, ray, active)
        return self._general_sides(pi, ray, active)

    def _general_sides(self, pi, ray, active=True) -> SideLookup:
        """:meth:`lookup_sides` by the shape's record, its triangle's and its
        grid's (any shapes)."""
        record, local, front, active = self._hit(pi, ray, active)
        return SideLookup(*_on_side(record, local, front, active), *_on_side(record, local, ~front, active))

    def _mesh_sides(self, pi, ray, active=True) -> SideLookup:
        """:meth:`lookup_sides` where every shape with patches is a mesh: the
        slot's first triangle (one word), then the triangle's fused record
        (two packets of four words: :func:`_mesh_records`), where the
        general lookup gathers the shape's record, the triangle's record and
        its normal apart."""
        d = ray.d if isinstance(ray, mi.Ray3f) else mi.Vector3f(ray)
        active = mi.Bool(active) & pi.is_valid()
        offset = dr.gather(mi.UInt32, self._slot_tri, self.slots.of(pi, active), active)
        active &= offset != INVALID
        tri = 2 * (offset + pi.prim_index)
        head = dr.gather(mi.Vector4u, self._tri_sides, tri, active)
        bits = dr.gather(mi.Vector4u, self._tri_sides, tri + 1, active)
        normal = mi.Vector3f(*(dr.reinterpret_array(mi.Float, bits[k]) for k in range(3)))
        front = dr.dot(normal, d) < 0
        local = g.subtriangle_index(pi.prim_uv.x, pi.prim_uv.y, head.x)
        arrive = dr.select(front, head.y, head.z)
        ahead = dr.select(front, head.z, head.y)
        arrive_ok = active & (arrive != INVALID)
        ahead_ok = active & (ahead != INVALID)
        return SideLookup(
            dr.select(arrive_ok, arrive + local, 0), arrive_ok, dr.select(ahead_ok, ahead + local, 0), ahead_ok
        )

    def _hit(self, pi, ray, active, lattice: bool = False):
        """Shape record, patch within the layer, side and mask of hits; with
        ``lattice`` also the hit's lattice coordinates (meshes: barycentric
        times the resolution; grids: grid parameters times the cell counts,
        clamped into the cell found)."""
        if isinstance(ray, mi.Ray3f):
            d, o = ray.d, ray.o
        else:
            d, o = mi.Vector3f(ray), None
            if self._needs_point:
                raise AtlasError(
                    "lookup: parameter ray must be the mi.Ray3f "
                    "(not only its direction) when the scene "
                    "has a sphere, disk or cylinder with "
                    "patches"
                )
        active = mi.Bool(active) & pi.is_valid()
        shape = self.slots.of(pi, active)
        record = dr.gather(mi.Vector4u, self._shape_table, shape, active)
        kind, tri_offset = record.x, record.y
        active &= kind != g.KIND_NONE
        local = mi.UInt32(0)
        front = mi.Bool(True)
        x, y = mi.Float(0), mi.Float(0)
        if self._has_mesh:
            m = active & (kind == g.KIND_MESH)
            tri = tri_offset + pi.prim_index
            tri_record = dr.gather(mi.Vector2u, self._tri_table, tri, m)
            res, first = tri_record.x, tri_record.y
            normal = dr.gather(mi.Vector3f, self._tri_normal, tri, m)
            k = g.subtriangle_index(pi.prim_uv.x, pi.prim_uv.y, res)
            local = dr.select(m, first + k, local)
            front = dr.select(m, dr.dot(normal, d) < 0, front)
            active &= ~m | (res > 0)
            if lattice:
                x = dr.select(m, pi.prim_uv.x * mi.Float(res), x)
                y = dr.select(m, pi.prim_uv.y * mi.Float(res), y)
        if self._has_analytic:
            m = active & (kind != g.KIND_MESH)
            disk = kind == g.KIND_DISK
            sphere = kind == g.KIND_SPHERE
            # Local coordinates from the hit point: spheres and cylinders
            # leave pi.prim_uv empty, disks do on some backends.
            rows = self._rows(shape, _TO_LOCAL, m)
            q = self._affine(shape, _TO_LOCAL, o + d * pi.t, m, rows)
            qx, qy = q.x, q.y
            su = g.azimuth_fraction(qx, qy)
            sv = dr.select(sphere, 0.5 * (dr.clip(q.z, -1.0, 1.0) + 1.0), dr.select(disk, qx * qx + qy * qy, q.z))
            grid = dr.gather(mi.Vector4u, self._grid_table, shape, m)
            n_local = _analytic_normal(q, sphere, disk)
            # dot(n_world, d) has the sign of dot(n_local, to_local d)
            # (the normal matrix is to_local transposed), times the flip.
            d_local = self._affine(shape, _TO_LOCAL, d, m, rows, w=0.0)
            facing = dr.dot(n_local, d_local)
            facing = dr.select(grid.z != 0, -facing, facing)
            cell = g.grid_cell(su, sv, grid.x, grid.y)
            local = dr.select(m, cell, local)
            front = dr.select(m, facing < 0, front)
            if lattice:
                # Clamped into the cell found (rounding at a cell's edge, or su = 1).
                # (lanes the mask leaves out gathered n_u = 0: an integer division by it traps)
                nu = dr.maximum(grid.x, 1)
                iu, iv = mi.Float(cell % nu), mi.Float(cell // nu)
                x = dr.select(m, dr.clip(su * mi.Float(grid.x), iu, iu + 1.0), x)
                y = dr.select(m, dr.clip(sv * mi.Float(grid.y), iv, iv + 1.0), y)
        if lattice:
            return record, local, front, active, x, y
        return record, local, front, active

    # ------------------------------------------------------------ export

    def to_numpy(self, values):
        """numpy (P, 3) of a Color3f / (P,) of a Float over the patches."""
        a = np.asarray(values)
        if a.ndim == 2 and a.shape[0] == 3:
            return a.T.copy()
        return a.copy()

    def patch_shape(self) -> np.ndarray:
        """numpy (P,) the slot of every patch's shape (:attr:`slots`: an index
        into ``scene.shapes()``, then the shapes of groups per instance)."""
        return np.asarray(self._patch_shape)

    def patch_kind(self) -> np.ndarray:
        """numpy (P,) the kind of every patch's shape (``geometry.KIND_MESH``,
        ``KIND_SPHERE``, ...): whether :meth:`locate` reads its ``(s, t)``
        as barycentric (meshes) or as grid parameters."""
        return self._shape_kind[self.patch_shape()]

    def patch_element(self) -> np.ndarray:
        """numpy (P,) the triangle of every mesh patch, numbered over the
        triangles of all meshes with patches in the atlas's order (0 for the
        patches of analytic shapes): a mesh patch's sub-triangle lies in it."""
        return np.asarray(self._patch_elem)

    def patch_code(self) -> np.ndarray:
        """numpy (P,) the packed cell of every patch (``geometry``: the
        sub-triangle's ``(i, j, down)`` or the grid cell's ``(iu, iv)``, with
        ``geometry.BACK_BIT`` on the back layer)."""
        return np.asarray(self._patch_code)

    def triangles(self) -> tuple[np.ndarray, ...]:
        """numpy ``(n, p0, e1, e2)`` of every triangle of the meshes with
        patches (numbered as :meth:`patch_element`): its resolution ``(T,)``
        and its corner and edges ``(T, 3)`` as the device holds them (float32
        values, as float64)."""
        n = np.asarray(self._tri_table).reshape(-1, 2)[:, 0]
        p0, e1, e2 = (np.asarray(v, np.float64).reshape(-1, 3) for v in (self._tri_p0, self._tri_e1, self._tri_e2))
        return n, p0, e1, e2

    def patch_triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """numpy ``(members (P, 2), member_tri (M,))``: per patch the first
        member and the member count of a group of triangles (count 0: not a
        group; a sub-triangle of :meth:`patch_element`), and each member's
        triangle (numbered as :meth:`patch_element`)."""
        if not self._has_groups:
            return np.zeros((self.count, 2), np.int64), np.zeros(0, np.int64)
        members = np.asarray(self._patch_members).reshape(-1, 2).astype(np.int64)
        return members, np.asarray(self._member_tri).astype(np.int64)

    def _tables(self) -> tuple:
        """The atlas's device tables of geometry, numbering and groups (4-byte entries)."""
        return (
            self.area,
            self._patch_shape,
            self._patch_elem,
            self._patch_code,
            self._shape_table,
            self._grid_table,
            self._tri_table,
            self._tri_normal,
            self._tri_p0,
            self._tri_e1,
            self._tri_e2,
            self._slot_tri,
            self._tri_sides,
            self._frames,
            self._patch_members,
            self._member_tri,
            self._member_cdf,
        )

    def device_bytes(self) -> int:
        """Bytes of the atlas's device tables (geometry, numbering, groups and
        materials; not the scene's own meshes)."""
        total = sum(4 * dr.width(x) for x in self._tables())
        for colour in (self.rho, self.emission_area, self.emission):
            total += 0 if colour is None else 12 * dr.width(colour)
        return int(total)

    def grid_sizes(self) -> np.ndarray:
        """numpy (S, 2) ``(n_u, n_v)`` of the grid of every shape of the
        scene (indexed by slot, :attr:`slots`; 1 x 1 for shapes without a grid)."""
        return np.asarray(self._grid_table).reshape(-1, 4)[:, :2].copy()

    def __repr__(self):
        return f"PatchAtlas[count={self.count}, shapes={len(self.shapes)}, skipped_zero_area={self.skipped_zero_area}]"


def _mesh_records(layout: PatchLayout) -> tuple[mi.UInt32, mi.UInt32]:
    """``(slot_tri, tri_sides)`` of :meth:`PatchAtlas._mesh_sides`: per slot
    the first triangle of a mesh with patches (INVALID for any other
    shape); per triangle eight words, the resolution ``n``, the first patch
    of its sub-triangles on the front layer and on the back layer (the
    layer's first patch plus the triangle's first within the layer;
    INVALID where the side has no layer or the triangle no patches), 0,
    then the front normal's three floats (as bits), 0."""
    kind, tri_offset, front, back = layout.shape_table.astype(np.int64).T
    res, first = layout.tri_table.astype(np.int64).T
    shape = layout.tri_shape.astype(np.int64)
    rows = np.zeros((res.size, 8), np.uint32)
    rows[:, 0] = res
    for column, base in ((1, front), (2, back)):
        b = base[shape]
        rows[:, column] = np.where((b != INVALID) & (res > 0), (b + first) % 2**32, INVALID)
    rows[:, 4:7] = np.ascontiguousarray(layout.tri_normal, np.float32).reshape(-1, 3).view(np.uint32)
    slot_tri = np.where(kind == g.KIND_MESH, tri_offset, INVALID).astype(np.uint32)
    return mi.UInt32(slot_tri), mi.UInt32(rows.ravel())


def _on_side(record, local, front, active):
    """(patch, valid) of a hit's layer on the given side."""
    base = dr.select(front, record.z, record.w)
    valid = active & (base != INVALID)
    return dr.select(valid, base + local, 0), valid


def _analytic_normal(local, sphere, disk) -> mi.Vector3f:
    """The normal of an analytic shape at the local point ``local`` (the
    unit sphere, the unit disk in z = 0, the unit cylinder along z)."""
    return mi.Vector3f(
        dr.select(disk, 0.0, local.x),
        dr.select(disk, 0.0, local.y),
        dr.select(sphere, local.z, dr.select(disk, 1.0, 0.0)),
    )


def _vector(a: np.ndarray) -> mi.Float:
    """A flat (x0, y0, z0, x1, ...) table, gathered as mi.Vector3f."""
    return mi.Float(np.ascontiguousarray(a, dtype=np.float32).ravel())
