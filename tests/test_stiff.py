"""Issue 16: the ambient start and ``burn_in = "auto"`` (docs/design.md
section 5.8). Fixed step counts and seeds throughout: every assertion is
deterministic, and the tolerances leave large margins over the noise the
runs are known to have."""

from __future__ import annotations

import json
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import ParameterError, TransportError
from si_mitsuba.transport.atlas.build import refresh_materials
from si_mitsuba.transport.iteration import burn_in as rule
from si_mitsuba.transport.iteration.start import ambient_start
from si_mitsuba.transport.operators.build import operator_for
from si_mitsuba.transport.settings import FIELDS, PAPER, IntegratorSettings

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _furnace(rho):
    return mi.load_file(str(SCENES / "furnace_cube.xml"), rho=rho)


def _sphere_furnace(rho):
    return mi.load_dict(
        {
            "type": "scene",
            "s": {
                "type": "sphere",
                "flip_normals": True,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
        }
    )


def _integrator(lines=16, patches=96, seed=1, **opts):
    return mi.load_dict(
        {
            "type": "stochastic_iteration",
            "lines": lines,
            "patches": patches,
            "sampler": {"type": "pcg32", "seed": seed},
            **opts,
        }
    )


def _area_mean(integ):
    L, A = integ.patch_radiance(), integ.patch_areas()
    return float(A @ L.mean(axis=1) / A.sum())


# ------------------------------------------------------------ settings
def test_defaults_and_paper_setting():
    s = IntegratorSettings()
    assert (s.start, s.burn_in) == ("ambient", "auto") and not s.paper
    assert IntegratorSettings(**PAPER).paper
    assert "start" in FIELDS and "burn_in" in FIELDS
    d = IntegratorSettings(burn_in=30, start="emission").as_dict()
    assert IntegratorSettings(**json.loads(json.dumps(d))) == IntegratorSettings(burn_in=30, start="emission")


@pytest.mark.parametrize("bad", [-1, "30", "Auto", 2.0, True, None])
def test_burn_in_refused(bad):
    with pytest.raises(ParameterError, match="burn_in"):
        IntegratorSettings(burn_in=bad)


def test_start_refused():
    with pytest.raises(ParameterError, match="start"):
        IntegratorSettings(start="le")


def test_xml_string_auto():
    integ = mi.load_string(
        '<integrator version="3.0.0" type="stochastic_iteration">'
        '<string name="burn_in" value="auto"/><string name="start" value="emission"/>'
        "</integrator>"
    )
    assert integ.burn_in == "auto" and integ.start == "emission"


# ------------------------------------------------------------ the ambient start
@pytest.mark.parametrize("make", [_furnace, _sphere_furnace], ids=["cube", "sphere"])
@pytest.mark.parametrize("rho", [0.5, 0.99])
def test_ambient_start_exact_for_closed_furnace(make, rho):
    integ = _integrator()
    integ.prepare(make(rho))
    exact = 1.0 / (1.0 - float(np.float32(rho)))  # the atlas holds rho in float32
    L0 = integ.iteration.current_numpy()
    np.testing.assert_allclose(L0, exact, rtol=2e-5)
    assert integ.iterations == 0


def test_ambient_start_falls_back_where_light_escapes():
    A, rho, E = np.ones(3), np.full((3, 3), 0.9), np.array([[1.0] * 3, [0.0] * 3, [0.0] * 3])
    L0, a = ambient_start(A, rho, E, escape=np.ones(3))
    np.testing.assert_array_equal(L0, E)
    L0, a = ambient_start(A, rho, E, escape=np.zeros(3))  # closed: the classical ambient
    np.testing.assert_allclose(a, 1.0 / 3.0 / (1.0 - 0.9))


def test_emission_start_is_the_paper():
    integ = _integrator(**PAPER)
    integ.prepare(_furnace(0.9))
    np.testing.assert_array_equal(integ.iteration.current_numpy(), 1.0)


# ------------------------------------------------------------ convergence with every start
@pytest.mark.parametrize("start", ["ambient", "emission"])
@pytest.mark.parametrize("burn", [0, "auto"])
def test_mean_converges_furnace(start, burn):
    # rho 0.5: the mean of 400 steps is within about 1 % (16^2 lines); 5 % is the margin.
    integ = _integrator(start=start, burn_in=burn)
    integ.step(_furnace(0.5), 400)
    assert abs(_area_mean(integ) / 2.0 - 1.0) < 0.05


@pytest.mark.parametrize("start", ["ambient", "emission"])
@pytest.mark.parametrize("burn", [0, "auto"])
def test_mean_converges_two_plates(start, burn):
    rho, F = 0.5, 0.199825
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho=rho)
    integ = _integrator(lines=32, patches=64, start=start, burn_in=burn)
    integ.step(scene, 300)
    L, A = integ.patch_radiance(), integ.patch_areas()
    receiver = np.asarray(integ.atlas.emission[0]) == 0  # the black-bodied source emits
    got = float(A[receiver] @ L[receiver, 0] / A[receiver].sum())
    assert abs(got / (rho * F) - 1.0) < 0.08


