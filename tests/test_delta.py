"""Delta surfaces (issue 22; docs/design.md section 5.14): lines and camera
paths go on through ideal mirrors, smooth and thin dielectrics and null
surfaces.

Exact answers: a closed room with one wall a perfect mirror equals, patch
by patch, the room doubled by reflection across that wall (no mirror); two
plates with a thin dielectric pane between them exchange the form-factor
integral weighted by the pane's angular transmittance (integrated here with
numpy, apart from the transport code); the mirror room's image against
Mitsuba's ``path``; a white plate in a well between two facing mirrors keeps
the white furnace's ``L = 1`` through chains of dozens of vertices.
Tolerances are the measured spread (over seeds of the transport sampler)
with a margin, stated at each test.
"""

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import AtlasError, ParameterError, TransportError
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.operators.build import make_operator
from si_mitsuba.transport.operators.directions import DeltaDirections, RandomDirections

T = mi.ScalarTransform4f
MIRROR = {"type": "conductor", "material": "none"}  # reflectance 1 at every angle
LAMP_RADIANCE = 10.0


def _square(center, normal, half):
    """A square of half-size ``half`` centred at ``center``, its front facing ``normal``."""
    up = [0, 0, 1] if abs(normal[2]) < 0.5 else [0, 1, 0]
    target = [c + n for c, n in zip(center, normal)]
    return T().look_at(origin=center, target=target, up=up) @ T().scale([half, half, 1])


def _diffuse(rho):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}}


# The room [-1, 1]^3 (walls facing in) with a small lamp under the ceiling; the wall x = 1 is the mirror.
WALLS = {
    "floor": ([0, 0, -1], [0, 0, 1], [0.7, 0.5, 0.3]),
    "ceiling": ([0, 0, 1], [0, 0, -1], [0.6, 0.6, 0.6]),
    "back": ([-1, 0, 0], [1, 0, 0], [0.3, 0.6, 0.4]),
    "left": ([0, -1, 0], [0, 1, 0], [0.5, 0.3, 0.6]),
    "right": ([0, 1, 0], [0, -1, 0], [0.4, 0.4, 0.7]),
}
LAMP = ([-0.3, 0.2, 0.99], [0, 0, -1])


def _lamp(center):
    return {
        "type": "rectangle",
        "to_world": _square(center, LAMP[1], 0.2),
        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": LAMP_RADIANCE}},
    }


def mirror_room(mirror: bool = True, camera: bool = False) -> mi.Scene:
    """The room with its mirror wall, or (``mirror=False``) the room doubled
    across the plane x = 1: every wall and the lamp with their images, the
    mirror removed. Shapes keep their names (no merging), so the original
    walls of both scenes are cut into the same patches."""
    d = {"type": "scene"}
    for name, (c, n, rho) in WALLS.items():
        d[name] = {"type": "rectangle", "to_world": _square(c, n, 1), "bsdf": _diffuse(rho)}
        if not mirror:
            image = ([2 - c[0], c[1], c[2]], [-n[0], n[1], n[2]])
            d[name + "_image"] = {"type": "rectangle", "to_world": _square(*image, 1), "bsdf": _diffuse(rho)}
    d["lamp"] = _lamp(LAMP[0])
    if mirror:
        d["mirror"] = {"type": "rectangle", "to_world": _square([1, 0, 0], [-1, 0, 0], 1), "bsdf": MIRROR}
    else:
        d["lamp_image"] = _lamp([2 - LAMP[0][0], *LAMP[0][1:]])
    if camera:
        d["sensor"] = {
            "type": "perspective",
            "fov": 70,
            "to_world": T().look_at(origin=[-0.8, -0.3, -0.2], target=[1, 0.2, 0.1], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent"},
        }
    return mi.load_dict(d, optimize=False)


def _solve(scene, steps, seed=0, **settings):
    integ = mi.load_dict({"type": "stochastic_iteration", "sampler": {"type": "independent", "seed": seed}, **settings})
    integ.step(scene, steps)
    return integ


def _per_shape(integ) -> dict:
    L = integ.patch_radiance()
    return {r.name: L[r.first : r.first + r.total] for r in integ.atlas.shapes}


# ------------------------------------------------------------ the atlas and the operator
def test_delta_shapes_get_no_patches_and_the_lines_follow_them():
    scene = mirror_room()
    atlas = build_atlas(scene, patches=100)
    assert [s.name for s in atlas.delta.shapes] == ["mirror"]
    assert "mirror" not in [r.name for r in atlas.shapes]
    op = make_operator("directions", scene, atlas, lines=16, directions=2)
    assert type(op) is DeltaDirections
    assert op.values_per_step == RandomDirections(scene, atlas, 16, 2).values_per_step + 1
    # A scene without delta surfaces keeps the plain operator and walk.
    plain = mirror_room(mirror=False)
    atlas = build_atlas(plain, patches=100)
    assert atlas.delta is None and type(make_operator("directions", plain, atlas, lines=16)) is RandomDirections


@pytest.mark.parametrize(
    "bsdf",
    [
        MIRROR,
        {"type": "conductor", "material": "Au"},
        {"type": "dielectric"},
        {"type": "thindielectric"},
        {"type": "null"},
        {"type": "twosided", "bsdf": {"type": "conductor"}},
        {"type": "mask", "opacity": 0.5, "bsdf": {"type": "conductor"}},
    ],
)
def test_every_delta_bsdf_is_accepted(bsdf):
    scene = mirror_room()
    scene.shapes()[[s.id() for s in scene.shapes()].index("mirror")].set_bsdf(mi.load_dict(bsdf))
    atlas = build_atlas(scene, patches=60)
    assert atlas.delta is not None and atlas.delta.shapes[0].name == "mirror"
    op = make_operator("directions", scene, atlas, lines=32, directions=2)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, 1)
    out = np.asarray(op.apply(atlas.emission, sampler))
    assert np.isfinite(out).all() and out.sum() > 0


