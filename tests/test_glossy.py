"""Glossy surfaces (issue 22, items 2-4; docs/design.md section 5.15): rough
conductors and dielectrics, plastics, principled, blends and masks render
without ``diffuse_approximation``. A BSDF without a diffuse-reflection lobe
the patches could keep (``GLOSSY``) gets no patches; one with such a lobe
beside others (``MIXED``) keeps that lobe in its patches; the lines gather
the rest by BSDF sampling, and the ``nee`` display samples camera paths
through them.

Exact answers: a closed furnace whose wall is a rough mirror and whose
floor a glossy blend (the mirror doubles it into a furnace of uniform albedo
and emission: ``L = Le / (1 - rho)`` everywhere, the floor's patches
holding their diffuse part); a small glossy room's image against Mitsuba's
``path`` at ``max_depth`` -1 and high spp, within the noise measured over
seeds (stated at each test).
"""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from test_delta import T, _diffuse, _solve, _square, light_well, mirror_room

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import AtlasError, ParameterError
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.delta import DELTA, GLOSSY, MIXED, diffuse_lobe_albedo, surface_kind
from si_mitsuba.transport.operators.build import make_operator

ROUGH_MIRROR = {"type": "roughconductor", "material": "none", "alpha": 0.2}


def _set_bsdf(scene, shape_id, bsdf):
    scene.shapes()[[s.id() for s in scene.shapes()].index(shape_id)].set_bsdf(mi.load_dict(bsdf))
    return scene


def glossy_room(camera: bool = False) -> mi.Scene:
    """The mirror room with its mirror wall a rough mirror (``GLOSSY``) and its floor rough plastic (``MIXED``)."""
    scene = _set_bsdf(mirror_room(camera=camera), "mirror", ROUGH_MIRROR)
    plastic = {"type": "roughplastic", "diffuse_reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.3]}}
    return _set_bsdf(scene, "floor", plastic)


# ------------------------------------------------------------ the kinds
@pytest.mark.parametrize(
    "bsdf, kind",
    [
        ({"type": "diffuse"}, 0),
        ({"type": "conductor"}, DELTA),
        ({"type": "roughconductor"}, GLOSSY),
        ({"type": "roughdielectric"}, GLOSSY),
        ({"type": "principled"}, GLOSSY),  # (it samples its diffuse lobe whatever the context's mask)
        ({"type": "plastic"}, MIXED),
        # (its diffuse lobe sampled alone has weights that are not the lobe's: albedo 1.03 at 0.2)
        ({"type": "pplastic", "diffuse_reflectance": {"type": "rgb", "value": 0.2}}, GLOSSY),
        ({"type": "roughplastic"}, MIXED),
        ({"type": "twosided", "bsdf": {"type": "roughplastic"}}, MIXED),
        ({"type": "blendbsdf", "weight": 0.5, "a": {"type": "diffuse"}, "b": {"type": "roughconductor"}}, MIXED),
        ({"type": "mask", "opacity": 0.5, "bsdf": {"type": "diffuse"}}, MIXED),
    ],
)
def test_every_bsdf_gets_its_kind_and_none_is_refused(bsdf, kind):
    b = mi.load_dict(bsdf)
    assert surface_kind(b) == kind
    scene = _set_bsdf(mirror_room(), "mirror", bsdf)
    atlas = build_atlas(scene, patches=60)
    names = [r.name for r in atlas.shapes]
    if kind == 0:
        assert atlas.delta is None and "mirror" in names
        return
    assert [(s.name, s.kind) for s in atlas.delta.shapes] == [("mirror", kind)]
    assert ("mirror" in names) == (kind == MIXED)  # only a mixed surface keeps patches (its diffuse lobe)
    op = make_operator("directions", scene, atlas, lines=32, directions=2)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, 1)
    out = np.asarray(op.apply(atlas.emission, sampler))
    assert np.isfinite(out).all() and out.sum() > 0


