"""The optimisation pace (si_mitsuba.transport.gradients.pace, design 5.13):
the patch budget, the lines of a step, a render's primal steps and a
derivative pass's adjoint steps picked for an optimisation where the user
left them unset; the user's settings win; without gradients the plain
defaults."""

import drjit as dr
import mitsuba as mi
import pytest

import si_mitsuba  # (variant, plugins; surface_radiance)
from si_mitsuba.errors import ParameterError
from si_mitsuba.transport.gradients.pace import (
    LINE_BUDGET_MIN,
    LINES_PER_SAMPLE,
    PATCHES_MIN,
    SURFACE_STEPS,
    OptimisationPace,
    film_pixels,
    gradients_enabled,
)
from si_mitsuba.transport.operators.build import DEFAULT_PATCHES
from si_mitsuba.transport.operators.directions import DEFAULT_LINE_BUDGET
from si_mitsuba.transport.settings import IntegratorSettings

KEY = "receiver.bsdf.reflectance.value"


def _plates(width=8, height=8, spp=4, views=1):
    """Two facing plates (the lower one lit by the upper, an area emitter), ``views`` sensors."""
    extra = {
        f"view{k}": {
            "type": "perspective",
            "to_world": mi.ScalarTransform4f().look_at(origin=[-0.3, 0.1 * k, 0.5], target=[0, 0, 0], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": width, "height": height},
            "sampler": {"type": "independent", "sample_count": spp},
        }
        for k in range(1, views)
    }
    return mi.load_dict(
        {
            **extra,
            "type": "scene",
            "receiver": {
                "type": "rectangle",
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
            },
            "source": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).rotate([1, 0, 0], 180),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.4}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
            "view": {
                "type": "perspective",
                "to_world": mi.ScalarTransform4f().look_at(origin=[0.3, 0.1, 0.5], target=[0, 0, 0], up=[0, 0, 1]),
                "film": {"type": "hdrfilm", "width": width, "height": height},
                "sampler": {"type": "independent", "sample_count": spp},
            },
        }
    )


def _with_gradient(scene, *keys):
    """``mi.traverse(scene)`` with gradients enabled on ``keys`` (the plates' :data:`KEY` by default), updated."""
    params = mi.traverse(scene)
    for key in keys or (KEY,):
        dr.enable_grad(params[key])
    params.update()
    return params


def test_the_rule_by_hand():
    # 256^2 px: 32768 px / 2 = 16384 patches (the cap), 8 lines a pixel = 524288 lines, capped at 6 x 256^2
    big = OptimisationPace(256 * 256)
    assert (big.patches, big.line_budget) == (DEFAULT_PATCHES, DEFAULT_LINE_BUDGET)
    # 128^2 px: 8192 patches, 131072 lines a step; a 4-spp render 8 x 16384 x 4 / 131072 = 4 steps, 2 adjoint
    mid = OptimisationPace(128 * 128)
    assert (mid.patches, mid.line_budget) == (8192, LINES_PER_SAMPLE * 128 * 128)
    assert mid.render_steps(128 * 128, 4, mid.line_budget) == 4 and mid.adjoint_steps(4) == 2
    assert mid.render_steps(128 * 128, 1, mid.line_budget) == 1 and mid.adjoint_steps(1) == 1
    assert mid.render_steps(128 * 128, 64, mid.line_budget) == 64 and mid.adjoint_steps(5) == 3
    # a small film: the floors
    small = OptimisationPace(16 * 16)
    assert (small.patches, small.line_budget) == (PATCHES_MIN, LINE_BUDGET_MIN)
    assert small.render_steps(16 * 16, 4, small.line_budget) == 1  # at least one
    # at the capped budget the steps follow the samples: 8 x 65536 x 4 / 393216 = 5.3 -> 5
    assert big.render_steps(256 * 256, 4, big.line_budget) == 5


def test_gradients_are_seen_inside_suspend_grad():
    scene = _plates()
    assert not gradients_enabled(scene)
    _with_gradient(scene)
    with dr.suspend_grad():  # mi.render renders under it
        assert gradients_enabled(scene)
    assert film_pixels(scene) == 64 and OptimisationPace.of(scene) == OptimisationPace(64)
    assert OptimisationPace.of(_plates()) is None