# ------------------------------------------------------------ exact checks
def test_mirror_room_equals_the_room_doubled_by_reflection():
    # The perfect mirror at x = 1 makes the room one half of the room doubled
    # across that plane: the same walls' patches (the same geometry, the same
    # target patch area from twice the budget) carry the same radiance.
    # Measured over seeds 0-3 against a 3000-step reference of the doubled
    # room: worst patch 5-12 %, worst wall mean 1.1-1.9 %; tolerances 25 %
    # and 4 % (the doubled room here has noise of its own). Without the
    # mirror's light the walls lose a third and more.
    budget = 6 * 64 * 64
    mirrored = _per_shape(_solve(mirror_room(), 300, patches=40, line_budget=budget))
    doubled = _per_shape(_solve(mirror_room(mirror=False), 1200, patches=80, line_budget=budget))
    assert set(mirrored) == set(WALLS) | {"lamp"}
    for name in WALLS:
        a, b = mirrored[name], doubled[name]
        assert a.shape == b.shape
        assert np.abs(a.mean(0) / b.mean(0) - 1).max() < 0.04, name
        assert (np.abs(a - b) / b).max() < 0.25, name
    assert np.allclose(mirrored["lamp"], LAMP_RADIANCE)


def _thin_reflectance(cos_i, eta=1.5046 / 1.000277):
    """A thin dielectric's reflectance ``R' = 2R / (1 + R)``, ``R`` the
    unpolarized Fresnel reflectance of one interface (all inner
    reflections summed)."""
    cos_t = np.sqrt(1 - (1 - cos_i**2) / eta**2)
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    R = 0.5 * (rs**2 + rp**2)
    return 2 * R / (1 + R)


def _plate_integrals(n=1000):
    """``(F, F_T, F_R)`` of two aligned unit squares at unit distance: the
    form factor, and the same weighted by a parallel pane's transmittance
    and reflectance, by Gauss-Legendre quadrature over the offset ``u``
    between the points (weight ``(1 - |u_x|)(1 - |u_y|)``)."""
    x, wx = np.polynomial.legendre.leggauss(n)
    ux, uy = np.meshgrid(x, x)
    r2 = ux**2 + uy**2 + 1
    k = np.outer(wx, wx) * (1 - np.abs(ux)) * (1 - np.abs(uy)) / (np.pi * r2**2)  # cos^2 / (pi r^2)
    R = _thin_reflectance(1 / np.sqrt(r2))
    return k.sum(), (k * (1 - R)).sum(), (k * R).sum()


