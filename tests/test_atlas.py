"""The patch atlas: exact areas, lookup of hits, sampling, materials, bad input.

Exact answers: closed-form surface areas (computed here from the scene
parameters, not from Mitsuba), Mitsuba's own intersection and texture
evaluation at the patches, the known Cornell box colours, and the
sub-triangle numbering written out in numpy.
"""

import math
import struct
import zlib

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.atlas import geometry
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.atlas.patches import AtlasError

T = mi.ScalarTransform4f
LAMP = {"type": "point", "position": [0.0, 0.0, 5.0]}
TWOSIDED = {"type": "twosided", "bsdf": {"type": "diffuse"}}


def load(optimize=True, **shapes):
    return mi.load_dict({"type": "scene", "lamp": LAMP, **shapes}, optimize=optimize)


def record(atlas, name):
    return next(r for r in atlas.shapes if r.name == name)


def layer_area(atlas, rec, k=0):
    sl = slice(rec.first + k * rec.count, rec.first + (k + 1) * rec.count)
    return atlas.area64[sl].sum()


def write_obj(path):
    """A unit right tetrahedron: 3 right triangles of area 1/2 and one
    equilateral of side sqrt(2) (area sqrt(3)/2), plus a degenerate face."""
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 2 0 0\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\nf 1 2 5\n")
    return 1.5 + math.sqrt(3) / 2


def write_ply(path, sx, sy):
    """An ASCII PLY quad of sx by sy in z = 0 (normal +z)."""
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
        "property float y\nproperty float z\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
        f"0 0 0\n{sx} 0 0\n{sx} {sy} 0\n0 {sy} 0\n3 0 1 2\n3 0 2 3\n"
    )
    return sx * sy


def write_serialized(path, sx, sy):
    """A Mitsuba .serialized (format version 4, single precision) quad of
    sx by sy in z = 0."""
    v = np.array([[0, 0, 0], [sx, 0, 0], [sx, sy, 0], [0, sy, 0]], "<f4")
    f = np.array([[0, 1, 2], [0, 2, 3]], "<u4")
    body = struct.pack("<I", 0x1000) + b"quad\0" + struct.pack("<QQ", len(v), len(f)) + v.tobytes() + f.tobytes()
    path.write_bytes(struct.pack("<HH", 0x041C, 4) + zlib.compress(body) + struct.pack("<QI", 0, 1))
    return sx * sy


# ------------------------------------------------------------ Areas


def test_patch_areas_sum_to_exact_surface_areas(tmp_path):
    obj_area = write_obj(tmp_path / "tet.obj")
    ply_area = write_ply(tmp_path / "quad.ply", 1.5, 0.5)
    ser_area = write_serialized(tmp_path / "quad.serialized", 0.75, 2.0)
    scene = load(
        rect={"type": "rectangle", "to_world": T().translate([0, 0, -3]).rotate([0, 1, 0], 20).scale([2.0, 0.5, 1.0])},
        cube={"type": "cube", "to_world": T().translate([4, 0, 0]).scale([0.5, 1.0, 2.0])},
        tet={"type": "obj", "filename": str(tmp_path / "tet.obj"), "to_world": T().translate([-4, 0, 0]).scale(2.0)},
        quad={"type": "ply", "filename": str(tmp_path / "quad.ply")},
        ser={
            "type": "serialized",
            "filename": str(tmp_path / "quad.serialized"),
            "to_world": T().translate([0, 0, 6]).scale([2.0, 1.0, 1.0]),
        },
        sph={"type": "sphere", "center": [0, 4, 0], "radius": 0.7},
        disk={"type": "disk", "to_world": T().translate([0, -4, 0]).rotate([1, 0, 0], 40).scale([1.5, 0.5, 1.0])},
        cyl={"type": "cylinder", "p0": [3, 3, 0], "p1": [4, 5, 1], "radius": 0.3},
    )
    atlas = build_atlas(scene, patches=20000)
    exact = {
        "rect": 4 * 2.0 * 0.5,
        "cube": 2 * (1 * 2 + 1 * 4 + 2 * 4),  # faces of 1 x 2 x 4
        "tet": 4 * obj_area,
        "quad": ply_area,
        "ser": 2.0 * ser_area,
        "sph": 4 * math.pi * 0.7**2,
        "disk": math.pi * 1.5 * 0.5,
        "cyl": 2 * math.pi * 0.3 * math.sqrt(1 + 4 + 1),
    }
    for name, area in exact.items():
        rec = record(atlas, name)
        assert layer_area(atlas, rec) == pytest.approx(area, rel=2e-6), name
        assert rec.area == pytest.approx(area, rel=2e-6), name
    assert atlas.skipped_zero_area == 1  # the tetrahedron's flat face
    assert atlas.area64.sum() == pytest.approx(sum(exact.values()), rel=2e-6)
    assert np.allclose(np.asarray(atlas.area), atlas.area64, rtol=1e-6)


