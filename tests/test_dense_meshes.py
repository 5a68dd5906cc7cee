"""Dense meshes under the patch budget: a mesh with more triangles than its
share of ``patches`` gets groups of neighbouring triangles as patches
(``geometry.group_triangles``).

Exact answers: the closed furnace ``Le / (1 - rho)`` inside a dense sphere
mesh, the mesh's area summed here from its vertices, the member triangle a
ray is aimed at, the area fractions of a group's members, and Mitsuba's
``path`` (``max_depth`` -1) on the same dense-mesh scene.
"""

import math

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.display.smooth import CORNERS, VertexShading


def icosphere(level: int):
    """Vertices and faces (outward winding) of the unit icosphere
    subdivided ``level`` times: 20 * 4^level triangles of unequal area."""
    t = (1 + math.sqrt(5)) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t)]
    v += [(0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2)]
    f += [(10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5)]
    f += [(2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    for _ in range(level):
        cache, faces = {}, []

        def middle(a, b, cache=cache):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        for a, b, c in f:
            ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
            faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = faces
    return np.array(verts), np.array(f, np.int64)


def write_obj(path, v, f):
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def mesh_area(v, f):
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def furnace(obj, rho, patches):
    # The inside of the sphere mesh (normals flipped inward, one sided): Le = 1, albedo rho.
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "stochastic_iteration", "patches": patches, "line_budget": 32768},
            "ball": {
                "type": "obj",
                "filename": obj,
                "flip_normals": True,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
            "sensor": {
                "type": "perspective",
                "fov": 90,
                "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
            },
        }
    )


@pytest.fixture(scope="module")
def sphere_obj(tmp_path_factory):
    v, f = icosphere(4)  # 5120 triangles
    return write_obj(tmp_path_factory.mktemp("dense") / "ball.obj", v, f), v, f


def test_patch_count_is_the_budget_and_areas_sum_to_the_mesh(sphere_obj):
    obj, v, f = sphere_obj
    for patches in (256, 1000):
        atlas = build_atlas(furnace(obj, 0.5, patches), patches=patches, first_shot=False)
        assert abs(atlas.count / patches - 1) < 0.10
        members, member_tri = atlas.patch_triangles()
        assert members[:, 1].max() > 1  # groups of several triangles
        # Every triangle in exactly one patch (a group's member, or a patch of its own).
        own = atlas.patch_element()[members[:, 1] == 0]
        assert np.array_equal(np.sort(np.concatenate([member_tri, own])), np.arange(f.shape[0]))
        # (the mesh's own float32 vertices, as float64)
        mesh = atlas.scene.shapes()[0]
        fv = np.asarray(mesh.vertex_positions_buffer(), np.float64).reshape(-1, 3)
        ff = np.asarray(mesh.faces_buffer(), np.int64).reshape(-1, 3)
        assert atlas.area64.sum() == pytest.approx(mesh_area(fv, ff), rel=1e-12)
        assert atlas.area64.sum() == pytest.approx(4 * math.pi, rel=0.01)  # (inscribed: slightly less)
    # Without grouping (the atlas before): one patch per triangle at least.
    with pytest.warns(UserWarning, match="more triangles than the budget"):
        before = build_atlas(furnace(obj, 0.5, 256), patches=256, group_triangles=False, first_shot=False)
    assert before.count == 5120


def test_closed_furnace_inside_a_dense_mesh(sphere_obj):
    # L = Le / (1 - rho) = 2 on every patch; 100 steps from the ambient start.
    # Measured over 5 transport seeds: patch error 0.0036-0.0043, image mean
    # off by 0.0002-0.0008.
    scene = furnace(sphere_obj[0], 0.5, 512)
    integ = scene.integrator()
    integ.step(scene, 100)
    assert abs(integ.atlas.count / 512 - 1) < 0.10
    L, A = integ.patch_radiance(), integ.patch_areas()
    assert float(np.sum(A[:, None] * np.abs(L - 2.0)) / (3 * np.sum(A) * 2.0)) < 0.006
    image = np.asarray(integ.render_mean(scene, spp=4))
    assert abs(image.mean() / 2.0 - 1) < 0.003


def outside_scene(obj, patches=1024):
    """The dense sphere mesh seen from outside, lit by a rectangle light
    above, on a floor."""
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "stochastic_iteration", "patches": patches},
            "ball": {
                "type": "obj",
                "filename": obj,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.3]}},
            },
            "floor": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, -1.5]).scale(4),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.6}},
            },
            "light": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 3]).rotate([1, 0, 0], 180),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 10.0}},
            },
            "sensor": {
                "type": "perspective",
                "fov": 50,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, -5, 2], target=[0, 0, -0.3], up=[0, 0, 1]),
                "sampler": {"type": "independent", "sample_count": 4},
                "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}},
            },
        }
    )


