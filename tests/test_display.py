"""The display ``nee`` (si_mitsuba.transport.display.displays): with no reflected light
in the patch solution it is Mitsuba's ``path`` with ``max_depth = 2`` (direct
light only), sample for sample; with a converged solution it is close to
``path`` at full depth, on the Cornell box and under every kind of emitter."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.display.displays import surface_radiance

SCENES = Path(__file__).resolve().parents[1] / "scenes"
T = mi.ScalarTransform4f


def _relative_l1(image, reference) -> float:
    return float(np.abs(image - reference).sum() / np.abs(reference).sum())


class _Fixed(mi.SamplingIntegrator):
    """The display of a given patch solution (not the integrator's mean)."""

    def __init__(self, atlas, radiance, display="nee"):
        super().__init__(mi.Properties())
        self.atlas, self.radiance, self.display = atlas, radiance, display

    def sample(self, scene, sampler, ray, medium=None, active=True):
        L, _ = surface_radiance(scene, self.atlas, self.radiance, ray, mi.Bool(active), self.display, sampler)
        return mi.Spectrum(L), mi.Bool(active), []


def _small_scene(emitter: dict) -> mi.Scene:
    """A floor, a back wall and a cube, open to the sky, lit by ``emitter``."""

    def diffuse(rgb):
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": rgb}}

    scene = {
        "type": "scene",
        "sensor": {
            "type": "perspective",
            "fov": 45,
            "to_world": T().look_at(origin=[0, 2.5, 4.5], target=[0, 0.3, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent"},
        },
        "floor": {
            "type": "rectangle",
            "to_world": T().rotate([1, 0, 0], -90).scale(2),
            "bsdf": diffuse([0.7, 0.6, 0.5]),
        },
        "wall": {
            "type": "rectangle",
            "to_world": T().translate([0, 1, -2]).scale([2, 1, 1]),
            "bsdf": diffuse([0.3, 0.6, 0.8]),
        },
        "box": {
            "type": "cube",
            "to_world": T().translate([0.3, 0.4, 0]).rotate([0, 1, 0], 30).scale(0.4),
            "bsdf": diffuse([0.8, 0.8, 0.8]),
        },
        "light": emitter,
    }
    return mi.load_dict(scene)


EMITTERS = {
    "area": {
        "type": "rectangle",
        "to_world": T().translate([0, 2.2, 0.5]).rotate([1, 0, 0], 90).scale(0.4),
        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [8, 8, 8]}},
    },
    "point": {"type": "point", "position": [-0.5, 1.8, 1.0], "intensity": {"type": "rgb", "value": [4, 4, 4]}},
    "spot": {
        "type": "spot",
        "to_world": T().look_at(origin=[-1, 2, 1.5], target=[0, 0, 0], up=[0, 1, 0]),
        "cutoff_angle": 30,
        "intensity": {"type": "rgb", "value": [10, 10, 10]},
    },
    "directional": {
        "type": "directional",
        "direction": [0.4, -1, -0.5],
        "irradiance": {"type": "rgb", "value": [2, 2, 2]},
    },
    "environment": {"type": "constant", "radiance": {"type": "rgb", "value": [1, 1, 1]}},
}


def _cornell(res=32):
    return mi.load_file(str(SCENES / "cornell_box.xml"), resx=str(res), resy=str(res), spp="16")


def _path(scene, spp, seed, max_depth=-1):
    return np.asarray(
        mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": max_depth}), spp=spp, seed=seed)
    )


def _direct_only(scene, spp, seed):
    """``nee`` of a solution that reflects nothing (each patch its area emission)."""
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 1024, "lines": 32})
    integ.prepare(scene)
    return np.asarray(mi.render(scene, integrator=_Fixed(integ.atlas, integ.atlas.emission_area), spp=spp, seed=seed))


# ------------------------------------------------------------ no reflected light: path at max_depth 2
# nee takes the sensor sampler's values in path's order, so with the same seed the two images are the same
# estimate: measured relative L1 at most 2.2e-8 (float rounding), on the Cornell box and every emitter below.
@pytest.mark.parametrize("name", ["cornell"] + list(EMITTERS))
def test_nee_without_reflected_light_is_path_with_max_depth_2(name):
    scene = _cornell() if name == "cornell" else _small_scene(EMITTERS[name])
    image = _direct_only(scene, 16, seed=3)
    assert np.all(np.isfinite(image)) and image.sum() > 0
    assert _relative_l1(image, _path(scene, 16, seed=3, max_depth=2)) < 1e-5


def test_nee_without_reflected_light_is_within_the_noise_of_path_with_max_depth_2():
    # Independent seeds: the display at 64 spp against path (max_depth 2) at 1024 spp, beside path's own
    # 64 spp image against the same reference (measured 0.060 and 0.051 at 32^2): the same estimator, so
    # the same error up to its noise; bound 1.5 x path's.
    scene = _cornell()
    reference = _path(scene, 1024, seed=2, max_depth=2)
    ours = _relative_l1(_direct_only(scene, 64, seed=0), reference)
    theirs = _relative_l1(_path(scene, 64, seed=1, max_depth=2), reference)
    assert ours < 1.5 * theirs


# ------------------------------------------------------------ converged solutions against path
# The Cornell box at 64^2: 100 steps of the defaults, nee at 256 spp against path (full depth) at 1024 spp.
# Measured: 0.022 (path's own 256 spp image: 0.022; two 2048 spp path images differ by 0.010); the plain
# patch display of the same number of steps with the lines alone: 0.104 at 64 spp. Bounds: 0.035, and 0.6 x
# that patch display's. (With the first shot of area lights, the default since: nee 0.018, and the patch
# display 0.024, its solution's noise mostly gone, the piecewise-constant patches left.)
def test_nee_of_a_converged_cornell_box_is_close_to_path():
    scene = _cornell(64)
    integ = mi.load_dict({"type": "stochastic_iteration"})
    integ.step(scene, 100)
    reference = _path(scene, 1024, seed=11)
    nee = _relative_l1(np.asarray(integ.render_mean(scene, spp=256, seed=5)), reference)
    plain = mi.load_dict({"type": "stochastic_iteration", "display": "patch", "emitter_shot": False})
    plain.step(scene, 100)
    patch = _relative_l1(np.asarray(plain.render_mean(scene, spp=64, seed=5)), reference)
    assert nee < 0.035
    assert nee < 0.6 * patch


# Every emitter kind at 32^2: 200 steps (1024 patches, 64 lines), nee at 1024 spp against path (full depth)
# at 4096 spp. Measured: area 0.016, point 0.008, spot 0.018, directional 0.008, environment 0.006 (two
# 4096 spp path images differ by 0.004-0.010). Bound: 0.03.
@pytest.mark.parametrize("name", list(EMITTERS))
def test_nee_of_a_converged_solution_under_each_emitter_is_close_to_path(name):
    scene = _small_scene(EMITTERS[name])
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 1024, "lines": 64})
    integ.step(scene, 200)
    image = np.asarray(integ.render_mean(scene, spp=1024, seed=3))
    assert _relative_l1(image, _path(scene, 4096, seed=1)) < 0.03


def test_the_display_draws_from_the_sensor_sampler_only():
    # Rendering the mean with nee leaves the transport's sequence where it was.
    scene = _small_scene(EMITTERS["point"])
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 256, "lines": 16})
    integ.step(scene, 3)
    before = float(integ.transport_sampler.clone().next_1d()[0])
    integ.render_mean(scene, spp=4)
    dr.eval()
    assert float(integ.transport_sampler.clone().next_1d()[0]) == before