def test_patch_areas_are_near_uniform_at_a_budget():
    scene = load(
        big={"type": "rectangle", "to_world": T().scale([3.0, 1.0, 1.0])},
        small={"type": "rectangle", "to_world": T().translate([0, 0, 2]).scale(0.2)},
        sph={"type": "sphere", "center": [0, 0, -3]},
        disk={"type": "disk", "to_world": T().translate([0, 4, 0])},
        cyl={"type": "cylinder", "p0": [0, -4, 0], "p1": [0, -4, 2]},
    )
    budget = 8000
    atlas = build_atlas(scene, patches=budget)
    target = atlas.area64.sum() / budget
    assert abs(atlas.count - budget) < 0.1 * budget
    # Triangles: n = round(sqrt(A / a)) keeps every patch within a factor 2
    # of the target (the smallest shape gets n >= 1 anyway).
    big = record(atlas, "big")
    sl = slice(big.first, big.first + big.count)
    assert np.all(np.abs(atlas.area64[sl] / target - 1) < 0.1)
    for name in ("sph", "disk", "cyl"):
        rec = record(atlas, name)
        a = atlas.area64[rec.first : rec.first + rec.count]
        assert np.ptp(a) <= 1e-12 * a.max()  # equal by construction
        assert 0.8 < a[0] / target < 1.25, name


def test_budget_goes_to_the_shapes_that_get_patches():
    # A large black floor gets no patches; the small white square gets the
    # whole budget, not a share in proportion to its area.
    scene = load(
        black={
            "type": "rectangle",
            "to_world": T().scale(10.0),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}},
        },
        white={"type": "rectangle", "to_world": T().translate([0, 0, 1])},
    )
    atlas = build_atlas(scene, patches=2000)
    assert [r.name for r in atlas.shapes] == ["white"]
    assert abs(atlas.count - 2000) < 100


def test_more_triangles_than_the_budget_are_grouped(tmp_path):
    rows = [f"v {x} {y} 0" for y in range(11) for x in range(11)]
    faces = []
    for y in range(10):
        for x in range(10):
            a = 1 + x + 11 * y
            faces += [f"f {a} {a + 1} {a + 12}", f"f {a} {a + 12} {a + 11}"]
    (tmp_path / "grid.obj").write_text("\n".join(rows + faces) + "\n")
    scene = load(g={"type": "obj", "filename": str(tmp_path / "grid.obj")})
    atlas = build_atlas(scene, patches=20)
    assert abs(atlas.count - 20) <= 2  # groups of about 10 triangles
    assert atlas.area64.sum() == pytest.approx(100.0, rel=1e-9)
    # Without grouping every triangle is a patch, and the build says so.
    with pytest.warns(UserWarning, match="patches"):
        atlas = build_atlas(scene, patches=20, group_triangles=False)
    assert atlas.count == 200  # one patch per triangle
    assert atlas.area64.sum() == pytest.approx(100.0, rel=1e-9)


# ------------------------------------------------------------ Sub-triangle numbering


def test_subtriangle_index_and_decode_are_inverse_and_contain_the_point():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 7, 40, 255):
        k = np.arange(n * n)
        i, j, down = geometry.decode_subtriangle_numpy(k, n)
        assert np.all(i + j <= n - 1 - down)
        # Centroids map back to their own index (numpy and Dr.Jit).
        b1 = (i + np.where(down, 2, 1) / 3) / n
        b2 = (j + np.where(down, 2, 1) / 3) / n
        assert np.array_equal(geometry.subtriangle_index_numpy(b1, b2, n), k)
        got = geometry.subtriangle_index(mi.Float(b1), mi.Float(b2), mi.UInt32(np.full(k.size, n)))
        assert np.array_equal(np.asarray(got), k)
        # Random points: the returned cell contains them.
        b = rng.uniform(0, 1, (4000, 2))
        b = np.where(b.sum(1, keepdims=True) > 1, 1 - b, b)
        idx = np.asarray(geometry.subtriangle_index(mi.Float(b[:, 0]), mi.Float(b[:, 1]), mi.UInt32(n)))
        i, j, down = geometry.decode_subtriangle_numpy(idx, n)
        x, y = b[:, 0] * n - i, b[:, 1] * n - j
        eps = 1e-4
        inside_up = (x > -eps) & (y > -eps) & (x + y < 1 + eps)
        inside_down = (x < 1 + eps) & (y < 1 + eps) & (x + y > 1 - eps)
        assert np.all(np.where(down, inside_down, inside_up))


# ------------------------------------------------------------ Lookup


def lookup_scene(tmp_path, optimize):
    write_obj(tmp_path / "tet.obj")
    # Shapes far apart so rays aimed along the normal meet nothing else.
    return load(
        optimize=optimize,
        rect={"type": "rectangle", "bsdf": TWOSIDED, "to_world": T().translate([0, 0, 0]).rotate([1, 0, 0], 30)},
        rect1={"type": "rectangle", "to_world": T().translate([0, 0, 10])},
        cube={"type": "cube", "bsdf": TWOSIDED, "to_world": T().translate([10, 0, 0]).scale(0.5)},
        tet={"type": "obj", "filename": str(tmp_path / "tet.obj"), "to_world": T().translate([-10, 0, 0])},
        sph={"type": "sphere", "center": [0, 10, 0], "radius": 0.8, "bsdf": TWOSIDED},
        sph1={"type": "sphere", "center": [0, -10, 0], "radius": 0.8, "flip_normals": True},
        disk={
            "type": "disk",
            "bsdf": TWOSIDED,
            "to_world": T().translate([10, 10, 0]).rotate([0, 1, 0], 50).scale([1.0, 0.6, 1.0]),
        },
        cyl={"type": "cylinder", "p0": [-10, 10, 0], "p1": [-10, 10, 1.5], "radius": 0.5, "bsdf": TWOSIDED},
        cyl1={"type": "cylinder", "p0": [-10, -10, 0], "p1": [-9, -10, 1]},
    )