def test_a_mixed_surface_keeps_the_albedo_of_its_diffuse_lobe():
    # Plastic's diffuse lobe is rho (1 - F_i)(1 - F_o) / (1 - rho F_dr) / eta^2 / pi (Mitsuba's plastic):
    # its albedo is below rho; a diffuse BSDF's is rho itself (to the point set's float32 sum).
    si = dr.zeros(mi.SurfaceInteraction3f, 1)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    si.wi = mi.Vector3f(0, 0, 1)
    diffuse = np.asarray(diffuse_lobe_albedo(mi.load_dict(_diffuse(0.5)), si))
    assert diffuse == pytest.approx(0.5, rel=1e-5)
    plastic = np.asarray(diffuse_lobe_albedo(mi.load_dict({"type": "plastic"}), si))
    assert 0.3 < plastic.max() < 0.5
    # A mask's diffuse lobe is opacity x rho (Mitsuba 3.9.1's mask asked to sample that lobe alone samples
    # its null lobe, weight 1: albedo 1 by sampling, the docs' bsdf_mask_after 9 % too bright).
    mask = {"type": "mask", "opacity": 0.3, "bsdf": _diffuse(0.5)}
    assert np.asarray(diffuse_lobe_albedo(mi.load_dict(mask), si)) == pytest.approx(0.15, rel=1e-5)


# ------------------------------------------------------------ exact checks
def glossy_furnace(alpha: float = 0.05) -> mi.Scene:
    """The closed cube [-1, 1]^3, walls facing in: four diffuse walls (rho 1/2, Le 1), the wall x = 1 a
    rough mirror (``GLOSSY``, reflectance 1, no emission) and the floor a blend (``MIXED``) of a diffuse
    lobe (weight 3/4, rho 1/3) and the rough mirror (1/4), albedo 1/2, Le 1. The mirror doubles the
    furnace into a closed one of albedo 1/2 and Le 1 everywhere, so L = Le / (1 - rho) = 2 on every
    patch and every pixel (exactly for a lossless mirror; the rough one loses what single-scattering
    microfacets lose at ``alpha``)."""
    mirror = {"type": "roughconductor", "material": "none", "alpha": alpha}
    glow = {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}
    walls = {
        "ceiling": ([0, 0, 1], [0, 0, -1]),
        "back": ([-1, 0, 0], [1, 0, 0]),
        "left": ([0, -1, 0], [0, 1, 0]),
        "right": ([0, 1, 0], [0, -1, 0]),
    }
    d = {"type": "scene"}
    for name, (c, n) in walls.items():
        d[name] = {"type": "rectangle", "to_world": _square(c, n, 1), "bsdf": _diffuse(0.5), "emitter": glow}
    blend = {"type": "blendbsdf", "weight": 0.25, "a": _diffuse(1 / 3), "b": mirror}
    d["floor"] = {"type": "rectangle", "to_world": _square([0, 0, -1], [0, 0, 1], 1), "bsdf": blend, "emitter": glow}
    d["mirror"] = {"type": "rectangle", "to_world": _square([1, 0, 0], [-1, 0, 0], 1), "bsdf": mirror}
    d["sensor"] = {
        "type": "perspective",
        "fov": 80,
        "to_world": T().look_at(origin=[-0.7, -0.2, 0.1], target=[1, 0.3, -0.4], up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
        "sampler": {"type": "independent"},
    }
    return mi.load_dict(d, optimize=False)


def test_closed_furnace_with_a_rough_mirror_and_a_glossy_blend_gives_le_over_one_minus_rho():
    # The gathered chains (one sense, doubled) and the mixed floor's split against the exact answer: every
    # surface sends L = 2; the floor's patches hold its emission and diffuse part only, 1 + (3/4)(1/3) 2 =
    # 1.5 (its mirror part is gathered by the patches that see it). Measured over seeds 0-3 (a closed
    # furnace's iterates move together): the mean error -2.4 .. +1.9 % (std 2 %), the worst patch 4.4-6.2 %,
    # the image's mean -0.9 .. +0.4 %; tolerances 8 %, 20 % and 3 %. (Without the factor 2 of the one-sense
    # chains, or with the floor's whole albedo in its patches, the walls facing them are off by 10-25 %.)
    scene = glossy_furnace()
    integ = _solve(scene, 100, patches=96, line_budget=6 * 32 * 32)
    assert sorted((s.name, s.kind) for s in integ.atlas.delta.shapes) == [("floor", MIXED), ("mirror", GLOSSY)]
    L = integ.patch_radiance()
    exact = np.full(len(L), 2.0)
    floor = next(r for r in integ.atlas.shapes if r.name == "floor")
    exact[floor.first : floor.first + floor.total] = 1.5
    error = L.mean(axis=1) / exact - 1
    assert abs(error.mean()) < 0.08
    assert np.abs(error).max() < 0.2
    img = np.asarray(integ.render_mean(scene, spp=64, seed=1))
    assert img.mean() == pytest.approx(2.0, rel=0.03)


def test_glossy_room_image_matches_path():
    # A rough mirror wall and a rough-plastic floor; the camera sees both. Measured over seeds 0-3 (100
    # steps, 512 spp, path at 2048): the image's mean -0.7 .. +1.0 % of path's, the mirror's half -0.8 ..
    # +0.8 %, the worst 6 x 6-pixel block 2.7-8.0 % (path against path at another seed: 0.15 % and 1.0 %);
    # tolerances 3 %, 3 % and 15 %.
    scene = glossy_room(camera=True)
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=2048, seed=1))
    integ = _solve(scene, 100, patches=400, line_budget=6 * 64 * 64)
    img = np.asarray(integ.render_mean(scene, spp=512, seed=3))

    def blocks(x):
        return x.reshape(4, 6, 4, 6, 3).mean(axis=(1, 3))

    assert img.mean() == pytest.approx(ref.mean(), rel=0.03)
    assert img[:, 12:].mean() == pytest.approx(ref[:, 12:].mean(), rel=0.03)  # (the rough mirror's half)
    assert np.abs(blocks(img) / blocks(ref) - 1).max() < 0.15


