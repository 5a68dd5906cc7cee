"""The patch atlas: a radiance texture of exact-area patches over a scene.

Every shape that reflects (non-black diffuse reflectance) or emits (an area
emitter) gets patches (see :mod:`si_mitsuba.transport.geometry` for the
parametrisations): meshes of every kind Mitsuba loads (``rectangle`` and
``cube`` are meshes; so are ``obj``, ``ply``, ``serialized`` and the merged
meshes of an optimised load) are split per triangle into ``n^2``
sub-triangles, ``n`` from the triangle's area and the budget; ``sphere``,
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
(the BSDF's diffuse reflectance at the patch centre, on the patch's side,
so textures work), emission ``Le`` (the area emitter's radiance at the
patch centre, for that side), plus — with ``first_shot`` — the light of
point, spot and directional emitters reflected once (``rho / pi * E``,
see :mod:`si_mitsuba.transport.first_shot`).

What it leaves out: non-diffuse BSDFs (refused unless
``diffuse_approximation``), instances, curves, SDF grids and ellipsoids
(refused when they reflect or emit), spectral variants (RGB only).
Textures, vertex-colour attributes and area emitters are evaluated once, at
the patch centre (the midpoint rule: exact on average for linear data).

Usage::

    atlas = build_atlas(scene, patches=16384)
    pi = scene.ray_intersect_preliminary(ray, coherent=True)
    patch, valid = atlas.lookup(pi, ray, pi.is_valid())
    # a line walk: the patch the ray arrives on and the one facing beyond
    arrive, arrive_ok, beyond, beyond_ok = atlas.lookup_sides(pi, ray, True)
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from . import geometry as g

INVALID = 0xFFFFFFFF

# BSDF lobes other than diffuse reflection: any of them makes a BSDF
# non-diffuse for the atlas.
_NON_DIFFUSE_LOBES = (int(mi.BSDFFlags.All)
                      & ~int(mi.BSDFFlags.DiffuseReflection))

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

# Rows of the per-shape affine maps in PatchAtlas._frames.
_TO_WORLD, _NORMAL, _TO_LOCAL, _FRAME_ROWS = 0, 3, 6, 9

# A layer's share of the area that may turn out black before the resolution
# is recomputed for the layers that remain.
_REBUDGET_FRACTION = 0.05


class AtlasError(ValueError):
    """Bad scene or parameter for the patch atlas (names shape/parameter)."""


@dataclass
class ShapeRecord:
    """Patches of one scene shape."""
    index: int            # index into scene.shapes() (= pi.shape_index)
    name: str             # the shape's id; for a merged mesh, its BSDF's id
    type: str             # mesh | sphere | disk | cylinder
    first: int            # first patch (front layer, else the back layer)
    count: int            # patches per layer
    layers: tuple         # ('front',), ('back',) or ('front', 'back')
    resolution: object    # meshes: (min n, max n) over triangles; grids: (n_u, n_v)
    area: float           # exact surface area of one layer (float64)

    @property
    def total(self) -> int:
        return self.count * len(self.layers)


@dataclass
class _Entry:
    """Build-time state of one shape (before the patch numbering exists)."""
    index: int
    shape: object
    name: str
    kind: int
    layers: list
    area: float
    grid: object = None                  # TriangleGrid or (n_u, n_v)
    local_frame: tuple = None            # mesh: (vertices, faces); analytic:
                                         #   (to_world, normal matrix, to_local)


def shape_name(shape) -> str:
    """The shape's id; for a merged mesh (no id) its BSDF's id."""
    name = shape.id()
    if not name:
        bsdf = shape.bsdf()
        name = bsdf.id() if bsdf is not None and bsdf.id() else ""
        name = f"merged mesh of BSDF '{name}'" if name else "unnamed shape"
    return name


def _numpy(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


class PatchAtlas:
    """Patches of a scene; see the module docstring. Use :func:`build_atlas`."""

    def __init__(self, scene: mi.Scene, patches: int = 16384,
                 diffuse_approximation: bool = False,
                 first_shot: bool = True, first_shot_points: int = 4):
        _check_count("patches", patches)
        _check_count("first_shot_points", first_shot_points)
        self.scene = scene
        self.budget = int(patches)
        self.skipped_zero_area = 0

        entries = self._classify(scene, diffuse_approximation)
        if len(scene.emitters()) == 0:
            warnings.warn("build_atlas: the scene has no emitter; the "
                          "solution is zero everywhere", stacklevel=3)

        # Resolution from the budget; layers found black are dropped, and
        # the budget is spread again if they held a noticeable share.
        for attempt in range(2):
            self._assemble(entries, self._target_area(entries))
            rho, le = self._evaluate_materials(entries)
            kept, dropped_area = self._drop_black_layers(entries, rho, le)
            total_area = sum(e.area * len(e.layers) for e in entries)
            if dropped_area <= _REBUDGET_FRACTION * (total_area + dropped_area) \
                    or attempt == 1:
                break
            entries = [e for e in entries if e.layers]
        entries = [e for e in entries if e.layers]
        rho, le = rho[kept], le[kept]
        self._assemble(entries, None)
        self._validate(rho, le)

        self.rho = mi.Color3f(rho.T.astype(np.float32))
        self.emission_area = mi.Color3f(le.T.astype(np.float32))
        emission = le
        self.first_shot_irradiance = None
        if first_shot:
            from .first_shot import first_shot_irradiance
            e_fs = first_shot_irradiance(scene, self, first_shot_points)
            if e_fs is not None:
                self.first_shot_irradiance = e_fs
                emission = le + rho / math.pi * e_fs
        self.emission = mi.Color3f(emission.T.astype(np.float32))
        dr.make_opaque(self.rho, self.emission_area, self.emission)
        if self.count > 2 * self.budget:
            # Every triangle gets at least one patch.
            warnings.warn(f"build_atlas: {self.count} patches for a budget "
                          f"(parameter patches) of {self.budget}: the scene "
                          f"has more triangles than the budget", stacklevel=3)
        if self.skipped_zero_area:
            mi.Log(mi.LogLevel.Warn, f"build_atlas: skipped "
                   f"{self.skipped_zero_area} zero-area triangles")

    # ------------------------------------------------------------------
    # Build
    # ------------------------------------------------------------------

    def _classify(self, scene, diffuse_approximation):
        """One entry per shape that reflects or emits, with its layers."""
        entries = []
        for index, shape in enumerate(scene.shapes()):
            name = shape_name(shape)
            bsdf = shape.bsdf()
            emitter = shape.emitter()
            if emitter is not None and not mi.has_flag(
                    emitter.flags(), mi.EmitterFlags.Surface):
                emitter = None
            from .media import is_medium_boundary
            if is_medium_boundary(shape) and emitter is None:
                continue            # an index-matched medium boundary: lines pass it
            kind = _SHAPE_KINDS.get(shape.shape_type())
            if kind is None:
                if bsdf is not None or emitter is not None:
                    raise AtlasError(
                        f"shape '{name}': {shape.class_name()} shapes are "
                        f"not supported by the patch atlas (meshes, sphere, "
                        f"disk and cylinder are)")
                continue
            flags = int(bsdf.flags()) if bsdf is not None else 0
            if bsdf is not None and flags & _NON_DIFFUSE_LOBES:
                bsdf_name = bsdf.id() or "(no id)"
                lobes = [k for k, v in mi.BSDFFlags.__members__.items()
                         if k in ("Null", "DiffuseTransmission",
                                  "GlossyReflection", "GlossyTransmission",
                                  "DeltaReflection", "DeltaTransmission")
                         and flags & int(v)]
                message = (f"shape '{name}': BSDF '{bsdf_name}' of type "
                           f"{bsdf.class_name()} is not diffuse (lobes: "
                           f"{', '.join(lobes)}); parameter "
                           f"diffuse_approximation=True uses its diffuse "
                           f"reflectance instead")
                if not diffuse_approximation:
                    raise AtlasError(message)
                warnings.warn(message.replace("parameter diffuse_approximation"
                                              "=True uses", "using"),
                              stacklevel=4)
            layers = ["front"]
            if bsdf is not None and mi.has_flag(bsdf.flags(),
                                                mi.BSDFFlags.BackSide):
                layers.append("back")
            entry = _Entry(index=index, shape=shape, name=name, kind=kind,
                           layers=layers, area=0.0)
            self._prepare_geometry(entry)
            entries.append(entry)
        return entries

    def _prepare_geometry(self, e: _Entry):
        """Exact area (float64) and, for analytic shapes, the local frame."""
        shape = e.shape
        if e.kind == g.KIND_MESH:
            v = _numpy(shape.vertex_positions_buffer()).reshape(-1, 3)
            f = np.asarray(shape.faces_buffer(), dtype=np.int64).reshape(-1, 3)
            e.local_frame = (v, f)
            a, _ = g.triangle_areas(v[f[:, 0]], v[f[:, 1]], v[f[:, 2]])
            e.area = float(a.sum())
            return
        m = _numpy(mi.traverse(shape)["to_world"].matrix).reshape(4, 4)
        lin = m[:3, :3]
        cols = [lin[:, 0], lin[:, 1], lin[:, 2]]
        lens = [float(np.linalg.norm(c)) for c in cols]
        tol = _SIMILARITY_TOLERANCE

        def orthogonal(a, b):
            return abs(float(np.dot(a, b))) <= tol * np.linalg.norm(a) * \
                np.linalg.norm(b)

        if e.kind == g.KIND_SPHERE:
            if not (np.allclose(lens, lens[0], rtol=tol) and orthogonal(
                    cols[0], cols[1]) and orthogonal(cols[1], cols[2])
                    and orthogonal(cols[0], cols[2])):
                raise AtlasError(f"shape '{e.name}': to_world of a sphere "
                                 f"must be a similarity (no non-uniform "
                                 f"scale or shear)")
            e.area = 4.0 * math.pi * lens[0] ** 2
        elif e.kind == g.KIND_DISK:
            e.area = math.pi * float(np.linalg.norm(np.cross(cols[0],
                                                             cols[1])))
        else:
            if not (math.isclose(lens[0], lens[1], rel_tol=tol) and
                    orthogonal(cols[0], cols[1]) and
                    orthogonal(cols[0], cols[2]) and
                    orthogonal(cols[1], cols[2])):
                raise AtlasError(f"shape '{e.name}': to_world of a cylinder "
                                 f"must keep its cross-section circular")
            e.area = 2.0 * math.pi * lens[0] * lens[2]
        if not (e.area > 0 and math.isfinite(e.area)):
            raise AtlasError(f"shape '{e.name}': to_world gives area "
                             f"{e.area}")
        normal = np.linalg.inv(lin).T
        if shape.has_flipped_normals():
            normal = -normal
        e.local_frame = (m[:3, :], normal, np.linalg.inv(m)[:3, :])

    def _target_area(self, entries):
        total = sum(e.area * len(e.layers) for e in entries)
        return total / self.budget if total > 0 else 1.0

    def _assemble(self, entries, target_area):
        """Per-shape grids (when target_area is given) and the Dr.Jit tables."""
        n_shapes = len(self.scene.shapes())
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
        tri_n, tri_first, tri_normal, tri_p = [], [], [], []
        p_shape, p_elem, p_code, p_area = [], [], [], []
        records = []
        first, tri_count, skipped = 0, 0, 0
        for e in entries:
            if target_area is not None:
                e.grid = self._grid(e, target_area)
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
                tri_p.append(np.stack([v[f[:, 0]], v[f[:, 1]] - v[f[:, 0]],
                                       v[f[:, 2]] - v[f[:, 0]]], axis=1))
                count = grid.count
                elem = grid.patch_tri.astype(np.int64) + tri_count
                code = grid.patch_code
                area = grid.patch_area
                used = grid.n[grid.n > 0]
                resolution = (int(used.min()), int(used.max())) if used.size \
                    else (0, 0)
                tri_count += grid.n.size
            else:
                nu, nv = e.grid
                n_u[i], n_v[i] = nu, nv
                to_world[i], normal_m[i, :, :3], to_local[i] = e.local_frame
                flipped[i] = e.shape.has_flipped_normals()
                count = nu * nv
                cells = np.arange(count, dtype=np.int64)
                elem = np.zeros(count, np.int64)
                code = ((cells % nu) | ((cells // nu) << g.CELL_BITS)
                        ).astype(np.uint32)
                area = np.full(count, e.area / count)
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
                first += count
            records.append(ShapeRecord(
                index=i, name=e.name, type=g.KIND_NAMES[e.kind], first=base,
                count=count, layers=tuple(e.layers), resolution=resolution,
                area=e.area))

        def cat(parts, dtype, shape=(0,)):
            return np.concatenate(parts).astype(dtype) if parts else \
                np.zeros(shape, dtype)

        self.count = first
        self.shapes = records
        self.skipped_zero_area = skipped
        self.area64 = cat(p_area, np.float64)
        self.area = mi.Float(self.area64.astype(np.float32))
        self._patch_shape = mi.UInt32(cat(p_shape, np.uint32))
        self._patch_elem = mi.UInt32(cat(p_elem, np.uint32))
        self._patch_code = mi.UInt32(cat(p_code, np.uint32))
        # Per-shape and per-triangle records are packed, so one gather of a
        # vector fetches a record (the lookup runs once per line hit).
        self._shape_kind_np = kind
        self._shape_table = mi.UInt32(np.stack(
            [kind, tri_offset, front_base, back_base], 1).ravel())
        self._grid_table = mi.UInt32(np.stack(
            [n_u, n_v, flipped, np.zeros_like(n_u)], 1).ravel())
        self._tri_table = mi.UInt32(np.stack(
            [cat(tri_n, np.uint32), cat(tri_first, np.uint32)], 1).ravel())
        self._tri_normal = _vector(cat(tri_normal, np.float64, (0, 3)))
        tp = cat(tri_p, np.float64, (0, 3, 3))
        self._tri_p0 = _vector(tp[:, 0])
        self._tri_e1 = _vector(tp[:, 1])
        self._tri_e2 = _vector(tp[:, 2])
        # Rows of the analytic shapes' affine maps, _FRAME_ROWS per shape:
        # to_world (3 rows), normal matrix (3, w = 0), to_local (3).
        self._frames = mi.Float(np.concatenate(
            [to_world, normal_m, to_local], axis=1).astype(np.float32).ravel())
        kinds = set(int(e.kind) for e in entries)
        self._has_mesh = g.KIND_MESH in kinds
        self._has_analytic = bool(kinds - {g.KIND_MESH})
        self._needs_point = self._has_analytic
        dr.make_opaque(self.area, self._patch_shape, self._patch_elem,
                       self._patch_code, self._shape_table, self._grid_table,
                       self._tri_table, self._tri_normal,
                       self._tri_p0, self._tri_e1, self._tri_e2,
                       self._frames)

    def _grid(self, e: _Entry, target_area):
        if e.kind == g.KIND_MESH:
            v, f = e.local_frame
            return g.triangle_grid(v, f, e.shape.has_flipped_normals(),
                                   target_area)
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

    def _evaluate_materials(self, entries):
        """rho and Le (numpy (P, 3) float64) at every patch centre."""
        rho = np.zeros((self.count, 3))
        le = np.zeros((self.count, 3))
        for rec, e in zip(self.shapes, entries):
            bsdf, emitter = e.shape.bsdf(), e.shape.emitter()
            if emitter is not None and not mi.has_flag(
                    emitter.flags(), mi.EmitterFlags.Surface):
                emitter = None
            if rec.count == 0:       # a mesh of zero-area triangles only
                continue
            for k, layer in enumerate(rec.layers):
                start = rec.first + k * rec.count
                patch = dr.arange(mi.UInt32, start, start + rec.count)
                si = self._centre_interaction(patch, e)
                sl = slice(start, start + rec.count)
                if bsdf is not None:
                    rho[sl] = _numpy(bsdf.eval_diffuse_reflectance(si)).T
                if emitter is not None:
                    le[sl] = _numpy(emitter.eval(si)).T
        return rho, le

    def _centre_interaction(self, patch, e: _Entry):
        """A SurfaceInteraction at the patch centres, seen from its side."""
        is_tri = e.kind == g.KIND_MESH
        s = mi.Float(1.0 / 3.0 if is_tri else 0.5)
        p, n, prim_uv, prim_index = self._locate(patch, s, s)
        # A ray arriving along -n (the side's normal) at distance delta.
        delta = dr.maximum(dr.sqrt(dr.gather(mi.Float, self.area, patch)),
                           1e-4) * 1e-2
        ray = mi.Ray3f(p + n * delta, -n)
        pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(patch))
        pi.t = delta
        pi.prim_uv = prim_uv
        pi.prim_index = prim_index
        pi.shape_index = mi.UInt32(e.index)
        pi.shape = mi.ShapePtr(e.shape)
        # The shape's own routine (the preliminary intersection's one needs
        # fields only a traced ray sets); it leaves wi to the caller.
        si = e.shape.compute_surface_interaction(ray, pi, mi.RayFlags.All)
        si.t = pi.t
        si.shape = pi.shape
        si.prim_index = pi.prim_index
        si.wi = si.to_local(-ray.d)
        return si

    def _drop_black_layers(self, entries, rho, le):
        """Leave out layers that are black and emit nothing."""
        keep = np.zeros(self.count, bool)
        dropped_area = 0.0
        for rec, e in zip(self.shapes, entries):
            layers = []
            for k, layer in enumerate(rec.layers):
                sl = slice(rec.first + k * rec.count,
                           rec.first + (k + 1) * rec.count)
                # NaN counts as not black, so validation reports it.
                live = not ((rho[sl] == 0).all() and (le[sl] == 0).all())
                if live:
                    layers.append(layer)
                    keep[sl] = True
                else:
                    dropped_area += e.area
            e.layers = layers
        return keep, dropped_area

    def _validate(self, rho, le):
        for rec in self.shapes:
            sl = slice(rec.first, rec.first + rec.total)
            for what, values in (("reflectance", rho[sl]),
                                 ("radiance", le[sl])):
                if not np.isfinite(values).all():
                    raise AtlasError(f"shape '{rec.name}': {what} is NaN "
                                     f"or Inf on some patches")
                if (values < 0).any():
                    raise AtlasError(f"shape '{rec.name}': negative {what} "
                                     f"({values.min():g})")
            if (rho[sl] > 1).any():
                raise AtlasError(
                    f"shape '{rec.name}': reflectance above 1 ("
                    f"{rho[sl].max():g}) makes the transport no contraction")

    # ------------------------------------------------------------------
    # Points on patches
    # ------------------------------------------------------------------

    def _locate(self, patch: mi.UInt32, s: mi.Float, t: mi.Float,
                active=True):
        """Point of patch parameter (s, t), the side's normal, and for the
        shape's intersection routine prim_uv and prim_index.

        (s, t) are barycentric in the sub-triangle (s, t >= 0, s + t <= 1)
        for meshes, and the cell's grid parameters in [0, 1]^2 otherwise.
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
            gv = (mi.Float((code >> g.CELL_BITS) & g.CELL_MAX) + t) / \
                mi.Float(nv)
            sin_phi, cos_phi = dr.sincos(dr.two_pi * gu)
            sphere = kind == g.KIND_SPHERE
            disk = kind == g.KIND_DISK
            z = dr.clip(2.0 * gv - 1.0, -1.0, 1.0)
            radial = dr.select(sphere, dr.safe_sqrt(1.0 - z * z),
                               dr.select(disk, dr.safe_sqrt(gv), 1.0))
            local = mi.Point3f(radial * cos_phi, radial * sin_phi,
                               dr.select(sphere, z,
                                         dr.select(disk, 0.0, gv)))
            n_local = mi.Vector3f(
                dr.select(disk, 0.0, local.x), dr.select(disk, 0.0, local.y),
                dr.select(sphere, z, dr.select(disk, 1.0, 0.0)))
            p[m] = mi.Point3f(self._affine(shape, _TO_WORLD, local, m))
            n[m] = dr.normalize(self._affine(shape, _NORMAL, n_local, m))
            prim_uv[m] = mi.Point2f(local.x, local.y)
        back = (code & g.BACK_BIT) != 0
        n = dr.select(back, -n, n)
        return p, mi.Normal3f(n), prim_uv, prim_index

    def _rows(self, shape, which, active):
        """The three rows (mi.Vector4f) of one of a shape's affine maps."""
        base = shape * _FRAME_ROWS + which
        return [dr.gather(mi.Vector4f, self._frames, base + r, active)
                for r in range(3)]

    def _affine(self, shape, which, p, active, rows=None, w=1.0):
        """Map p by one of the shape's maps (w = 0: its linear part)."""
        rows = rows or self._rows(shape, which, active)
        return mi.Vector3f(*[dr.fma(r.x, p.x, dr.fma(r.y, p.y, dr.fma(
            r.z, p.z, r.w * w))) for r in rows])

    def sample(self, patch: mi.UInt32, u: mi.Point2f, active=True):
        """A uniform point on each patch and the normal of its side.

        The normal points into the half-space the patch's side sees.
        """
        if self.count == 0:
            raise AtlasError("sample: the atlas has no patches (no shape "
                             "reflects or emits)")
        st = mi.Point2f(u)
        if self._has_mesh:
            shape = dr.gather(mi.UInt32, self._patch_shape, patch, active)
            kind = dr.gather(mi.Vector4u, self._shape_table, shape, active).x
            tri = mi.warp.square_to_uniform_triangle(u)
            st = dr.select(kind == g.KIND_MESH, tri, st)
        p, n, _, _ = self._locate(patch, st.x, st.y, active)
        return p, n

    # ------------------------------------------------------------------
    # Lookup of hits
    # ------------------------------------------------------------------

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

    def lookup_sides(self, pi: mi.PreliminaryIntersection3f, ray,
                     active=True):
        """Both sides of a hit in one lookup: ``(patch, valid)`` of the side
        the ray arrives on (as :meth:`lookup`), then of the opposite side
        (the patch that faces the segment beyond the hit)."""
        record, local, front, active = self._hit(pi, ray, active)
        return (*_on_side(record, local, front, active),
                *_on_side(record, local, ~front, active))

    def _hit(self, pi, ray, active):
        """Shape record, patch within the layer, side and mask of hits."""
        if isinstance(ray, mi.Ray3f):
            d, o = ray.d, ray.o
        else:
            d, o = mi.Vector3f(ray), None
            if self._needs_point:
                raise AtlasError("lookup: parameter ray must be the mi.Ray3f "
                                 "(not only its direction) when the scene "
                                 "has a sphere, disk or cylinder with "
                                 "patches")
        active = mi.Bool(active) & pi.is_valid()
        shape = dr.select(active, pi.shape_index, 0)
        record = dr.gather(mi.Vector4u, self._shape_table, shape, active)
        kind, tri_offset = record.x, record.y
        active &= kind != g.KIND_NONE
        local = mi.UInt32(0)
        front = mi.Bool(True)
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
            sv = dr.select(sphere, 0.5 * (dr.clip(q.z, -1.0, 1.0) + 1.0),
                           dr.select(disk, qx * qx + qy * qy, q.z))
            grid = dr.gather(mi.Vector4u, self._grid_table, shape, m)
            n_local = mi.Vector3f(dr.select(disk, 0.0, qx),
                                  dr.select(disk, 0.0, qy),
                                  dr.select(sphere, q.z,
                                            dr.select(disk, 1.0, 0.0)))
            # dot(n_world, d) has the sign of dot(n_local, to_local d)
            # (the normal matrix is to_local transposed), times the flip.
            d_local = self._affine(shape, _TO_LOCAL, d, m, rows, w=0.0)
            facing = dr.dot(n_local, d_local)
            facing = dr.select(grid.z != 0, -facing, facing)
            local = dr.select(m, g.grid_cell(su, sv, grid.x, grid.y), local)
            front = dr.select(m, facing < 0, front)
        return record, local, front, active

    # ------------------------------------------------------------------
    # Export
    # ------------------------------------------------------------------

    def to_numpy(self, values):
        """numpy (P, 3) of a Color3f / (P,) of a Float over the patches."""
        a = np.asarray(values)
        if a.ndim == 2 and a.shape[0] == 3:
            return a.T.copy()
        return a.copy()

    def patch_shape(self) -> np.ndarray:
        """numpy (P,) index into ``scene.shapes()`` of every patch."""
        return np.asarray(self._patch_shape)

    def __repr__(self):
        return (f"PatchAtlas[count={self.count}, shapes={len(self.shapes)}, "
                f"skipped_zero_area={self.skipped_zero_area}]")