def aim(scene, atlas, patch, u, side, dist=1e-3):
    """Rays from `side` (+1: the patch's side, -1: the other) at sample
    points of `patch`; returns the lookup and Mitsuba's own hit."""
    p, n = atlas.sample(mi.UInt32(patch), mi.Point2f(u[:, 0], u[:, 1]))
    ray = mi.Ray3f(p + n * (side * dist), -n * side)
    pi = scene.ray_intersect_preliminary(ray)
    got, valid = atlas.lookup(pi, ray, True)
    si = scene.ray_intersect(ray)
    sides = [np.asarray(x) for x in atlas.lookup_sides(pi, ray, True)]
    return np.asarray(got), np.asarray(valid), p, n, si, sides


@pytest.mark.parametrize("optimize", [False, True])
def test_lookup_finds_the_patch_of_rays_aimed_at_it_on_every_shape(tmp_path, optimize):
    scene = lookup_scene(tmp_path, optimize)
    atlas = build_atlas(scene, patches=6000)
    rng = np.random.default_rng(5)
    names = {r.name: r for r in atlas.shapes}
    if optimize:  # the twosided rectangle and cube are merged
        assert len(atlas.shapes) == 8
        assert names["merged mesh of BSDF 'bsdf'"].layers == ("front", "back")
    else:
        assert len(atlas.shapes) == 9
        assert names["rect"].layers == ("front", "back")
    assert names["rect1"].layers == ("front",)
    assert names["sph1"].layers == ("front",)
    for rec in atlas.shapes:
        for k, layer in enumerate(rec.layers):
            patch = np.arange(rec.first + k * rec.count, rec.first + (k + 1) * rec.count)
            u = rng.uniform(0.05, 0.95, (patch.size, 2))
            got, valid, p, n, si, sides = aim(scene, atlas, patch, u, +1)
            assert valid.all(), (rec.name, layer)
            assert np.array_equal(got, patch), (rec.name, layer)
            # The sample lies on the surface (Mitsuba's hit) and its normal
            # is the side's: Mitsuba's normal for the front, reversed for
            # the back.
            assert np.allclose(np.asarray(si.p), np.asarray(p), atol=2e-5)
            sign = 1 if layer == "front" else -1
            cos = np.asarray(dr.dot(si.n, n)) * sign
            assert np.all(cos > 0.999), (rec.name, layer)
            # From the other side: the other layer, or nothing if one-sided.
            got2, valid2, _, _, _, _ = aim(scene, atlas, patch, u, -1)
            # lookup_sides gives both at once.
            assert np.array_equal(sides[0], got)
            assert np.array_equal(sides[1], valid)
            assert np.array_equal(sides[3], valid2)
            assert np.array_equal(sides[2][valid2], got2[valid2])
            if len(rec.layers) == 2:
                assert valid2.all()
                other = patch + (rec.count if k == 0 else -rec.count)
                assert np.array_equal(got2, other), (rec.name, layer)
            else:
                assert not valid2.any(), rec.name


def test_lookup_independent_geometry_of_sphere_zones_and_disk_annuli():
    scene = load(
        sph={"type": "sphere", "center": [1, 2, 3], "radius": 2.0},
        disk={"type": "disk", "to_world": T().translate([10, 0, 0]).scale(3.0)},
    )
    atlas = build_atlas(scene, patches=3000)
    rng = np.random.default_rng(2)
    sph, disk = record(atlas, "sph"), record(atlas, "disk")
    # Sphere: zone iv holds local z in [-1 + 2 iv / n_v, -1 + 2 (iv+1) / n_v],
    # sector iu holds phi in [2 pi iu / n_u, 2 pi (iu + 1) / n_u].
    z = rng.uniform(-1, 1, 5000)
    phi = rng.uniform(0, 2 * math.pi, 5000)
    q = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], 1)
    target = np.array([1, 2, 3]) + 2.0 * q
    o = target + 0.5 * q
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*(-q.T).astype(np.float32)))
    got, valid = atlas.lookup(scene.ray_intersect_preliminary(ray), ray, True)
    nu, nv = sph.resolution
    iu = np.floor(phi / (2 * math.pi) * nu).astype(int)
    iv = np.floor((z + 1) / 2 * nv).astype(int)
    expect = sph.first + iv * nu + iu
    got = np.asarray(got)
    # Rounding of the hit point can move points within 1e-5 of a border.
    far = (np.abs(phi / (2 * math.pi) * nu - np.rint(phi / (2 * math.pi) * nu)) > 1e-3) & (
        np.abs((z + 1) / 2 * nv - np.rint((z + 1) / 2 * nv)) > 1e-3
    )
    assert np.asarray(valid).all()
    assert np.array_equal(got[far], expect[far])
    assert far.mean() > 0.9
    # Disk: annulus iv holds r^2 in [iv / n_v, (iv + 1) / n_v].
    r2 = rng.uniform(0, 1, 5000)
    phi = rng.uniform(0, 2 * math.pi, 5000)
    x, y = 3 * np.sqrt(r2) * np.cos(phi), 3 * np.sqrt(r2) * np.sin(phi)
    ray = mi.Ray3f(mi.Point3f(mi.Float(10 + x), mi.Float(y), 1.0), mi.Vector3f(0, 0, -1))
    got, valid = atlas.lookup(scene.ray_intersect_preliminary(ray), ray, True)
    nu, nv = disk.resolution
    su, sv = phi / (2 * math.pi) * nu, r2 * nv
    expect = disk.first + np.floor(sv).astype(int) * nu + np.floor(su).astype(int)
    far = (np.abs(su - np.rint(su)) > 1e-3) & (np.abs(sv - np.rint(sv)) > 1e-3)
    assert np.asarray(valid).all()
    assert np.array_equal(np.asarray(got)[far], expect[far])