def test_a_well_of_facing_rough_mirrors_matches_path_through_long_chains():
    # test_delta's light well with rough mirrors (alpha 0.2): camera paths and gathered chains that cross
    # it dozens of times end by the roulette only. Measured over seeds 0-4 (100 steps, 64 spp, path at
    # 2048 spp): the image's mean -0.7 .. +0.2 % of path's, the worst 4 x 4-pixel block 2.0-4.0 %; tolerances
    # 2 % and 10 %. (Cut at 8 vertices, as before the roulette: the mean -18 %, a block 28 %.)
    scene = light_well({"type": "roughconductor", "material": "none", "alpha": 0.2})
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=2048, seed=1))
    integ = _solve(scene, 100, patches=64, line_budget=6 * 64 * 64)
    img = np.asarray(integ.render_mean(scene, spp=64, seed=1))

    def blocks(x):
        return x.reshape(4, 4, 4, 4, 3).mean(axis=(1, 3))

    assert img.mean() == pytest.approx(ref.mean(), rel=0.02)
    assert np.abs(blocks(img) / blocks(ref) - 1).max() < 0.1


# ------------------------------------------------------------ what is refused
def test_an_emitter_on_a_glossy_surface_is_refused_by_name():
    scene = mi.load_dict(
        {
            "type": "scene",
            "glow": {"type": "rectangle", "bsdf": {"type": "roughconductor"}, "emitter": {"type": "area"}},
        }
    )
    with pytest.raises(AtlasError, match=r"'glow'.*glossy.*RoughConductor.*own"):
        build_atlas(scene, patches=10)


def test_displays_that_read_patches_are_refused_with_glossy_surfaces():
    # (Gradients are not: tests/test_nondiffuse_gradients.py; the glossy BSDFs' own parameters are, by name.)
    scene = glossy_room()
    for display in ("patch", "gather", "smooth"):
        with pytest.raises(ParameterError, match=rf"'{display}'.*'mirror'.*'nee'"):
            mi.load_dict({"type": "stochastic_iteration", "display": display}).step(scene)