# ------------------------------------------------------------ burn_in = auto
def test_auto_restarts_once_on_stiff_furnace():
    integ = _integrator(start="emission", burn_in="auto")
    scene = _furnace(0.99)
    integ.step(scene, 1100)
    auto = integ.iteration.auto_state
    assert auto["decision"] == "restart" and auto["restart"] == 512 and auto["decided_at"] == 1024
    assert integ.iteration.kept == 1100 - 512
    integ.step(scene, 1000)  # decided for good: no second restart
    assert integ.iteration.auto_state == auto
    # the restart removes the start-up bias (about 100 / 1100 of the answer from L_0 = Le)
    paper = _integrator(**PAPER)
    paper.step(scene, 2100)
    assert abs(_area_mean(integ) / 100.0 - 1) < abs(_area_mean(paper) / 100.0 - 1)


@pytest.mark.parametrize("rho", [0.9, 0.99])
def test_auto_never_restarts_when_started_at_the_answer(rho):
    integ = _integrator(start="ambient", burn_in="auto")
    integ.step(_furnace(rho), 1100)
    auto = integ.iteration.auto_state
    assert auto["decision"] == "keep" and auto["restart"] is None
    assert integ.iteration.kept == 1100


def test_rule_on_synthetic_series():
    rng = np.random.default_rng(3)
    n, phi = 1024, 0.95
    x = np.empty(n)
    x[0] = 0.0
    for m in range(1, n):
        x[m] = phi * x[m - 1] + 0.01 * rng.standard_normal()
    assert rule.decide(10.0 + x)[0] == rule.KEEP
    assert rule.decide(10.0 + x - 10.0 * phi ** np.arange(n))[0] == rule.RESTART
    assert rule.decide(np.arange(64.0))[0] == rule.WAIT  # a ramp: not stationary yet
    assert rule.decide(np.full(64, 3.0))[0] == rule.KEEP
    # Constant to float32 rounding (a closed furnace's control-variate steps started at the answer:
    # the iterate maps to itself, the per-step scalar moves by an ulp or two): stationary, kept,
    # whatever pattern the rounding takes; the fit alone had restarted it on one such pattern.
    # The series of that run, in ulps of its float32 sum (300.0003): 0, 1, 2, then 3 for good, which
    # the fit took for a transient; and random patterns of one or two ulps.
    level = np.float32(300.0003)
    patterns = [np.minimum(np.arange(64), 3)] + [np.random.default_rng(k).integers(0, 3, 64) for k in range(8)]
    for ulps in patterns:
        series = (level + ulps.astype(np.float32) * np.spacing(level)).astype(np.float64) / 3.0
        assert np.ptp(series) > 0 and rule.decide(series)[0] == rule.KEEP
    # ... and a transient above rounding is the fit's to judge.
    assert rule.decide(100.0 + 1e-3 * (x - 10.0 * phi ** np.arange(n)))[0] == rule.RESTART


def test_auto_state_round_trips_through_state_files(tmp_path):
    from si_mitsuba.study.state import load_state, save_state

    scene = _furnace(0.99)
    whole = _integrator(start="emission", burn_in="auto")
    whole.step(scene, 1100)
    first = _integrator(start="emission", burn_in="auto")
    first.step(scene, 700)  # undecided, holding the series and the copy at 512
    save_state(first, scene, tmp_path / "s.npz")
    resumed = _integrator(start="emission", burn_in="auto")
    load_state(resumed, scene, tmp_path / "s.npz")
    resumed.step(scene, 400)
    assert resumed.iteration.auto_state == whole.iteration.auto_state
    np.testing.assert_allclose(resumed.patch_radiance(), whole.patch_radiance(), rtol=1e-6)


