"""Objectives on surfaces (si_mitsuba.transport.gradients.surface): the patch
radiance of named shapes, differentiated by the adjoint iteration with the
loss gradient on the patches as its source; against the closed furnace's
closed form, against central differences of the direct patch solve
(si_mitsuba.study.patch_solve) on the Cornell box, forward against reverse,
and the refusals."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba import surface_radiance
from si_mitsuba.errors import ParameterError
from si_mitsuba.study.patch_solve import FormFactors, form_factors, solve_patch_system

SCENES = Path(__file__).resolve().parents[1] / "scenes"
TARGET = 0.3  # the floor's target radiance of the Cornell loss
# Primal and adjoint steps of the Cornell case. Measured over transport seeds 0-3 (64 patches, 64 lines x 6):
# the gradient's spread is 1.4 % (red wall) and 3.6 % (the light's radiance) of the central difference, the
# mean's offset -2.7 % and +2.0 % (the reference's form factors and the line transport against ray-cast ones).
# With the first shot of area lights (emitter_shot, the lamp's light by shadow rays) the gradients lie within
# -1.9 % .. +1.6 % (red wall) and -0.3 % .. +3.4 % (the light) of the central difference over seeds 0-3.
STEPS = 1000
RAYS = 16384  # form-factor rays per patch and replica (two replicas pooled)
TOLERANCE = {"red.reflectance.value": 0.08, "light.emitter.radiance.value": 0.16}  # offset + 4 sigma, rounded up
SHAPE = {"red.reflectance.value": ("red-wall", "rho", 1e-4), "light.emitter.radiance.value": ("light", "le", 1e-3)}


def _integrator(**kw):
    return mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 64,
            "lines": 64,
            "directions": 6,
            "offset": "jitter",
            "start": "ambient",
            "burn_in": "auto",
            **kw,
        }
    )


def _rows(c):
    return np.asarray(c, np.float64).T.copy()


def _floor_loss(floor):
    return dr.sum(floor.area * dr.square(floor.radiance - TARGET), axis=None)


# ------------------------------------------------------------ the closed furnace
@pytest.mark.parametrize("lamp_alone", [False, True], ids=["adjoint", "one_source"])
@pytest.mark.parametrize("rho", [0.5, 0.8])
def test_closed_furnace_surface_gradient(rho, lamp_alone):
    # L = Le / (1 - rho) on every patch; l = sum_i A_i (L_i - t)^2 / A: dl/drho = 2 (L - t) Le / (1 - rho)^2
    # and dl/dLe = 2 (L - t) / (1 - rho), per channel. The lamp alone is the scene's one source of light: its
    # gradient comes from the solution (si_mitsuba.transport.gradients.one_source), no adjoint iterate.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=str(rho))
    integ = _integrator(patches=96, lines=32, adjoint_steps=400)
    params = mi.traverse(scene)
    rho_key, le_key = "furnace.bsdf.reflectance.value", "furnace.emitter.radiance.value"
    keys = [le_key] if lamp_alone else [rho_key, le_key]
    for key in keys:
        dr.enable_grad(params[key])
    params.update()
    integ.step(scene, 99)
    s = surface_radiance(scene, params, "furnace", integrator=integ)
    L = 1.0 / (1 - rho)
    assert np.allclose(np.asarray(s.radiance), L, rtol=0.04)  # per patch: the mean of 100 steps
    # The area mean (the cube's area is 24): within the start-up bias of 100 steps.
    assert float(np.sum(np.asarray(s.area) * np.asarray(s.radiance)[0]) / 24.0) == pytest.approx(L, rel=0.01)
    t = 1.0
    loss = dr.sum(s.area * dr.square(s.radiance - t), axis=None) / dr.sum(s.area)
    dr.backward(loss)
    assert (integ.gradients.adjoint == {}) == lamp_alone
    if not lamp_alone:
        assert np.allclose(np.asarray(dr.grad(params[rho_key])).ravel(), 2 * (L - t) / (1 - rho) ** 2, rtol=0.02)
    assert np.allclose(np.asarray(dr.grad(params[le_key])).ravel(), 2 * (L - t) / (1 - rho), rtol=0.02)


# ------------------------------------------------------------ against central differences of the patch solve
@pytest.fixture(scope="module", params=[False, True], ids=["lines", "emitter_shot"])
def cornell(request):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16, optimize=False)
    integ = _integrator(adjoint_steps=STEPS, emitter_shot=request.param)
    params = mi.traverse(scene)
    for key in SHAPE:
        dr.enable_grad(params[key])
    params.update()
    integ.step(scene, STEPS - 1)
    floor = surface_radiance(scene, params, ["floor"], integrator=integ)  # the last primal step
    dr.backward(_floor_loss(floor))
    grads = {key: np.asarray(dr.grad(params[key]), np.float64).ravel() for key in SHAPE}
    atlas = integ.atlas
    F = FormFactors.pooled(*(form_factors(scene, atlas, RAYS, seed=(7, r)) for r in range(2)))
    return dict(scene=scene, integ=integ, floor=floor, grads=grads, atlas=atlas, F=F)


def _mask(atlas, name):
    m = np.zeros(atlas.count, bool)
    for rec in atlas.shapes:
        if rec.name == name:
            m[rec.first : rec.first + rec.total] = True
    return m


def test_surface_radiance_is_the_patch_mean(cornell):
    floor, integ = cornell["floor"], cornell["integ"]
    mask = _mask(cornell["atlas"], "floor")
    assert np.array_equal(np.asarray(floor.patches), np.flatnonzero(mask))
    assert np.allclose(_rows(floor.radiance), integ.patch_radiance()[mask], rtol=1e-6, atol=1e-7)
    assert np.allclose(np.asarray(floor.area), integ.patch_areas()[mask], rtol=1e-6)


@pytest.mark.parametrize("key", list(SHAPE))
def test_surface_gradient_matches_central_differences(cornell, key):
    atlas, F = cornell["atlas"], cornell["F"]
    rho, emission = _rows(atlas.rho), _rows(atlas.emission)
    floor = np.asarray(cornell["floor"].patches)
    area = atlas.area64[floor, None]
    shape, which, h = SHAPE[key]
    m = _mask(atlas, shape)
    fd = np.zeros(3)
    for c in range(3):
        values = []
        for sign in (1.0, -1.0):
            r, e = rho.copy(), emission.copy()
            (r if which == "rho" else e)[m, c] += sign * h
            L, _ = solve_patch_system(F, r, e, bound=False)
            values.append(float(np.sum(area * (L[floor] - TARGET) ** 2)))
        fd[c] = (values[0] - values[1]) / (2 * h)
    assert np.all(np.abs(cornell["grads"][key] / fd - 1) < TOLERANCE[key]), (cornell["grads"][key], fd)


# dl/dtheta of the furnace's closed form per channel, l = A Le / (1 - rho), A = 24: the reflectance's A Le /
# (1 - rho)^2 (the tangent iteration); the lamp's A / (1 - rho), the scene's one source of light (the tangent
# L dLe / Le, no iteration: si_mitsuba.transport.gradients.one_source).
@pytest.mark.parametrize(
    "key,exact", [("furnace.bsdf.reflectance.value", 24 / 0.3**2), ("furnace.emitter.radiance.value", 24 / 0.3)]
)
def test_forward_mode_agrees_with_reverse_mode(key, exact):
    # <v, dl/dtheta> (reverse) against dl along v (forward), for the linear l = sum A L.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.7")
    integ = _integrator(patches=96, lines=32, adjoint_steps=400)
    params = mi.traverse(scene)
    dr.enable_grad(params[key])
    params.update()
    integ.step(scene, 99)
    s = surface_radiance(scene, params, ["furnace"], integrator=integ)
    dr.backward(dr.sum(s.area * s.radiance, axis=None))
    v = np.array([0.3, -0.5, 0.8])
    reverse = float(np.dot(np.asarray(dr.grad(params[key])).ravel(), v))
    dr.set_grad(params[key], mi.Color3f(*(float(x) for x in v)))
    s = surface_radiance(scene, params, ["furnace"], integrator=integ)
    dr.forward_to(s.radiance)
    forward = float(np.sum(np.asarray(dr.sum(s.area * dr.grad(s.radiance), axis=None))))
    assert (integ.gradients.tangent.current is None) == ("emitter" in key)  # the one source needs no iteration
    assert forward == pytest.approx(reverse, rel=0.02)
    assert reverse == pytest.approx(float(np.sum(v)) * exact, rel=0.02)


# ------------------------------------------------------------ the warm start across optimiser steps
@pytest.mark.parametrize("warm", [True, False])
def test_warm_started_adjoint_is_unbiased_where_a_cold_start_is_not(warm):
    # The closed furnace at rho = 0.8, l = sum_i A_i L_i / A: dl/drho = Le / (1 - rho)^2 = 25 per channel.
    # With 4 adjoint steps a call, the warm-started iterate carries mu = g / (1 - rho) from call to call;
    # a cold start (the iterate forgotten before each call) averages mu_1..mu_4 = g (1 + ... + rho^m),
    # 0.52 of the answer: the truncated series. The mean of the last 20 of 40 calls.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.8")
    integ = _integrator(patches=96, lines=32, adjoint_steps=4)
    params = mi.traverse(scene)
    key = "furnace.bsdf.reflectance.value"
    dr.enable_grad(params[key])
    params.update()
    integ.step(scene, 99)
    grads = []
    for _ in range(40):
        if not warm and integ.gradients is not None:
            integ.gradients.adjoint.clear()
        s = surface_radiance(scene, params, ["furnace"], integrator=integ)
        dr.backward(dr.sum(s.area * s.radiance, axis=None) / 24.0)
        grads.append(np.asarray(dr.grad(params[key])).ravel())
        dr.set_grad(params[key], 0.0)
    mean = np.mean(grads[20:], axis=0)
    if warm:
        assert np.allclose(mean, 25.0, rtol=0.02), mean
    else:
        assert np.all(mean < 0.6 * 25.0), mean


# ------------------------------------------------------------ refusals
@pytest.mark.parametrize(
    "shapes,match",
    [
        (["floor"], r"no shape with patches is named \['floor'\].*optimize=False"),  # merged by the optimised load
        (["red-wall", "red-wall"], r"names \['red-wall'\] more than once"),
        ([], "empty"),
    ],
)
def test_bad_shape_names_are_refused_saying_why(shapes, match):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16)
    with pytest.raises(ParameterError, match=match):
        surface_radiance(scene, None, shapes, integrator=_integrator())


def test_an_integrator_without_patches_is_refused():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16)
    with pytest.raises(ParameterError, match="stochastic_iteration"):
        surface_radiance(scene, None, ["red-wall"], integrator=mi.load_dict({"type": "path"}))
