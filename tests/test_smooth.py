"""The display ``smooth`` (si_mitsuba.transport.display.displays, .smooth): the
direct-part accumulator against the exact patch system, the smooth
interpolation against exact values, the display without indirect light
against ``path`` with ``max_depth = 2``, a converged Cornell box against
``path``, and the refusals."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from test_display import EMITTERS, _small_scene

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import ParameterError
from si_mitsuba.study.metrics import patch_relative_l1, relative_l1
from si_mitsuba.study.patch_solve import FormFactors, form_factors
from si_mitsuba.transport.display.displays import surface_radiance
from si_mitsuba.transport.display.smooth import vertex_shading

SCENES = Path(__file__).resolve().parents[1] / "scenes"
T = mi.ScalarTransform4f
PLATES_F = 0.199825  # Howell's catalogue, C-11 (tests/test_patch_solve.py)


def _smooth(**settings):
    return mi.load_dict({"type": "stochastic_iteration", "display": "smooth", **settings})


def _rows(atlas, values) -> np.ndarray:
    return atlas.to_numpy(values).reshape(-1, 3)


def _one_bounce(scene, atlas, rays, seed):
    """``rho (F Le_area + F.environment)`` with ``F`` of two pooled replicas (patch_solve)."""
    F = FormFactors.pooled(*(form_factors(scene, atlas, rays, seed=(seed, k)) for k in range(2)))
    rho, le = _rows(atlas, atlas.rho), _rows(atlas, atlas.emission_area)
    return rho * (F.matvec(le) + F.environment)


# ------------------------------------------------------------ the direct-part accumulator
# Two plates (the source black, the receiver rho = 0.5): the receiver's light is all direct, so the
# indirect part is zero to the last bit (the same lines carried L and D), and D's area-weighted mean over
# the receiver is rho F = 0.5 x 0.199825. Measured after 400 steps (256 patches, 48 lines): the total
# 0.9913 of F's, D against rho F Le per patch 0.032 relative L1 (F's two replicas of 4096 rays per patch
# differ by 0.0095). Bounds: the total within 2 %, per patch 0.05.
def test_direct_part_of_two_plates_is_the_one_bounce_solution():
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
    integ = _smooth(patches=256, lines=48)
    integ.step(scene, 400)
    atlas, it, A = integ.atlas, integ.iteration, integ.patch_areas()
    D = it.mean_direct_numpy()
    indirect = it.mean_numpy() - _rows(atlas, atlas.emission) - D
    assert np.all(indirect == 0.0)
    rec = next(s for s in atlas.shapes if s.name == "receiver")
    r = slice(rec.first, rec.first + rec.count)
    assert A[r] @ D[r, 0] / A[r].sum() == pytest.approx(0.5 * PLATES_F, rel=0.02)
    assert patch_relative_l1(D, _one_bounce(scene, atlas, 4096, seed=3), A) < 0.05


# The Cornell box (210 patches, 48 lines): D per patch against rho F Le (F: 2 x 16384 rays per patch, its
# replicas differ by 0.071). Measured: 0.175 after 100 steps, 0.068 after 1600 (falling as the steps'
# noise, toward F's own); the totals agree within 1.2 %. Bounds: at 1600 steps 0.09 and half of the
# error at 100; the total within 2.5 %.
def test_direct_part_of_the_cornell_box_converges_to_the_one_bounce_solution():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="16", resy="16")
    integ = _smooth(patches=256, lines=48)
    integ.step(scene, 100)
    exact = _one_bounce(scene, integ.atlas, 16384, seed=3)
    A = integ.patch_areas()
    early = patch_relative_l1(integ.iteration.mean_direct_numpy(), exact, A)
    integ.step(scene, 1500)
    D = integ.iteration.mean_direct_numpy()
    late = patch_relative_l1(D, exact, A)
    assert late < 0.09 and late < 0.5 * early
    assert (A @ D).sum() / (A @ exact).sum() == pytest.approx(1.0, abs=0.025)


def test_only_the_smooth_display_keeps_a_direct_part():
    # nee pays nothing for it; the direct part follows the mean's state and reset.
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    nee = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 32})
    nee.step(scene, 2)
    assert nee.iteration.direct is None and "direct_total" not in nee.iteration.state()
    integ = _smooth(patches=64, lines=32)
    integ.step(scene, 3)
    state = integ.iteration.state()
    assert state["direct_total"].shape == (3, integ.atlas.count) and state["direct_total"].max() > 0
    other = _smooth(patches=64, lines=32)
    other.prepare(scene)
    other.iteration.set_state(state)
    assert np.array_equal(other.iteration.mean_direct_numpy(), integ.iteration.mean_direct_numpy())
    with pytest.raises(ParameterError, match="direct part"):
        other.iteration.set_state({k: v for k, v in state.items() if not k.startswith("direct")})
    integ.reset()
    assert integ.iteration.iterations == 0 and np.all(integ.iteration.mean_direct_numpy() == 0)


def test_the_direct_part_is_saved_and_continues_bit_identically(one_thread, tmp_path):
    # With one thread the scatter-adds sum in a fixed order: a run saved and resumed is the run straight
    # through, its direct part included.
    from si_mitsuba.study.state import load_state, save_state

    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="8", resy="8", spp="1")
    straight = _smooth(patches=200, lines=24)
    straight.step(scene, 16)
    first = _smooth(patches=200, lines=24)
    first.step(scene, 8)
    save_state(first, scene, tmp_path / "s.npz")
    second = _smooth(patches=200, lines=24)
    load_state(second, scene, tmp_path / "s.npz")
    second.step(scene, 8)
    D = second.iteration.mean_direct_numpy()
    assert D.max() > 0
    np.testing.assert_array_equal(D, straight.iteration.mean_direct_numpy())
    np.testing.assert_array_equal(second.patch_radiance(), straight.patch_radiance())


# ------------------------------------------------------------ the interpolation
def _hits(scene, shape, atlas, count, seed):
    """``count`` rays from the sensor's side onto ``shape`` (uniform points of it) and their hit points."""
    rng = np.random.default_rng(seed)
    sid = [s.id() for s in scene.shapes()].index(shape)
    target = scene.shapes()[sid].sample_position(0.0, mi.Point2f(*rng.random((2, count)).astype(np.float32)))
    origin = mi.Point3f(0.0, 0.0, 3.0)
    ray = mi.Ray3f(origin, dr.normalize(target.p - origin))
    pi = scene.ray_intersect_preliminary(ray)
    return ray, pi, ray.o + ray.d * pi.t