# ------------------------------------------------------------ reflectance 1: no finite solution where no light leaves
@pytest.mark.parametrize(
    "make,rho,culprit,channels",
    [
        (_furnace, "1", "shape 'furnace' (BSDF 'wall') has", "channels red, green and blue"),
        (_furnace, "1, 0.5, 0.5", "shape 'furnace' (BSDF 'wall') has", "channel red"),
        (_sphere_furnace, [1.0, 0.5, 0.5], "shape 's' (BSDF 'bsdf') has", "channel red"),
    ],
    ids=["cube", "cube-red", "sphere-red"],
)
@pytest.mark.parametrize("settings", [{}, PAPER], ids=["default", "paper"])
def test_closed_scene_of_reflectance_one_is_refused(make, rho, culprit, channels, settings):
    # L = Le + T L with T 1 = 1 and Le > 0 has no solution: the mean would grow without bound.
    integ = _integrator(**settings)
    with pytest.raises(TransportError) as refused:
        integ.prepare(make(rho))
    message = str(refused.value)
    assert f"{culprit} no finite solution in {channels}:" in message
    assert "contraction 1" in message and "lower the reflectance below 1" in message


def test_closed_media_furnace_of_reflectance_one_is_refused_unless_the_medium_absorbs():
    settings = {"patches": 64, "media_directions": 4, "media_resolution": 4}
    with pytest.raises(TransportError, match=r"shape 'walls' has no finite solution in channels red, green and blue"):
        _integrator(**settings).prepare(mi.load_file(str(SCENES / "media_sphere.xml"), rho=1.0, albedo=1.0))
    _integrator(**settings).prepare(mi.load_file(str(SCENES / "media_sphere.xml"), rho=1.0, albedo=0.5))


def test_reflectance_one_where_light_leaves_or_none_is_emitted_is_solved():
    # The two plates at rho = 1 (open: receiver = F exactly) beside a closed cube of
    # reflectance 1 that emits nothing: it holds no light (L = 0), whatever the start.
    # Measured over 8 seeds at 300 steps: the receiver 0.5 % low, spread 1.5 %; 8 % is the margin.
    F = 0.199825
    shapes = {s.id(): s for s in mi.load_file(str(SCENES / "two_plates.xml"), rho=1.0).shapes()}
    cage = {
        "type": "cube",
        "flip_normals": True,
        "to_world": mi.ScalarTransform4f().translate([4.0, 0.0, 0.0]).scale(0.5),
        "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 1.0}},
    }
    scene = mi.load_dict({"type": "scene", **shapes, "cage": cage})
    ids = [s.id() for s in scene.shapes()]
    integ = _integrator(lines=32, patches=64)
    integ.prepare(scene)
    owner = np.array(ids)[integ.atlas.patch_shape()]
    np.testing.assert_array_equal(integ.iteration.current_numpy()[owner == "cage"], 0.0)
    integ.step(scene, 300)
    L, A = integ.patch_radiance(), integ.patch_areas()
    np.testing.assert_array_equal(L[owner == "cage"], 0.0)
    receiver = owner == "receiver"
    assert abs(float(A[receiver] @ L[receiver, 0] / A[receiver].sum()) / F - 1.0) < 0.08


def test_change_of_materials_to_reflectance_one_in_a_closed_scene_is_refused():
    # What the integrator runs on a live change of the materials (refresh, then a new operator), without
    # its change watch: the new operator is refused, and made again once the change is undone.
    scene = _furnace(0.5)
    integ = _integrator()
    integ.prepare(scene)
    params = mi.traverse(scene)
    for rho, refused in ((mi.Color3f(0.5, 1.0, 0.5), True), (mi.Color3f(0.5), False)):
        params["furnace.bsdf.reflectance.value"] = rho
        params.update()
        refresh_materials(scene, integ.atlas, first_shot=True, delta_changed=False)
        if refused:
            with pytest.raises(
                TransportError, match=r"'furnace' \(BSDF 'wall'\) has no finite solution in channel green:"
            ):
                operator_for(scene, integ.atlas, integ.settings)
        else:
            operator_for(scene, integ.atlas, integ.settings)


def test_live_change_to_reflectance_one_in_a_closed_scene_is_refused_by_the_integrator():
    # Through the change watch: refused at every step until undone, then the furnace's answer Le / (1 - rho).
    scene = _furnace(0.5)
    integ = _integrator()
    integ.step(scene, 2)
    params = mi.traverse(scene)
    params["furnace.bsdf.reflectance.value"] = mi.Color3f(0.5, 1.0, 0.5)
    params.update()
    for _ in range(2):
        with pytest.raises(TransportError, match=r"'furnace' \(BSDF 'wall'\) has no finite solution in channel green:"):
            integ.step(scene, 1)
    params["furnace.bsdf.reflectance.value"] = mi.Color3f(0.5)
    params.update()
    integ.step(scene, 400)
    assert abs(_area_mean(integ) / 2.0 - 1.0) < 0.05