def test_lookup_works_in_a_symbolic_loop_through_all_hits():
    # Ten parallel twosided squares along z, one-sided ones in between.
    shapes = {}
    for k in range(10):
        shapes[f"s{k}"] = {
            "type": "rectangle",
            "bsdf": TWOSIDED if k % 2 == 0 else {"type": "diffuse"},
            "to_world": T().translate([0, 0, k]),
        }
    scene = load(optimize=False, **shapes)
    atlas = build_atlas(scene, patches=2000)

    @dr.syntax
    def walk(scene, atlas, ray):
        count = mi.UInt32(0)  # valid patch hits along the line
        total = mi.UInt32(0)  # sum of patch indices hit
        active = mi.Bool(True)  # the line has not left the scene
        while active:
            pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            active &= pi.is_valid()
            patch, valid = atlas.lookup(pi, ray, active)
            count += dr.select(valid, 1, 0)
            total += dr.select(valid, patch, 0)
            ray.o = dr.select(active, ray(pi.t) + ray.d * 1e-4, ray.o)
        return count, total

    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.95, 0.95, (512, 2))
    for dz, start in ((1.0, -1.0), (-1.0, 11.0)):
        ray = mi.Ray3f(mi.Point3f(mi.Float(xy[:, 0]), mi.Float(xy[:, 1]), start), mi.Vector3f(0, 0, dz))
        count, total = walk(scene, atlas, mi.Ray3f(ray))
        # Upward lines see the back of every square (normal +z): only the
        # five twosided ones count; downward lines see all ten fronts.
        assert np.all(np.asarray(count) == (5 if dz > 0 else 10))
        # The same patch index as tracing each square alone.
        expect = np.zeros(512, np.int64)
        for k in range(10):
            rec = record(atlas, f"s{k}")
            if dz > 0 and len(rec.layers) == 1:
                continue
            single = mi.Ray3f(mi.Point3f(mi.Float(xy[:, 0]), mi.Float(xy[:, 1]), k - dz * 0.5), ray.d)
            got, valid = atlas.lookup(scene.ray_intersect_preliminary(single), single, True)
            assert np.asarray(valid).all()
            expect += np.asarray(got)
        assert np.array_equal(np.asarray(total), expect)


def test_lookup_sides_in_a_symbolic_loop_matches_an_eager_walk():
    # Nested spheres (twosided and one-sided), a disk and a cylinder across
    # the lines: the compiled loop gives what a step-by-step walk gives.
    scene = load(
        optimize=False,
        a={"type": "sphere", "radius": 0.5, "bsdf": TWOSIDED},
        b={"type": "sphere", "radius": 1.0},
        c={"type": "sphere", "radius": 2.0, "bsdf": TWOSIDED},
        d={"type": "disk", "to_world": T().translate([0, 0, 0.75]).scale(2.0), "bsdf": TWOSIDED},
        e={"type": "cylinder", "p0": [0, -3, 0], "p1": [0, 3, 0], "radius": 1.5},
    )
    atlas = build_atlas(scene, patches=3000)

    @dr.syntax
    def walk(scene, atlas, ray):
        count = mi.UInt32(0)  # valid patch hits, both sides
        total = mi.UInt32(0)  # sum of their patch indices
        active = mi.Bool(True)  # the line has not left the scene
        while active:
            pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            active &= pi.is_valid()
            p1, ok1, p2, ok2 = atlas.lookup_sides(pi, ray, active)
            count += dr.select(ok1, 1, 0) + dr.select(ok2, 1, 0)
            total += dr.select(ok1, p1, 0) + dr.select(ok2, 7 * p2, 0)
            ray.o = dr.select(active, ray(pi.t) + ray.d * 1e-4, ray.o)
        return count, total

    rng = np.random.default_rng(4)
    n = 2000
    o = rng.normal(size=(n, 3))
    o = 4 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = -o + rng.uniform(-1.5, 1.5, (n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    count, total = walk(scene, atlas, mi.Ray3f(ray))
    # Eager walk: one preliminary intersection and lookup per Python step.
    e_count, e_total = np.zeros(n, np.int64), np.zeros(n, np.int64)
    eager = mi.Ray3f(ray)
    alive = np.ones(n, bool)
    for _ in range(20):
        pi = scene.ray_intersect_preliminary(eager)
        hit = np.asarray(pi.is_valid()) & alive
        p1, ok1 = (np.asarray(x) for x in atlas.lookup(pi, eager, True))
        back = mi.Ray3f(eager(pi.t), -eager.d)
        pi_back = mi.PreliminaryIntersection3f(pi)  # the same hit,
        pi_back.t = mi.Float(0.0)  # reached backwards
        p2, ok2 = (np.asarray(x) for x in atlas.lookup(pi_back, back, True))
        e_count += hit * (ok1.astype(int) + ok2)
        e_total += hit * (np.where(ok1, p1, 0) + 7 * np.where(ok2, p2, 0))
        alive = hit
        eager.o = mi.Point3f(dr.select(mi.Bool(hit), eager(pi.t) + eager.d * 1e-4, eager.o))
    assert not alive.any()
    assert np.array_equal(np.asarray(count), e_count)
    assert np.array_equal(np.asarray(total), e_total)
    assert e_count.max() >= 8


def _rays_through(scene, n, seed):
    """``n`` rays from a sphere around the scene's box aimed across it."""
    box = scene.bbox()
    centre = 0.5 * (np.asarray(box.min) + np.asarray(box.max))
    radius = 0.6 * np.linalg.norm(np.asarray(box.max) - np.asarray(box.min))
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = centre + radius * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = centre + rng.uniform(-0.4, 0.4, (n, 3)) * radius - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))