@pytest.mark.parametrize("instanced", [False, True], ids=["plain", "pane in a shape group"])
def test_thin_pane_between_two_plates_transmits_the_weighted_form_factor(instanced):
    # The receiver (rho) under the black unit-radiance source, a large thin
    # pane halfway: L = rho F_T / (1 - rho F_R) (the pane sends the
    # receiver's own light back from its image at unit distance, F_R; the
    # correction assumes a uniform receiver, its error far below the
    # tolerance). Measured over seeds 0-2: within 0.6 %; tolerance 2 %
    # (the pane's loss F - F_T is 8 %). The pane may be a shape group's,
    # placed by an instance: the lines find it through the instance's slot
    # (lines.ShapeSlots), not through the group index Mitsuba reports.
    F, F_T, F_R = _plate_integrals()
    assert F == pytest.approx(0.199825, abs=2e-6)  # Howell's catalogue, C-11
    rho = 0.5
    at = T().translate([0, 0, 0.5]) @ T().scale(2)
    pane = {"pane": {"type": "rectangle", "to_world": at, "bsdf": {"type": "thindielectric"}}}
    if instanced:
        pane = {
            "glass": {"type": "shapegroup", "sheet": {"type": "rectangle", "bsdf": {"type": "thindielectric"}}},
            "pane": {"type": "instance", "shapegroup": {"type": "ref", "id": "glass"}, "to_world": at},
        }
    scene = mi.load_dict(
        {
            "type": "scene",
            "receiver": {"type": "rectangle", "to_world": T().scale(0.5), "bsdf": _diffuse(rho)},
            "source": {
                "type": "rectangle",
                "to_world": T().translate([0, 0, 1]) @ T().rotate([1, 0, 0], 180) @ T().scale(0.5),
                "bsdf": _diffuse(0.0),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
            **pane,
        },
        optimize=False,
    )
    integ = _solve(scene, 400, directions=16, lines=64)
    L, A = integ.patch_radiance(), integ.patch_areas()
    (receiver,) = [r for r in integ.atlas.shapes if r.name == "receiver"]
    part = slice(receiver.first, receiver.first + receiver.total)
    L_receiver = float((L[part, 0] * A[part]).sum() / A[part].sum())
    assert L_receiver == pytest.approx(rho * F_T / (1 - rho * F_R), rel=0.02)


def test_white_furnace_through_every_delta_surface():
    # A white plate (rho = 1) under a unit constant sky, with a perfect
    # mirror sphere above it, a glass sphere and a thin pane beside it and a
    # null box around all: none of them absorbs, so the plate, which sees
    # the sky and itself through them, has L = 1 exactly, and so has every
    # pixel. Measured over seeds 0-2: the mean within 0.6 %, the worst patch
    # 4-6 %, the image within 0.1 %; tolerances 2 %, 12 % and 1 %.
    scene = mi.load_dict(
        {
            "type": "scene",
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
            "plate": {"type": "rectangle", "bsdf": _diffuse(1.0)},
            "mirror": {"type": "sphere", "center": [0, 0, 1.2], "radius": 0.5, "bsdf": MIRROR},
            "glass": {"type": "sphere", "center": [1.5, 0, 0.6], "radius": 0.5, "bsdf": {"type": "dielectric"}},
            "pane": {
                "type": "rectangle",
                "to_world": T().translate([-1.2, 0, 0.5]) @ T().rotate([0, 1, 0], 60),
                "bsdf": {"type": "thindielectric"},
            },
            "box": {"type": "cube", "to_world": T().scale(3), "bsdf": {"type": "null"}},
            "sensor": {
                "type": "perspective",
                "fov": 60,
                "to_world": T().look_at(origin=[0.3, -3, 2.0], target=[0, 0, 0.5], up=[0, 0, 1]),
                "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent"},
            },
        },
        optimize=False,
    )
    integ = _solve(scene, 300, patches=64, line_budget=6 * 64 * 64)
    assert sorted(s.name for s in integ.atlas.delta.shapes) == ["box", "glass", "mirror", "pane"]
    L = integ.patch_radiance()
    assert L.mean() == pytest.approx(1.0, rel=0.02)
    assert np.abs(L - 1).max() < 0.12
    img = np.asarray(integ.render_mean(scene, spp=64, seed=1))
    assert np.abs(img - 1).max() < 0.01