def test_a_triangle_hit_finds_its_group(sphere_obj):
    obj, v, f = sphere_obj
    scene = outside_scene(obj)
    atlas = build_atlas(scene, patches=1024, first_shot=False)
    ball = next(r for r in atlas.shapes if r.name == "ball")
    members, member_tri = atlas.patch_triangles()
    mesh = scene.shapes()[ball.index]
    fv = np.asarray(mesh.vertex_positions_buffer(), np.float64).reshape(-1, 3)
    ff = np.asarray(mesh.faces_buffer(), np.int64).reshape(-1, 3)
    # A ray at the centroid of every triangle, along its inward normal.
    centre = fv[ff].mean(axis=1)
    normal = np.cross(fv[ff[:, 1]] - fv[ff[:, 0]], fv[ff[:, 2]] - fv[ff[:, 0]])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    o = centre + 0.05 * normal
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*(-normal).T.astype(np.float32)))
    pi = scene.ray_intersect_preliminary(ray)
    patch, valid = atlas.lookup(pi, ray, pi.is_valid())
    hit = np.asarray(pi.prim_index)
    assert np.array_equal(np.asarray(pi.shape_index), np.full(ff.shape[0], ball.index))
    assert np.array_equal(hit, np.arange(ff.shape[0]))  # each ray meets the triangle it aims at
    assert np.asarray(valid).all()
    patch = np.asarray(patch).astype(np.int64)
    assert ((patch >= ball.first) & (patch < ball.first + ball.count)).all()
    # The patch found holds the triangle (the atlas numbers triangles over its
    # meshes, the ball's from its first group's smallest member).
    element = atlas.patch_element()
    groups = [
        member_tri[members[q, 0] : members[q, 0] + members[q, 1]] if members[q, 1] else element[q : q + 1]
        for q in range(ball.first, ball.first + ball.count)
    ]
    offset = min(int(m.min()) for m in groups)
    assert sorted(np.concatenate(groups) - offset) == list(range(ff.shape[0]))
    for k in range(ff.shape[0]):
        assert hit[k] + offset in groups[patch[k] - ball.first]


def test_sampling_a_group_picks_its_triangles_by_area(sphere_obj):
    obj, _, _ = sphere_obj
    scene = outside_scene(obj)
    atlas = build_atlas(scene, patches=1024, first_shot=False)
    members, member_tri = atlas.patch_triangles()
    n, p0, e1, e2 = atlas.triangles()
    patch = int(np.flatnonzero(members[:, 1] >= 4)[0])
    tris = member_tri[members[patch, 0] : members[patch, 0] + members[patch, 1]]
    area = 0.5 * np.linalg.norm(np.cross(e1[tris], e2[tris]), axis=1)
    count = 40000
    rng = mi.PCG32(size=count, initstate=7)
    p, _ = atlas.sample(mi.UInt32(np.full(count, patch)), mi.Point2f(rng.next_float32(), rng.next_float32()))
    p = np.asarray(p, np.float64).T
    # Which member each point lies in: barycentric coordinates in every member's plane.
    inside = np.zeros((count, tris.size), bool)
    for k, t in enumerate(tris):
        m = np.stack([e1[t], e2[t], np.cross(e1[t], e2[t])], axis=1)
        b = np.linalg.solve(m, (p - p0[t]).T).T
        inside[:, k] = (b[:, 0] >= -1e-4) & (b[:, 1] >= -1e-4) & (b[:, 0] + b[:, 1] <= 1 + 1e-4) & (abs(b[:, 2]) < 1e-4)
    assert inside.any(axis=1).all()  # every point on a member
    counts = inside.argmax(axis=1)
    observed = np.bincount(counts, minlength=tris.size)
    expected = count * area / area.sum()
    sigma = np.sqrt(expected * (1 - area / area.sum()))
    assert np.all(np.abs(observed - expected) < 5 * sigma)


def test_a_group_locates_its_corners(sphere_obj):
    # The corners of the unit triangle (s, t) that a texture's strata reach: Mitsuba's inverse warp
    # divides by 1 - s, so s = 1 gave 0 / 0 and a NaN point (Mitsuba's bsdf_spheres scenes with a
    # wood.jpg sphere were refused for a NaN reflectance); every corner lands on the group's members.
    obj, _, _ = sphere_obj
    atlas = build_atlas(outside_scene(obj), patches=1024, first_shot=False)
    members, _ = atlas.patch_triangles()
    groups = np.flatnonzero(members[:, 1] >= 2)
    s = np.tile(np.array([0.0, 1.0, 0.0, 0.5, 1.0], np.float32), groups.size)
    t = np.tile(np.array([0.0, 0.0, 1.0, 0.5, 0.0], np.float32), groups.size)
    patch = mi.UInt32(np.repeat(groups, 5))
    point = atlas.locate(patch, mi.Float(s), mi.Float(t))
    p = np.asarray(point.p, np.float64)
    assert groups.size > 10 and np.isfinite(p).all()
    assert np.allclose(np.linalg.norm(p, axis=0), 1.0, atol=0.02)  # on the unit icosphere