def _interpolated(atlas, values, ray, pi):
    shading = vertex_shading(atlas)
    patch, ok, s, t = atlas.lookup_point(pi, ray, pi.is_valid())
    return np.asarray(shading.interpolate(shading.corner_values(values), patch, s, t, ok)), np.asarray(ok)


def _plane_scene():
    return mi.load_dict(
        {
            "type": "scene",
            "plane": {"type": "rectangle", "to_world": T().scale(1.0), "bsdf": {"type": "diffuse"}},
            "ball": {"type": "sphere", "center": [3, 0, 0], "radius": 0.5, "bsdf": {"type": "diffuse"}},
            "tube": {
                "type": "cylinder",
                "p0": [-3, 0, -1],
                "p1": [-3, 0, 1],
                "radius": 0.5,
                "bsdf": {"type": "diffuse"},
            },
            "light": {"type": "constant"},
        }
    )


def test_interpolation_is_exact_for_a_linear_function_inside_a_plane():
    # Vertex averages of a linear function's patch values (their centroids') are its vertex values where
    # the sharing patches lie symmetric about the vertex: everywhere inside a uniform lattice, across
    # the rectangle's diagonal too (its two triangles' lattice points are matched). So inside (one patch
    # from the border) the image of the interpolation is the linear function itself.
    from si_mitsuba.transport.atlas.build import build_atlas

    scene = _plane_scene()
    atlas = build_atlas(scene, patches=2048)
    rec = next(s for s in atlas.shapes if s.name == "plane")
    patch = dr.arange(mi.UInt32, atlas.count)
    centre, _, _, _ = atlas.locate(patch, mi.Float(1 / 3), mi.Float(1 / 3))
    centre = np.asarray(centre)

    def f(p):
        return 0.3 + 0.2 * p[0] - 0.1 * p[1]

    values = mi.Color3f(*(mi.Float(np.float32(f(centre))) for _ in range(3)))
    ray, pi, p = _hits(scene, "plane", atlas, 4000, seed=1)
    got, ok = _interpolated(atlas, values, ray, pi)
    p = np.asarray(p)
    edge = np.sqrt(rec.area / rec.count) * 2.0  # a patch's size, with margin
    inside = ok & (np.abs(p[0]) < 1 - edge) & (np.abs(p[1]) < 1 - edge)
    assert inside.sum() > 2000
    assert np.max(np.abs(got[0][inside] - f(p)[inside])) < 1e-5


@pytest.mark.parametrize("shape", ["plane", "ball", "tube"])
def test_interpolation_keeps_a_constant(shape):
    # Weights of the corners and of the sharing patches sum to one: a constant stays that constant on
    # meshes and on the analytic grids (the sphere's poles and the cylinder's seam included).
    from si_mitsuba.transport.atlas.build import build_atlas

    scene = _plane_scene()
    atlas = build_atlas(scene, patches=2048)
    values = mi.Color3f(0.25, 0.5, 2.0)
    values = dr.zeros(mi.Color3f, atlas.count) + values
    ray, pi, _ = _hits(scene, shape, atlas, 2000, seed=2)
    got, ok = _interpolated(atlas, values, ray, pi)
    assert ok.sum() > 1000
    assert np.allclose(got[:, ok], np.array([[0.25], [0.5], [2.0]]), rtol=1e-5, atol=0)