@pytest.mark.parametrize("which", ["cornell", "grouped", "instances"])
def test_the_fused_mesh_lookup_equals_the_general_one_at_every_hit(tmp_path, which):
    # lookup_sides in a scene of meshes alone reads the fused per-triangle records
    # (_mesh_sides) and the hit's shape_index as its slot; the general lookup reads the
    # shape's, the triangle's and the normal's tables apart, and the slot by registry id
    # (what OptiX needs). Hit by hit along lines through all their hits, both sides, they
    # agree: one-sided and twosided walls, emitters, triangles grouped into patches
    # (a dense mesh), a zero-area triangle, instances of a group.
    from pathlib import Path

    if which == "cornell":
        scene = mi.load_file(str(Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"))
        patches = 4096
    elif which == "grouped":
        rows = [f"v {x} {y} {0.1 * ((x * y) % 3)}" for y in range(11) for x in range(11)]
        faces = [f"f {1 + x + 11 * y} {2 + x + 11 * y} {13 + x + 11 * y}" for y in range(10) for x in range(10)]
        faces += [f"f {1 + x + 11 * y} {13 + x + 11 * y} {12 + x + 11 * y}" for y in range(10) for x in range(10)]
        (tmp_path / "grid.obj").write_text("\n".join(rows + faces + ["v 0 0 3", "f 1 1 122"]) + "\n")
        scene = load(
            g={"type": "obj", "filename": str(tmp_path / "grid.obj"), "bsdf": TWOSIDED},
            r={"type": "rectangle", "to_world": T().translate([5, 5, 1]).scale(5)},
        )
        patches = 30
    else:
        room = {"type": "shapegroup", "walls": {"type": "cube", "flip_normals": True, "bsdf": TWOSIDED}}
        scene = mi.load_dict(
            {
                "type": "scene",
                "room": room,
                "near": {"type": "instance", "shapegroup": {"type": "ref", "id": "room"}},
                "far": {
                    "type": "instance",
                    "shapegroup": {"type": "ref", "id": "room"},
                    "to_world": T().translate([3, 0, 0]).rotate([0, 0, 1], 30),
                },
                "lamp": {"type": "rectangle", "emitter": {"type": "area"}, "to_world": T().translate([1.5, 0, 0])},
            }
        )
        patches = 2000
    atlas = build_atlas(scene, patches=patches)
    assert not atlas._has_analytic
    if which == "grouped":
        assert atlas._has_groups and atlas.skipped_zero_area == 1
    ray = _rays_through(scene, 4000, seed=7)
    hits, arrive, ahead = 0, 0, 0
    for _ in range(12):  # every hit of every ray, eagerly
        pi = scene.ray_intersect_preliminary(ray)
        hit = pi.is_valid()
        fused, general = atlas._mesh_sides(pi, ray, hit), atlas._general_sides(pi, ray, hit)
        for a, b in zip(fused, general):
            assert np.array_equal(np.asarray(a), np.asarray(b))
        by_index = np.asarray(atlas.slots.of(pi, hit))
        atlas.slots._index_is_slot = False  # the slot from the registry id, as on OptiX
        assert np.array_equal(np.asarray(atlas.slots.of(pi, hit)), by_index)
        atlas.slots._index_is_slot = True
        hits += int(np.asarray(hit).sum())
        arrive += int(np.asarray(fused.arrive_ok).sum())
        ahead += int(np.asarray(fused.ahead_ok).sum())
        ray.o = mi.Point3f(dr.select(hit, ray(pi.t) + ray.d * 1e-4, ray.o))
        if not np.asarray(hit).any():
            break
    assert not np.asarray(hit).any() and hits > 4000 and arrive > 1000 and ahead > 1000


def test_lookup_with_a_bare_direction_needs_the_ray_for_analytic_shapes():
    scene = load(sph={"type": "sphere"})
    atlas = build_atlas(scene, patches=100)
    ray = mi.Ray3f(mi.Point3f(0, 0, 3), mi.Vector3f(0, 0, -1))
    pi = scene.ray_intersect_preliminary(ray)
    with pytest.raises(AtlasError, match="ray"):
        atlas.lookup(pi, ray.d, True)
    mesh = load(r={"type": "rectangle"})
    atlas = build_atlas(mesh, patches=100)
    pi = mesh.ray_intersect_preliminary(ray)
    assert np.asarray(atlas.lookup(pi, ray.d, True)[1]).all()


# ------------------------------------------------------------ Sampling


def test_sample_is_uniform_on_the_patch():
    scene = load(r={"type": "rectangle"}, s={"type": "sphere", "center": [0, 0, 4]})
    atlas = build_atlas(scene, patches=8)
    rng = np.random.default_rng(1)
    count = 100000
    u = rng.uniform(0, 1, (count, 2))
    u2 = mi.Point2f(u[:, 0], u[:, 1])
    # Rectangle: one patch per triangle at this budget; the first patch is
    # Mitsuba's first face. Uniform on a triangle: mean = centroid and
    # E[x x^T] = (sum v v^T + (sum v)(sum v)^T) / 12.
    rec = record(atlas, "r")
    assert rec.resolution == (1, 1)
    shape = scene.shapes()[rec.index]
    v = np.asarray(shape.vertex_positions_buffer()).reshape(-1, 3)
    f = np.asarray(shape.faces_buffer()).reshape(-1, 3)
    tri = v[f[0]].astype(np.float64)
    p, n = atlas.sample(mi.UInt32(np.full(count, rec.first)), u2)
    x = np.asarray(p).T.astype(np.float64)
    b = np.linalg.lstsq(np.stack([tri[1] - tri[0], tri[2] - tri[0]], 1), (x - tri[0]).T, rcond=None)[0]
    assert np.all(b > -1e-6) and np.all(b.sum(0) < 1 + 1e-6)
    sigma = np.sqrt(np.var(x, 0).max() / count)
    assert np.allclose(x.mean(0), tri.mean(0), atol=4 * sigma)
    second = (tri.T @ tri + np.outer(tri.sum(0), tri.sum(0))) / 12
    assert np.allclose(x.T @ x / count, second, atol=5e-3)
    assert np.allclose(np.asarray(n).T, [0, 0, 1])
    # Sphere patch (iu, iv) = (0, 0): z uniform in its zone and phi uniform
    # in its sector (Archimedes: uniform area), independent.
    rec = record(atlas, "s")
    nu, nv = rec.resolution
    p, n = atlas.sample(mi.UInt32(np.full(count, rec.first)), u2)
    q = np.asarray(p).T - [0, 0, 4]
    assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    assert np.allclose(np.asarray(n).T, q, atol=1e-5)
    zs = np.sort((q[:, 2] + 1) / 2 * nv)
    phis = np.sort(np.mod(np.arctan2(q[:, 1], q[:, 0]), 2 * math.pi) / (2 * math.pi) * nu)
    grid = (np.arange(count) + 0.5) / count
    # Kolmogorov-Smirnov distance against uniform on [0, 1] (p = 1e-4: 1.9).
    ks = 1.95 / math.sqrt(count)
    assert np.max(np.abs(zs - grid)) < ks + 1e-5
    assert np.max(np.abs(phis - grid)) < ks + 1e-5
    assert abs(np.corrcoef(q[:, 2], np.arctan2(q[:, 1], q[:, 0]))[0, 1]) < 0.02


# ------------------------------------------------------------ Materials


def test_cornell_box_optimised_load_gets_the_known_colours():
    cb = mi.cornell_box()
    scene = mi.load_dict(cb)  # optimize=True by default
    assert len(scene.shapes()) == 4
    atlas = build_atlas(scene, patches=16384)
    assert len(atlas.shapes) == 4
    colour = {"red-wall": "red", "green-wall": "green", "light": "white", "merged mesh of BSDF 'white'": "white"}
    rho = atlas.to_numpy(atlas.rho)
    le = atlas.to_numpy(atlas.emission_area)
    for rec in atlas.shapes:
        sl = slice(rec.first, rec.first + rec.total)
        expect = cb[colour[rec.name]]["reflectance"]["value"]
        assert rec.layers == ("front",)
        assert np.allclose(rho[sl], expect, atol=1e-6), rec.name
        radiance = cb["light"]["emitter"]["radiance"]["value"] if rec.name == "light" else [0, 0, 0]
        assert np.allclose(le[sl], radiance, rtol=1e-6), rec.name
    areas = {
        "red-wall": 4.0,
        "green-wall": 4.0,
        "light": 0.46 * 0.38,
        "merged mesh of BSDF 'white'": 12 + 6 * 0.36 + 0.72 + 4 * 0.732,
    }
    for rec in atlas.shapes:
        assert layer_area(atlas, rec) == pytest.approx(areas[rec.name], rel=1e-5)
    # No area emitter outside the light; no delta emitters: emission = Le.
    assert np.array_equal(atlas.to_numpy(atlas.emission), le)


def test_textured_reflectance_and_emission_are_patch_averages():
    c0, c1 = np.array([0.1, 0.2, 0.3]), np.array([0.8, 0.7, 0.6])
    e0, e1 = np.array([0.2, 0.4, 0.6]), np.array([0.9, 0.5, 0.1])
    checker = {
        "type": "checkerboard",
        "color0": {"type": "rgb", "value": c0.tolist()},
        "color1": {"type": "rgb", "value": c1.tolist()},
        "to_uv": T().scale([3, 3, 1]),
    }
    scene = load(
        floor={"type": "rectangle", "to_world": T().scale(2.0), "bsdf": {"type": "diffuse", "reflectance": checker}},
        ball={
            "type": "sphere",
            "center": [0, 0, 3],
            "radius": 0.5,
            "bsdf": {"type": "diffuse", "reflectance": checker},
            "emitter": {
                "type": "area",
                "radiance": {
                    "type": "checkerboard",
                    "color0": {"type": "rgb", "value": e0.tolist()},
                    "color1": {"type": "rgb", "value": e1.tolist()},
                },
            },
        },
    )
    atlas = build_atlas(scene, patches=5000, first_shot=False)
    rho = atlas.to_numpy(atlas.rho)
    le = atlas.to_numpy(atlas.emission)
    for name in ("floor", "ball"):
        rec = record(atlas, name)
        patch = np.arange(rec.first, rec.first + rec.count)
        # Mitsuba's own hit and texture lookup at the patch centres.
        s = 1 / 3 if name == "floor" else 0.5
        p, n, _, _ = atlas.locate(mi.UInt32(patch), mi.Float(s), mi.Float(s))
        ray = mi.Ray3f(p + n * 1e-2, -n)
        si = scene.ray_intersect(ray)
        shape = scene.shapes()[rec.index]
        checks = [(rho, c0, c1, np.asarray(shape.bsdf().eval_diffuse_reflectance(si)).T)]
        if name == "ball":
            checks.append((le, e0, e1, np.asarray(shape.emitter().eval(si)).T))
        # Each patch holds its average: a mix w of the two colours, the same
        # w in every channel; a patch inside one check holds its colour
        # exactly (the centre's value), and most patches lie inside one.
        for values, lo, hi, centre in checks:
            w = (values[patch] - lo) / (hi - lo)
            assert np.all(np.ptp(w, axis=1) < 1e-5) and w.min() > -1e-6 and w.max() < 1 + 1e-6, name
            inside = (w[:, 0] < 1e-6) | (w[:, 0] > 1 - 1e-6)
            assert np.all(np.abs(values[patch][inside] - centre[inside]) < 1e-6), name
            assert inside.mean() > 0.75, name
    # The checkerboard (3 x 3 repeats of 2 x 2 checks) covers half the
    # floor's area with each colour: the patch averages keep that, up to
    # their sampling.
    rec = record(atlas, "floor")
    sl = slice(rec.first, rec.first + rec.count)
    w = (rho[sl, 0] - c0[0]) / (c1[0] - c0[0])
    assert (atlas.area64[sl] * w).sum() / rec.area == pytest.approx(0.5, abs=0.005)


def test_vertex_colour_reflectance_is_exact_on_average(tmp_path):
    # A linear function (vertex colours) has the exact triangle average at
    # the centroid, so the area mean of the patches' rho is the mean over
    # triangles of their vertices' mean colour.
    colours = np.array([[0.9, 0, 0], [0, 0.9, 0], [0, 0, 0.9], [0.5, 0.5, 0.5]])
    xyz = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 1, 0]])
    (tmp_path / "vc.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
        "property float y\nproperty float z\nproperty float r\n"
        "property float g\nproperty float b\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
        + "".join(" ".join(map(str, [*v, *c])) + "\n" for v, c in zip(xyz, colours))
        + "3 0 1 2\n3 0 2 3\n"
    )
    scene = load(
        m={
            "type": "ply",
            "filename": str(tmp_path / "vc.ply"),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}},
        }
    )
    atlas = build_atlas(scene, patches=300)
    rho = atlas.to_numpy(atlas.rho).astype(np.float64)
    assert len(np.unique(rho[:, 0])) > 20  # varies per patch
    area = np.array([1.0, 0.5])  # the two faces' areas
    mean = (area[0] * colours[[0, 1, 2]].mean(0) + area[1] * colours[[0, 2, 3]].mean(0)) / area.sum()
    got = (rho * atlas.area64[:, None]).sum(0) / atlas.area64.sum()
    assert np.allclose(got, mean, atol=1e-6)