def test_image_of_a_dense_mesh_matches_path(sphere_obj):
    # The open scene against Mitsuba's path (max_depth -1, 512 spp), on 6 x 6
    # blocks of 4 x 4 pixels. Measured over 5 transport seeds (40 steps, 64
    # spp): channel means off by -1.1 % to +0.7 % (spread 0.6 %), the
    # blocks' relative L1 0.017-0.021.
    scene = outside_scene(sphere_obj[0])
    reference = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=512))
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 1024,
            "line_budget": 65536,
            "sampler": {"type": "independent", "seed": 0},
        }
    )
    integ.step(scene, 40)
    image = np.asarray(integ.render_mean(scene, spp=64))
    assert abs(integ.atlas.count / 1024 - 1) < 0.10
    assert image.mean(axis=(0, 1)) == pytest.approx(reference.mean(axis=(0, 1)), rel=0.03)

    def blocks(im):
        return im.reshape(6, 4, 6, 4, 3).mean(axis=(1, 3))

    assert np.abs(blocks(image) - blocks(reference)).sum() / blocks(reference).sum() < 0.03


def test_smooth_display_shows_a_group_flat(sphere_obj):
    # A group has no lattice corners: its corner values are its own value
    # (a sub-triangle's average its neighbours').
    atlas = build_atlas(outside_scene(sphere_obj[0]), patches=1024, first_shot=False)
    values = np.arange(atlas.count, dtype=np.float32) + 1
    corners = VertexShading(atlas).corner_values(mi.Color3f(values, values, values))
    corners = np.asarray(corners)[0].reshape(-1, CORNERS)
    grouped = atlas.patch_triangles()[0][:, 1] > 0
    assert grouped.sum() > 100
    assert np.array_equal(corners[grouped, :3], np.repeat(values[grouped, None], 3, axis=1))


def test_a_group_averages_its_triangles_texture_by_area(tmp_path):
    # A flat 40 x 40 grid of 3200 triangles (u = x), a 2 x 1 bitmap (0.2 left
    # of u = 0.5, 0.8 right, nearest): every triangle is on one side, so a
    # group on one side has exactly that side's value, and the area-weighted
    # mean over all groups is 0.5 (half the area on each side) up to the
    # stratified samples of the groups that straddle u = 0.5.
    n = 40
    x, y = np.meshgrid(np.arange(n + 1) / n, np.arange(n + 1) / n)
    rows = [f"v {a:.6f} {b:.6f} 0" for a, b in zip(x.ravel(), y.ravel())]
    rows += [f"vt {a:.6f} {b:.6f}" for a, b in zip(x.ravel(), y.ravel())]
    for j in range(n):
        for i in range(n):
            p = 1 + i + (n + 1) * j
            q, r, s = p + 1, p + n + 2, p + n + 1
            rows += [f"f {p}/{p} {q}/{q} {r}/{r}", f"f {p}/{p} {r}/{r} {s}/{s}"]
    (tmp_path / "grid.obj").write_text("\n".join(rows) + "\n")
    texture = {"type": "bitmap", "bitmap": mi.Bitmap(np.array([[[0.2], [0.8]]], np.float32)), "filter_type": "nearest"}
    scene = mi.load_dict(
        {
            "type": "scene",
            "grid": {
                "type": "obj",
                "filename": str(tmp_path / "grid.obj"),
                "bsdf": {"type": "diffuse", "reflectance": texture},
            },
            "lamp": {"type": "point", "position": [0.5, 0.5, 1.0]},
        }
    )
    atlas = build_atlas(scene, patches=100, first_shot=False)
    assert abs(atlas.count / 100 - 1) < 0.10
    members, member_tri = atlas.patch_triangles()
    _, p0, e1, e2 = atlas.triangles()
    u = (p0 + (e1 + e2) / 3)[:, 0]  # the centroids' u (= x)
    rho = atlas.to_numpy(atlas.rho)[:, 0]
    left = np.array([(u[member_tri[a : a + c]] < 0.5).all() for a, c in members])
    right = np.array([(u[member_tri[a : a + c]] > 0.5).all() for a, c in members])
    assert left.sum() > 30 and right.sum() > 30
    assert np.allclose(rho[left], 0.2, atol=1e-6) and np.allclose(rho[right], 0.8, atol=1e-6)
    straddle = ~left & ~right
    assert np.all((rho[straddle] > 0.2) & (rho[straddle] < 0.8))
    assert float(np.sum(atlas.area64 * rho) / np.sum(atlas.area64)) == pytest.approx(0.5, abs=0.01)