def _on_side(record, local, front, active):
    """(patch, valid) of a hit's layer on the given side."""
    base = dr.select(front, record.z, record.w)
    valid = active & (base != INVALID)
    return dr.select(valid, base + local, 0), valid


def _vector(a: np.ndarray) -> mi.Float:
    """A flat (x0, y0, z0, x1, ...) table, gathered as mi.Vector3f."""
    return mi.Float(np.ascontiguousarray(a, dtype=np.float32).ravel())


def _check_count(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
            and not (isinstance(value, float) and value.is_integer()):
        raise AtlasError(f"parameter {name} must be an integer, got "
                         f"{value!r}")
    if value < 1:
        raise AtlasError(f"parameter {name} must be at least 1, got {value}")


def build_atlas(scene: mi.Scene, patches: int = 16384,
                diffuse_approximation: bool = False, first_shot: bool = True,
                first_shot_points: int = 4) -> PatchAtlas:
    """The patch atlas of ``scene`` (see :class:`PatchAtlas`).

    ``patches``: the budget for the whole scene (all layers);
    ``diffuse_approximation``: accept non-diffuse BSDFs through their diffuse
    reflectance (with a warning) instead of refusing them;
    ``first_shot``: add the once-reflected light of point, spot and
    directional emitters to ``emission``; ``first_shot_points``: m, the
    shadow-ray points per patch are m^2 (stratified).
    """
    return PatchAtlas(scene, patches, diffuse_approximation, first_shot,
                      first_shot_points)