def test_twosided_layers_get_each_sides_bsdf_and_one_sided_emitters():
    scene = load(
        r={
            "type": "rectangle",
            "bsdf": {
                "type": "twosided",
                "a": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.1, 0.2, 0.3]}},
                "b": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.6, 0.5]}},
            },
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [2, 3, 4]}},
        },
        black={
            "type": "rectangle",
            "to_world": T().translate([0, 0, 3]),
            "bsdf": {
                "type": "twosided",
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}},
            },
        },
    )
    atlas = build_atlas(scene, patches=200, first_shot=False)
    rec = record(atlas, "r")
    rho, le = atlas.to_numpy(atlas.rho), atlas.to_numpy(atlas.emission)
    front = slice(rec.first, rec.first + rec.count)
    back = slice(rec.first + rec.count, rec.first + 2 * rec.count)
    assert np.allclose(rho[front], [0.1, 0.2, 0.3])
    assert np.allclose(rho[back], [0.7, 0.6, 0.5])
    assert np.allclose(le[front], [2, 3, 4])
    assert np.all(le[back] == 0)  # area lights are one-sided
    # A black, non-emitting shape gets nothing, but blocks lines.
    assert [r.name for r in atlas.shapes] == ["r"]
    ray = mi.Ray3f(mi.Point3f(0.1, 0.1, 5), mi.Vector3f(0, 0, -1))
    pi = scene.ray_intersect_preliminary(ray)
    assert np.asarray(pi.is_valid()).all()
    assert not np.asarray(atlas.lookup(pi, ray, True)[1]).any()