def light_well(mirror=MIRROR) -> mi.Scene:
    """A white plate (rho = 1, 0.3 x 2) at the bottom of a well between two facing mirrors (two-sided,
    ``mirror``, 2 high, standing on the plate's long edges) under a unit constant sky, and a camera
    looking down into it. What leaves the plate nearly level crosses the well dozens of times: of
    cosine-distributed directions from the plate, 8.3 % take more than 8 mirror vertices, 0.26 % more than
    32 (a level one, never ends but by the roulette beyond ``ROULETTE_DEPTH``)."""
    plate = {"type": "rectangle", "to_world": T().scale([0.15, 1, 1]), "bsdf": _diffuse(1.0)}
    d = {"type": "scene", "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}, "plate": plate}
    for name, x in (("west", -0.15), ("east", 0.15)):
        wall = T().translate([x, 0, 1]) @ T().rotate([0, 1, 0], 90)
        d[name] = {"type": "rectangle", "to_world": wall, "bsdf": {"type": "twosided", "bsdf": mirror}}
    d["sensor"] = {
        "type": "perspective",
        "fov": 12,
        "to_world": T().look_at(origin=[0.1, -0.6, 3.0], target=[0, 0, 0.5], up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
        "sampler": {"type": "independent"},
    }
    return mi.load_dict(d, optimize=False)


def test_a_well_of_facing_mirrors_keeps_the_white_furnace_through_long_chains():
    # Lossless mirrors and a white plate under a unit sky: L = 1 on every patch and every pixel. Measured
    # over seeds 0-4: the patches' mean -0.3 .. +0.2 %, the worst patch 4.1-8.3 %, the image's mean -0.3 ..
    # +0.4 %; tolerances 1.5 %, 15 % and 1.5 %. (With chains cut at 8 vertices, as before the roulette, the
    # cut lines and paths end black: the patches' mean -8.6 %, the image's -8.4 %.)
    scene = light_well()
    integ = _solve(scene, 300, patches=64, line_budget=6 * 64 * 64)
    L = integ.patch_radiance()
    assert L.mean() == pytest.approx(1.0, rel=0.015)
    assert np.abs(L - 1).max() < 0.15
    img = np.asarray(integ.render_mean(scene, spp=64, seed=1))
    assert img.mean() == pytest.approx(1.0, rel=0.015)


def test_mirror_room_image_matches_path():
    # The camera sees the mirror and the room in it. Measured: the image's
    # mean within 0.1 % of path's, the worst 6 x 6-pixel block 2.9 % (path
    # against path at another seed: 0.6 % and 3.4 %); tolerances 2 % and 8 %.
    scene = mirror_room(camera=True)
    spp = 4096
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=spp, seed=1))
    integ = _solve(scene, 400, patches=400, line_budget=6 * 64 * 64)
    img = np.asarray(integ.render_mean(scene, spp=spp, seed=3))

    def blocks(x):
        return x.reshape(4, 6, 4, 6, 3).mean(axis=(1, 3))

    assert img.mean() == pytest.approx(ref.mean(), rel=0.02)
    assert np.abs(blocks(img) / blocks(ref) - 1).max() < 0.08
    # The right half is the mirror: the room it shows is lit as path lights it.
    assert img[:, 12:].mean() == pytest.approx(ref[:, 12:].mean(), rel=0.02)


# ------------------------------------------------------------ what stays refused
def test_an_emitter_on_a_delta_surface_is_refused_by_name():
    scene = mi.load_dict(
        {
            "type": "scene",
            "glow": {"type": "rectangle", "bsdf": {"type": "dielectric"}, "emitter": {"type": "area"}},
        }
    )
    with pytest.raises(AtlasError, match=r"'glow'.*SmoothDielectric"):
        build_atlas(scene, patches=10)


def test_shooting_and_smooth_are_refused_with_delta_surfaces():
    # (Gradients are not: tests/test_nondiffuse_gradients.py; the delta BSDFs' own parameters are, by name.)
    scene = mirror_room()
    atlas = build_atlas(scene, patches=60)
    for strategy in ("shooting", "combined"):
        with pytest.raises(TransportError, match=r"'mirror'.*directions"):
            make_operator(strategy, scene, atlas)
    with pytest.raises(ParameterError, match=r"'smooth'.*'mirror'"):
        mi.load_dict({"type": "stochastic_iteration", "display": "smooth"}).step(scene)


def test_a_change_of_materials_keeps_the_atlas_of_a_scene_with_delta_surfaces():
    # The mirror has no patches, and that is no layer left out: a new wall
    # colour is a warm start on the same patches, not a rebuild.
    scene = mirror_room()
    integ = _solve(scene, 2, patches=40, line_budget=6 * 32 * 32)
    atlas = integ.atlas
    params = mi.traverse(scene)
    params["floor.bsdf.reflectance.value"] = [0.2, 0.2, 0.2]
    params.update()
    integ.step(scene, 1)
    assert integ.atlas is atlas


def test_diffuse_approximation_keeps_the_papers_diffuse_setting():
    # With the option a mirror is its diffuse part again (black: no patches,
    # it blocks lines) and no delta walk runs.
    scene = mirror_room()
    with pytest.warns(UserWarning, match=r"'mirror'.*SmoothConductor"):
        atlas = build_atlas(scene, patches=60, diffuse_approximation=True)
    assert atlas.delta is None
    assert type(make_operator("directions", scene, atlas, lines=16)) is RandomDirections