# ------------------------------------------------------------ no indirect light: path at max_depth 2
class _Fixed(mi.SamplingIntegrator):
    """The smooth display of a given indirect part (not the integrator's)."""

    def __init__(self, atlas, indirect):
        super().__init__(mi.Properties())
        self.atlas, self.indirect = atlas, indirect

    def sample(self, scene, sampler, ray, medium=None, active=True):
        L, _ = surface_radiance(scene, self.atlas, self.indirect, ray, mi.Bool(active), "smooth", sampler)
        return mi.Spectrum(L), mi.Bool(active), []


def _path(scene, spp, seed, max_depth=-1):
    return np.asarray(
        mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": max_depth}), spp=spp, seed=seed)
    )


# With I = 0 the display is emission plus one emitter sample: path at max_depth 2 without its BSDF
# sample's MIS share, so the same expectation with other samples. At 32^2, 64 spp against path
# (max_depth 2) at 1024 spp, beside path's own 64 spp image: measured 0.060 against 0.051 (without MIS
# the ceiling next to the small light is noisier); at 1024 spp both 0.019. Bound: 1.5 x path's.
def test_smooth_without_indirect_light_is_within_the_noise_of_path_with_max_depth_2():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="32", resy="32", spp="16")
    integ = _smooth(patches=1024, lines=32)
    integ.prepare(scene)
    zero = dr.zeros(mi.Color3f, integ.atlas.count)
    reference = _path(scene, 1024, seed=2, max_depth=2)
    image = np.asarray(mi.render(scene, integrator=_Fixed(integ.atlas, zero), spp=64, seed=0))
    assert np.all(np.isfinite(image)) and image.sum() > 0
    ours = relative_l1(image, reference)
    theirs = relative_l1(_path(scene, 64, seed=1, max_depth=2), reference)
    assert ours < 1.5 * theirs


# ------------------------------------------------------------ a converged solution against path
# The Cornell box at 64^2: 100 steps of the defaults with display smooth, shown at 256 spp, against path
# (full depth) at 1024 spp. Measured: 0.016 (nee of the same mean: 0.019; path's own 256 spp image:
# 0.022; two 1024 spp path images differ by 0.013, so the reference's noise is most of it). Bounds:
# 0.025, and below nee of the same mean at the same spp.
def test_smooth_of_a_converged_cornell_box_is_close_to_path():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="64", resy="64", spp="16")
    integ = _smooth()
    integ.step(scene, 100)
    reference = _path(scene, 1024, seed=11)
    smooth = relative_l1(np.asarray(integ.render_mean(scene, spp=256, seed=5)), reference)
    nee = mi.load_dict({"type": "stochastic_iteration"})
    nee.prepare(scene)
    nee.iteration.set_state(integ.iteration.state())
    assert smooth < 0.025
    assert smooth < relative_l1(np.asarray(nee.render_mean(scene, spp=256, seed=5)), reference)


# Every emitter kind at 32^2 (tests/test_display.py's scene): 200 steps (1024 patches, 64 lines), smooth
# at 1024 spp against path (full depth) at 4096 spp. Measured: area 0.019, point 0.009, spot 0.022,
# directional 0.009 (nee of the same mean: 0.016, 0.008, 0.018, 0.008). The environment without MIS
# is noisier (0.024 at 1024 spp, nee 0.006; 0.013 at 4096 spp, so noise): it is shown at 4096 spp.
# Bound: 0.03.
@pytest.mark.parametrize("name", list(EMITTERS))
def test_smooth_of_a_converged_solution_under_each_emitter_is_close_to_path(name):
    scene = _small_scene(EMITTERS[name])
    integ = _smooth(patches=1024, lines=64)
    integ.step(scene, 200)
    spp = 4096 if name == "environment" else 1024
    image = np.asarray(integ.render_mean(scene, spp=spp, seed=3))
    assert relative_l1(image, _path(scene, 4096, seed=1)) < 0.03


# ------------------------------------------------------------ refusals
def test_smooth_refuses_what_it_cannot_do():
    from si_mitsuba.transport.settings import IntegratorSettings

    with pytest.raises(ParameterError, match="display.*strategy 'directions'"):
        IntegratorSettings(display="smooth", strategy="shooting")
    with pytest.raises(ParameterError, match="display.*medium"):
        _smooth(patches=256, media_resolution=4).prepare(mi.load_file(str(SCENES / "media_sphere.xml")))
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="8", resy="8", spp="1")
    integ = _smooth(patches=256, lines=32)
    params = mi.traverse(scene)
    key = "red.reflectance.value"
    dr.enable_grad(params[key])
    params.update()
    with pytest.raises(ParameterError, match="display.*not differentiable"):
        image = mi.render(scene, params, integrator=integ, spp=1)
        dr.backward(dr.mean(image))