# ------------------------------------------------------------ Bad input


def test_a_refused_bsdf_of_a_merged_mesh_is_named_by_its_bsdf():
    # Unnamed shapes with a shared BSDF are merged (checked, then tested). (Non-diffuse BSDFs are not
    # refused: tests/test_delta.py, tests/test_glossy.py; a reflectance above 1 is.)
    scene = mi.load_dict(
        {
            "type": "scene",
            "lamp": LAMP,
            "metal": {"type": "diffuse", "id": "metal", "reflectance": {"type": "spectrum", "value": 1.5}},
            "a": {"type": "rectangle", "id": "", "bsdf": {"type": "ref", "id": "metal"}},
            "b": {
                "type": "cube",
                "id": "",
                "to_world": T().translate([3, 0, 0]),
                "bsdf": {"type": "ref", "id": "metal"},
            },
        }
    )
    assert len(scene.shapes()) == 1 and scene.shapes()[0].id() == ""
    with pytest.raises(AtlasError, match=r"BSDF 'metal'.*reflectance above 1"):
        build_atlas(scene, patches=100)


def test_diffuse_approximation_accepts_with_a_warning():
    scene = load(
        p={
            "type": "rectangle",
            "bsdf": {"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": [0.3, 0.4, 0.5]}},
        }
    )
    with pytest.warns(UserWarning, match="'p'.*SmoothPlastic"):
        atlas = build_atlas(scene, patches=100, diffuse_approximation=True)
    bsdf = scene.shapes()[0].bsdf()
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = mi.Vector3f(0, 0, 1)
    expect = np.asarray(bsdf.eval_diffuse_reflectance(si)).ravel()
    assert np.allclose(atlas.to_numpy(atlas.rho), expect, atol=1e-6)
    assert 0 < expect.max() < 1


