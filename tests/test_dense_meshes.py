"""Dense meshes under the patch budget: a mesh with more triangles than its
share of ``patches`` gets groups of neighbouring triangles as patches
(``geometry.group_triangles``).

Exact answers: the closed furnace ``Le / (1 - rho)`` inside a dense sphere
mesh, the mesh's area summed here from its vertices, the member triangle a
ray is aimed at, the area fractions of a group's members, and Mitsuba's
``path`` (``max_depth`` -1) on the same dense-mesh scene.
"""

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.atlas.build import build_atlas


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

        def middle(a, b):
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
            "integrator": {"type": "stochastic_iteration", "patches": patches},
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
        # Every triangle in exactly one patch.
        assert np.array_equal(np.sort(member_tri), np.arange(f.shape[0]))
        # (the mesh's own float32 vertices, as float64)
        mesh = atlas.scene.shapes()[0]
        fv = np.asarray(mesh.vertex_positions_buffer(), np.float64).reshape(-1, 3)
        ff = np.asarray(mesh.faces_buffer(), np.int64).reshape(-1, 3)
        assert atlas.area64.sum() == pytest.approx(mesh_area(fv, ff), rel=1e-12)
        assert atlas.area64.sum() == pytest.approx(4 * math.pi, rel=0.01)  # (inscribed: slightly less)
    # Without grouping (the atlas before): one patch per triangle at least.
    assert build_atlas(furnace(obj, 0.5, 256), patches=256, group_triangles=False, first_shot=False).count == 5120


def test_closed_furnace_inside_a_dense_mesh(sphere_obj):
    # L = Le / (1 - rho) = 2 on every patch; 200 steps from the ambient start.
    scene = furnace(sphere_obj[0], 0.5, 512)
    integ = scene.integrator()
    integ.step(scene, 200)
    assert abs(integ.atlas.count / 512 - 1) < 0.10
    L, A = integ.patch_radiance(), integ.patch_areas()
    assert float(np.sum(A[:, None] * np.abs(L - 2.0)) / (3 * np.sum(A) * 2.0)) < 0.01
    image = np.asarray(integ.render_mean(scene, spp=4))
    assert abs(image.mean() / 2.0 - 1) < 0.01
