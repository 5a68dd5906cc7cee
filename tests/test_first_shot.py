"""First-shot emission of point, spot and directional emitters.

Exact answers: a point light's irradiance integrated over a planar patch is
I times the solid angle the patch subtends (Van Oosterom and Strackee's
closed form for a triangle), so every patch's mean irradiance is exact; a
directional light's is E cos(theta). And Mitsuba's own `path` with
max_depth = 2 (direct light only) on the same scene, against the image of
the patch values seen through the same camera.
"""

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401
from si_mitsuba.transport.atlas.build import build_atlas

T = mi.ScalarTransform4f
INTENSITY = [5.0, 4.0, 3.0]
LIGHT = [0.3, -0.2, 1.0]
RHO_FLOOR = [0.7, 0.5, 0.3]
RHO_WALL = [0.4, 0.6, 0.8]


def diffuse(rgb):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": rgb}}


def room(light, blocker=False, sensor=False):
    scene = {
        "type": "scene",
        "light": light,
        # 4 x 4 floor in z = 0 facing +z; 4 x 2 wall in x = 2 facing -x.
        "floor": {"type": "rectangle", "to_world": T().scale([2, 2, 1]), "bsdf": diffuse(RHO_FLOOR)},
        "wall": {
            "type": "rectangle",
            "to_world": T().translate([2, 0, 1]).rotate([0, 1, 0], -90).scale([1, 2, 1]),
            "bsdf": diffuse(RHO_WALL),
        },
    }
    if blocker:
        # A black box between light and floor: casts a shadow, has no patches.
        scene["box"] = {
            "type": "cube",
            "bsdf": diffuse([0, 0, 0]),
            "to_world": T().translate([0.6, -0.2, 0.5]).scale([0.15, 0.15, 0.05]),
        }
    if sensor:
        scene["sensor"] = {
            "type": "perspective",
            "fov": 60,
            "to_world": T().look_at(origin=[-2.5, -2.5, 3.0], target=[0.6, 0.2, 0.3], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": 96, "height": 72, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 16},
        }
    return mi.load_dict(scene, optimize=False)


def point_light():
    return {"type": "point", "position": LIGHT, "intensity": {"type": "rgb", "value": INTENSITY}}


def solid_angle(a, b, c):
    """Solid angle of triangles (rows) seen from the origin (Van Oosterom
    and Strackee 1983)."""
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    num = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    den = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", a, c) * lb
        + np.einsum("ij,ij->i", b, c) * la
    )
    return 2 * np.arctan2(num, den)


def sub_triangles(v0, v1, v2, n):
    """Corners of the n^2 sub-triangles in the atlas's documented order:
    row j, then up (i, j) and down (i, j) interleaved."""
    corners = []
    for j in range(n):
        for i in range(n - j):
            corners.append([(i, j), (i + 1, j), (i, j + 1)])
            if i + j <= n - 2:
                corners.append([(i + 1, j), (i + 1, j + 1), (i, j + 1)])
    b = np.asarray(corners, dtype=np.float64) / n  # (n^2, 3, 2)
    return v0 + b[..., :1] * (v1 - v0) + b[..., 1:] * (v2 - v0)


def exact_point_irradiance(scene, atlas, name, light=LIGHT, side=1):
    """Mean irradiance of every patch of a rectangle from a point light at
    `light`, on the front (side = 1) or back (-1) of the rectangle."""
    rec = next(r for r in atlas.shapes if r.name == name)
    shape = scene.shapes()[rec.index]
    v = np.asarray(shape.vertex_positions_buffer(), np.float64).reshape(-1, 3)
    f = np.asarray(shape.faces_buffer()).reshape(-1, 3)
    n = rec.resolution[0]
    assert rec.resolution == (n, n)
    tris = np.concatenate([sub_triangles(*v[face], n) for face in f])
    rel = tris - np.asarray(light)
    normal = side * np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = 0.5 * np.linalg.norm(normal, axis=1)
    facing = np.einsum("ij,ij->i", normal, -rel[:, 0]) > 0
    omega = solid_angle(rel[:, 0], rel[:, 1], rel[:, 2]) * facing
    e = omega[:, None] / area[:, None] * np.asarray(INTENSITY)
    return rec, e, area