def set_param(scene, key, value):
    params = mi.traverse(scene)
    params[key] = type(params[key])(value)
    params.update()


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("r.bsdf.reflectance.value", float("nan"), "reflectance is NaN"),
        ("r.bsdf.reflectance.value", float("inf"), "reflectance is NaN or Inf"),
        ("r.bsdf.reflectance.value", -0.25, "negative reflectance"),
        ("r.bsdf.reflectance.value", 1.25, "reflectance above 1"),
        ("r.emitter.radiance.value", float("nan"), "radiance is NaN"),
        ("r.emitter.radiance.value", -1.0, "negative radiance"),
        ("r.emitter.radiance.value", float("inf"), "radiance is NaN or Inf"),
    ],
)
def test_bad_reflectance_or_radiance_names_the_shape(key, value, message):
    scene = load(r={"type": "rectangle", "emitter": {"type": "area"}})
    set_param(scene, key, value)
    with pytest.raises(AtlasError, match=rf"shape 'r': {message}"):
        build_atlas(scene, patches=100)


def test_scene_without_emitters_warns_and_builds():
    scene = mi.load_dict({"type": "scene", "r": {"type": "rectangle"}})
    with pytest.warns(UserWarning, match="no emitter"):
        atlas = build_atlas(scene, patches=100)
    assert atlas.count > 0
    assert np.all(atlas.to_numpy(atlas.emission) == 0)


def test_zero_area_triangles_are_skipped_and_counted(tmp_path):
    # Two good triangles, two degenerate ones (collinear and repeated vertex).
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 0 0\nf 1 2 3\nf 2 4 3\nf 1 2 5\nf 1 1 3\n")
    scene = load(m={"type": "obj", "filename": str(tmp_path / "m.obj")})
    atlas = build_atlas(scene, patches=50)
    assert atlas.skipped_zero_area == 2
    assert atlas.area64.sum() == pytest.approx(1.0, rel=1e-7)


@pytest.mark.parametrize("value", [0, -5, 2.5, "many"])
def test_patches_below_one_or_not_an_integer_is_refused(value):
    scene = load(r={"type": "rectangle"})
    with pytest.raises(AtlasError, match="patches"):
        build_atlas(scene, patches=value)


def test_elliptic_cylinder_is_refused():
    scene = load(s={"type": "cylinder", "to_world": T().scale([1.0, 2.0, 1.0])})
    with pytest.raises(AtlasError, match="'s'.*circular"):
        build_atlas(scene, patches=100)


def test_the_atlas_does_not_depend_on_the_order_the_shapes_were_loaded_in():
    # Mitsuba loads shapes in parallel: scene.shapes() of one file can come in
    # another order on the next load. The same shapes in two orders must give
    # the same patches, in the same order.
    from si_mitsuba.study.state import atlas_hash

    shapes = {
        "floor": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}},
        "wall": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().translate([0, 0, 2]),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.3}},
        },
        "ball": {"type": "sphere", "radius": 0.5, "bsdf": {"type": "diffuse"}},
        "lamp": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).scale(0.2),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 4.0}},
        },
    }
    hashes = set()
    for order in (
        ["floor", "wall", "ball", "lamp"],
        ["lamp", "ball", "wall", "floor"],
        ["ball", "floor", "lamp", "wall"],
    ):
        scene = mi.load_dict({"type": "scene", **{k: shapes[k] for k in order}})
        atlas = build_atlas(scene, patches=400)
        hashes.add(atlas_hash(atlas))
        assert [r.name for r in atlas.shapes] == ["ball", "floor", "lamp", "wall"]
    assert len(hashes) == 1