def test_an_optimisation_takes_the_pace_and_the_user_settings_win():
    scene = _plates(width=32, height=32)  # 1024 px: 1024 patches (the floor), 24576 lines (the floor)
    params = _with_gradient(scene)
    integ = mi.load_dict({"type": "stochastic_iteration"})
    image = mi.render(scene, params, integrator=integ, spp=4)
    solve = integ.solve
    assert solve.optimisation == OptimisationPace(1024)
    assert (solve.settings.patches, solve.settings.line_budget) == (PATCHES_MIN, LINE_BUDGET_MIN)
    assert integ.settings.patches is None  # the user's settings keep what was asked
    assert solve.settings.emitter_shot == "auto"  # the first shot of area lights: the operator decides (auto)
    lines, directions = integ.pace["lines"], integ.pace["directions"]
    assert directions == round(LINE_BUDGET_MIN / lines**2)  # the pace rule fills the pace's budget
    assert integ.iterations == 1 and solve.adjoint_steps == 1  # 8 x 1024 x 4 / 24576 = 1.3 -> 1 step
    dr.backward(dr.mean(image, axis=None))
    assert dr.all(dr.grad(params[KEY]) > 0, axis=None)
    mi.render(scene, params, integrator=integ, spp=32)  # a new round (the same view): 8 x 1024 x 32 / 24576
    assert integ.iterations == 1 + 11 and solve.adjoint_steps == 6

    # what the user sets is kept: patches, adjoint_steps; the rest by the pace
    scene = _plates(width=32, height=32)
    params = _with_gradient(scene)
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 300, "adjoint_steps": 3})
    mi.render(scene, params, integrator=integ, spp=4)
    s = integ.solve.settings
    assert (s.patches, s.adjoint_steps, s.line_budget, s.render_steps) == (300, 3, LINE_BUDGET_MIN, None)
    assert integ.solve.adjoint_steps == 3
    # all of them set: no pace
    full = {"patches": 300, "line_budget": 5000, "render_steps": 2, "adjoint_steps": 3}
    integ = mi.load_dict({"type": "stochastic_iteration", **full})
    mi.render(scene, params, integrator=integ, spp=4)
    assert integ.solve.optimisation is None and integ.iterations == 2 and integ.solve.adjoint_steps == 3


def test_without_gradients_the_plain_defaults_then_the_pace_once_they_come():
    scene = _plates(width=32, height=32)
    integ = mi.load_dict({"type": "stochastic_iteration"})
    mi.render(scene, integrator=integ, spp=4)
    solve = integ.solve
    assert solve.optimisation is None and integ.iterations == 1
    s = solve.settings
    assert (s.patches, s.line_budget, s.render_steps, s.adjoint_steps) == (DEFAULT_PATCHES, DEFAULT_LINE_BUDGET, 1, 16)
    plain = integ.atlas.count
    # gradients enabled later (params.update of an optimiser): rebuilt once with the pace's patches and lines
    params = _with_gradient(scene)
    image = mi.render(scene, params, integrator=integ, spp=4)
    assert integ.solve is solve and solve.optimisation == OptimisationPace(1024)
    assert integ.atlas.count < plain and solve.settings.patches == PATCHES_MIN and integ.iterations == 1
    atlas = integ.atlas
    dr.backward(dr.mean(image, axis=None))
    params[KEY] = mi.Color3f(0.45)
    dr.enable_grad(params[KEY])
    params.update()
    mi.render(scene, params, integrator=integ, spp=4)
    assert integ.atlas is atlas  # an optimiser's step refreshes the materials on the same patches


def test_a_round_of_views_takes_the_steps_of_one_view():
    # 32^2 px at 32 spp: 8 x 1024 x 32 / 24576 = 10.7 -> 11 steps for one view, adjoint 6; a round of 3
    # views takes them once, whatever the number of views (pace.py, "Views"): 11 more steps a round.
    scene = _plates(width=32, height=32, views=3)
    params = _with_gradient(scene)
    integ = mi.load_dict({"type": "stochastic_iteration"})
    counts = []
    for _ in range(2):
        for k in range(3):
            mi.render(scene, params, integrator=integ, sensor=k, spp=32)
        counts.append(integ.iterations)
    assert counts == [11, 22] and integ.solve.adjoint_steps == 6


def test_a_surface_view_begins_its_round_with_the_surface_steps():
    scene = _plates(width=32, height=32)
    params = _with_gradient(scene)
    integ = mi.load_dict({"type": "stochastic_iteration"})
    floor = si_mitsuba.surface_radiance(scene, params, ["receiver"], integrator=integ)
    assert integ.iterations == SURFACE_STEPS and integ.solve.adjoint_steps == SURFACE_STEPS // 2
    dr.backward(dr.sum(floor.radiance, axis=None))
    assert dr.all(dr.grad(params[KEY]) > 0, axis=None)


@pytest.mark.parametrize(
    "field,value", [("patches", 0), ("line_budget", 0), ("render_steps", -1), ("adjoint_steps", 0)]
)
def test_set_values_are_still_checked(field, value):
    with pytest.raises(ParameterError, match=field):
        IntegratorSettings(**{field: value})