def test_point_light_patch_irradiance_is_the_exact_solid_angle_integral():
    scene = room(point_light())
    worst = {}
    for m in (1, 4):
        atlas = build_atlas(scene, patches=4096, first_shot_points=m)
        e_atlas = atlas.first_shot_irradiance
        rho = atlas.to_numpy(atlas.rho)
        emission = atlas.to_numpy(atlas.emission)
        for name in ("floor", "wall"):
            rec, e_exact, area = exact_point_irradiance(scene, atlas, name)
            sl = slice(rec.first, rec.first + rec.count)
            assert np.allclose(atlas.area64[sl], area, rtol=1e-6)
            rel = np.abs(e_atlas[sl] - e_exact) / e_exact
            worst[name, m] = rel.max()
            # Total flux onto the shape: I * (solid angle of the rectangle).
            flux = (e_atlas[sl] * area[:, None]).sum(0)
            exact = (e_exact * area[:, None]).sum(0)
            assert np.allclose(flux, exact, rtol=2e-3 if m == 1 else 2e-4)
            # Emission of a reflecting patch is rho / pi * E.
            assert np.allclose(emission[sl], rho[sl] / math.pi * e_atlas[sl], rtol=1e-5, atol=1e-7)
        assert np.all(e_atlas > 0)  # the wall faces the light
    # Midpoint rule on m^2 equal-area strata: error O(1 / m^2). Measured
    # (floor 37^2 x 2 patches of side ~0.1, light 1 above): max relative
    # error 1.9e-3 (m = 1), 1.2e-4 (m = 4, the default).
    assert worst["floor", 4] < 3e-4 and worst["wall", 4] < 3e-4
    for name in ("floor", "wall"):
        assert 10 < worst[name, 1] / worst[name, 4] < 22, name


def test_back_layer_of_a_twosided_floor_gets_the_light_from_below():
    # The light below a twosided floor: the back layer gets the exact
    # solid-angle integral, the front nothing.
    below = point_light()
    below["position"] = [LIGHT[0], LIGHT[1], -LIGHT[2]]
    scene = mi.load_dict(
        {
            "type": "scene",
            "light": below,
            "floor": {
                "type": "rectangle",
                "to_world": T().scale([2, 2, 1]),
                "bsdf": {"type": "twosided", "bsdf": diffuse(RHO_FLOOR)},
            },
        }
    )
    atlas = build_atlas(scene, patches=2048)
    rec = atlas.shapes[0]
    assert rec.layers == ("front", "back")
    e = atlas.first_shot_irradiance
    front = e[rec.first : rec.first + rec.count]
    back = e[rec.first + rec.count : rec.first + 2 * rec.count]
    assert np.all(front == 0)
    _, e_exact, _ = exact_point_irradiance(scene, atlas, "floor", below["position"], side=-1)
    # Measured 3.1e-4: the midpoint error 1.2e-4 at 37^2 scaled by h^2.
    assert np.max(np.abs(back - e_exact) / e_exact) < 6e-4


def test_directional_light_gives_e_cos_theta_and_nothing_behind():
    direction = np.array([1.0, 0.5, -2.0])
    light = {
        "type": "directional",
        "direction": direction.tolist(),
        "irradiance": {"type": "rgb", "value": [2.0, 3.0, 4.0]},
    }
    atlas = build_atlas(room(light), patches=1024)
    e = atlas.first_shot_irradiance
    w = -direction / np.linalg.norm(direction)  # towards the light
    for name, normal in (("floor", [0, 0, 1]), ("wall", [-1, 0, 0])):
        rec = next(r for r in atlas.shapes if r.name == name)
        sl = slice(rec.first, rec.first + rec.count)
        cos = max(0.0, float(np.dot(w, normal)))
        assert np.allclose(e[sl], np.array([2.0, 3.0, 4.0]) * cos, rtol=1e-5, atol=1e-6), name
    # The light shines along +x, so the wall (facing -x) is lit, the floor too.
    assert e.min() > 0


def atlas_image(scene, atlas, spp_side=4):
    """The patch emission seen through the scene's camera, box-filtered."""
    sensor = scene.sensors()[0]
    w, h = sensor.film().size()
    s = spp_side
    iy, ix, sy, sx = np.meshgrid(np.arange(h), np.arange(w), np.arange(s), np.arange(s), indexing="ij")
    pos = np.stack([(ix + (sx + 0.5) / s) / w, (iy + (sy + 0.5) / s) / h], -1)
    pos = pos.reshape(-1, 2)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(pos[:, 0], pos[:, 1]), mi.Point2f(0.5))
    pi = scene.ray_intersect_preliminary(ray, coherent=True)
    patch, valid = atlas.lookup(pi, ray, True)
    value = dr.gather(mi.Color3f, atlas.emission, patch, valid)
    value = dr.select(valid, value, 0.0)
    return np.asarray(value).T.reshape(h, w, s * s, 3).mean(axis=2)


@pytest.mark.parametrize("light", ["point", "spot"])
def test_patch_image_matches_mitsubas_direct_light(light):
    if light == "point":
        emitter = point_light()
    else:
        emitter = {
            "type": "spot",
            "cutoff_angle": 50,
            "beam_width": 30,
            "intensity": {"type": "rgb", "value": INTENSITY},
            "to_world": T().look_at(origin=LIGHT, target=[0.8, 0, 0], up=[0, 0, 1]),
        }
    scene = room(emitter, blocker=True, sensor=True)
    atlas = build_atlas(scene, patches=16384)
    assert {r.name for r in atlas.shapes} == {"floor", "wall"}  # box: black
    ours = atlas_image(scene, atlas)
    path = mi.load_dict({"type": "path", "max_depth": 2})
    ref = np.asarray(mi.render(scene, integrator=path, spp=64, seed=1), np.float64)
    error = np.abs(ours - ref).sum() / np.abs(ref).sum()
    # The rest is the piecewise-constant patches (worst at the shadow's and
    # the spot cone's edges) and the reference's own noise. Measured at
    # 16384 patches: 0.56 % (point; two path seeds differ by 0.54 %) and
    # 1.8 % (spot; path seeds differ by 1.9 %).
    assert error < (0.015 if light == "point" else 0.035), error
    # Dark where Mitsuba is dark (shadow, black box, outside the cone).
    dark = ref.sum(-1) == 0
    assert dark.mean() > 0.1
    assert np.mean(ours[dark].sum(-1) == 0) > 0.97


def convex_hull_area(points):
    """Area of the convex hull of 2D points (monotone chain + shoelace)."""
    pts = sorted(map(tuple, points))

    def turn(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and turn(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    hull = np.array(half(pts) + half(pts[::-1]))
    x, y = hull[:, 0], hull[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_point_light_shadow_has_the_area_of_the_boxs_projection():
    scene = room(point_light(), blocker=True)
    atlas = build_atlas(scene, patches=16384)
    rec, e_free, area = exact_point_irradiance(scene, atlas, "floor")
    sl = slice(rec.first, rec.first + rec.count)
    shadowed = 1 - atlas.first_shot_irradiance[sl, 0] / e_free[:, 0]
    assert shadowed.min() > -1e-3 and shadowed.max() < 1 + 1e-6
    # The box's 8 corners projected from the light onto z = 0.
    corners = np.array([[x, y, z] for x in (0.45, 0.75) for y in (-0.35, -0.05) for z in (0.45, 0.55)])
    light = np.asarray(LIGHT)
    t = light[2] / (light[2] - corners[:, 2])
    shadow = light[:2] + (corners[:, :2] - light[:2]) * t[:, None]
    exact = convex_hull_area(shadow)
    # Measured: 0.66 % off (edges resolved to 1/16 of a patch: m = 4).
    assert (shadowed * area).sum() == pytest.approx(exact, rel=0.02)
