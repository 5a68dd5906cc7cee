"""Live scene parameters (si_mitsuba.transport.live): after params.update()
the next step uses the scene's new reflectance, emission and geometry."""

import gc
import re
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import AtlasError
from si_mitsuba.transport.live import EMISSION, GEOMETRY, MATERIAL, SceneWatch

SCENES = Path(__file__).resolve().parents[1] / "scenes"
STEPS = 200


def _cornell():
    return mi.load_file(str(SCENES / "cornell_box.xml"), resx=32, resy=32)


def _integrator():
    return mi.load_dict({"type": "stochastic_iteration", "patches": 1024, "lines": 64})


def _path(scene):
    return np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=256))


def _channel_error(image, reference):
    """The largest relative error of a channel's mean over the image."""
    return float(np.max(np.abs(image.mean(axis=(0, 1)) / reference.mean(axis=(0, 1)) - 1)))


# ------------------------------------------------------------ change detection
def test_watch_classifies_changes():
    scene = _cornell()
    watch = SceneWatch(scene)
    assert watch.changes() == set()
    params = mi.traverse(scene)
    params["red.reflectance.value"] = mi.Color3f(0.1, 0.2, 0.3)
    params.update()
    assert watch.changes() == {MATERIAL}
    params["light.emitter.radiance.value"] = mi.Color3f(1.0, 1.0, 1.0)
    params["light.to_world"] = mi.Transform4f().translate([0, -0.1, 0]) @ params["light.to_world"]
    params.update()
    assert watch.changes() == {MATERIAL, EMISSION, GEOMETRY}
    watch.mark()
    assert watch.changes() == set()
    # The sensor is read by the display at every render: not watched.
    params[
        "PerspectiveCamera.to_world"
        if "PerspectiveCamera.to_world" in params
        else [
            k for k in params.keys() if k.endswith(".to_world") and "Camera" in type(params.properties[k][2]).__name__
        ][0]
    ] = mi.Transform4f().translate([0, 0, 4])
    params.update()
    assert watch.changes() == set()


def test_a_traversed_none_is_a_plain_value():
    # A hair BSDF traverses sigma_a as None (unset: its pigmentation is used);
    # Mitsuba keeps an unreferenced top-level BSDF in the scene's parameters
    # (docs/scenes/bsdf_hair_blonde.xml crashed the watch, issue 21).
    scene = mi.load_dict(
        {
            "type": "scene",
            "hair": {"type": "hair"},
            "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"}},
            "lamp": {"type": "point", "position": [0.0, 0.0, 2.0]},
        }
    )
    params = mi.traverse(scene)
    value, value_type, _, _ = params.properties["hair.sigma_a"]
    assert value is None and value_type is None
    watch = SceneWatch(scene)
    assert watch.changes() == set() and watch.classes["hair.sigma_a"] == MATERIAL
    _integrator().prepare(scene)  # the plugin's own watch


# ------------------------------------------------------------ never a missed change
PLATES_F = 0.199825  # two facing unit squares at unit distance (Howell, C-11)


def _plates_receiver(integ):
    """The receiver plate's area-mean radiance (red channel)."""
    L, A = integ.patch_radiance(), integ.patch_areas()
    rec = next(s for s in integ.atlas.shapes if s.name == "receiver")
    part = slice(rec.first, rec.first + rec.total)
    return float(A[part] @ L[part, 0] / A[part].sum())


def test_reflectance_sweep_is_never_missed():
    # The issue's sweep: Dr.Jit gives the new reflectance the freed ids of the
    # old one, and a watch comparing ids alone read rho = 0.2's answer (0.040)
    # four times. The receiver's exact radiance is rho * F; the noise of 80
    # steps is about 1 %, a stale answer is off by 25 % at least.
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.2")
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 64})
    params = mi.traverse(scene)
    integ.step(scene, 5)
    for rho in (0.2, 0.4, 0.6, 0.8):
        params["grey.reflectance.value"] = mi.Color3f(rho)
        params.update()
        integ.step(scene, 80)
        assert integ.iterations == 80  # the mean restarted at the change
        assert _plates_receiver(integ) == pytest.approx(rho * PLATES_F, rel=0.08)


def test_a_change_at_every_step_is_seen_every_time():
    # 200 steps, a new colour before each: every one reaches the patches.
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 16, "lines": 8})
    params = mi.traverse(scene)
    integ.step(scene, 1)
    rec = next(s for s in integ.atlas.shapes if s.name == "receiver")
    seen = 0
    for k in range(200):
        rho = 0.1 + 0.8 * ((37 * k) % 200) / 200
        params["grey.reflectance.value"] = mi.Color3f(rho, 0.5, 0.25)
        params.update()
        integ.step(scene, 1)
        red = np.asarray(integ.atlas.rho)[0, rec.first : rec.first + rec.total]
        seen += integ.iterations == 1 and bool(np.allclose(red, rho, rtol=1e-6))
    assert seen == 200


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("grey.reflectance.value", float("nan"), "shape 'receiver': reflectance is NaN"),
        ("grey.reflectance.value", -0.1, "shape 'receiver': negative reflectance"),
        ("grey.reflectance.value", 1.5, "shape 'receiver': reflectance above 1"),
        ("source.emitter.radiance.value", float("inf"), "shape 'source': radiance is NaN or Inf"),
    ],
)
def test_bad_values_set_after_a_change_are_refused(key, value, words):
    # A missed change let these through: a NaN or infinite mean, or the old answer.
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 16, "lines": 8})
    params = mi.traverse(scene)
    integ.step(scene, 2)
    params["grey.reflectance.value"] = mi.Color3f(0.3)  # a change first, as in a sweep
    params.update()
    integ.step(scene, 1)
    params[key] = mi.Color3f(value)
    params.update()
    with pytest.raises(AtlasError, match=re.escape(words)):
        integ.step(scene, 1)


# ------------------------------------------------------------ reflectance
def test_blue_wall_follows_params_update():
    # The issue's case: 200 steps, the red wall turned blue, 200 more. The
    # image's channel means must meet path's within the error the unchanged
    # scene has against path at the same settings (patch discretisation),
    # with a margin for the warm start's bias.
    unchanged_scene, scene = _cornell(), _cornell()
    base, integ = _integrator(), _integrator()
    base.step(unchanged_scene, 2 * STEPS)
    base_error = _channel_error(np.asarray(base.render_mean(unchanged_scene, spp=16)), _path(unchanged_scene))

    integ.step(scene, STEPS)
    stale = np.asarray(integ.render_mean(scene, spp=16))
    params = mi.traverse(scene)
    params["red.reflectance.value"] = mi.Color3f(0.05, 0.05, 0.9)
    params.update()
    integ.step(scene, STEPS)
    image = np.asarray(integ.render_mean(scene, spp=16))
    reference = _path(scene)
    assert integ.iteration.iterations == STEPS  # the mean restarted at the change
    tolerance = 1.5 * base_error + 0.01
    assert _channel_error(image, reference) < tolerance
    # The image the stale reflectance gave is far off the new scene's.
    assert _channel_error(stale, reference) > 3 * tolerance


def test_doubled_emission_doubles_the_solution():
    # The operator is linear and the sampler reseeded by reset(): the same
    # lines carry twice the light, so the mean doubles to float rounding.
    scene = _cornell()
    integ = _integrator()
    integ.step(scene, 50)
    once = integ.patch_radiance()
    params = mi.traverse(scene)
    for key in [k for k in params.keys() if k.endswith("emitter.radiance.value")]:
        params[key] = params[key] * 2
    params.update()
    integ.reset()
    integ.step(scene, 50)
    twice = integ.patch_radiance()
    assert np.allclose(twice, 2 * once, rtol=1e-5, atol=1e-6 * np.abs(once).max())


def _textured_plate():
    """A plate with a 4 x 4 bitmap reflectance of 0.25, lit by a facing lamp."""
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "stochastic_iteration", "patches": 64, "lines": 16},
            "plate": {
                "type": "rectangle",
                "bsdf": {
                    "type": "diffuse",
                    "reflectance": {
                        "type": "bitmap",
                        "bitmap": mi.Bitmap(np.full((4, 4, 3), 0.25, np.float32)),
                        "raw": True,
                    },
                },
            },
            "light": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).rotate([1, 0, 0], 180),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
        }
    )


def test_textured_reflectance_follows_params_update():
    # A bitmap's texels changed through params: the patches' averages follow.
    scene = _textured_plate()
    integ = scene.integrator()
    integ.step(scene, 1)
    rho0 = np.asarray(integ.atlas.rho).T.copy()
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith("reflectance.data")][0]
    params[key] = mi.TensorXf(np.full((4, 4, 3), 0.5, np.float32))
    params.update()
    integ.step(scene, 1)
    rho1 = np.asarray(integ.atlas.rho).T
    rec = [r for r in integ.atlas.shapes if r.name == "plate"][0]
    plate = slice(rec.first, rec.first + rec.total)
    assert np.allclose(rho0[plate], 0.25, atol=1e-6)
    assert np.allclose(rho1[plate], 0.5, atol=1e-6)


# ------------------------------------------------------------ geometry
def test_moved_light_rebuilds_as_a_fresh_scene():
    # A moved shape rebuilds the transport as for a new scene (the sampler
    # reseeded): the same patches and the same mean (to the rounding of the
    # device sums, whose order varies between runs) as an
    # integrator that first sees the scene moved; and path agrees on it.
    def move(scene):
        params = mi.traverse(scene)
        params["light.to_world"] = mi.Transform4f().translate([0, -0.3, 0]) @ params["light.to_world"]
        params.update()

    live_scene, fresh_scene = _cornell(), _cornell()
    live, fresh = _integrator(), _integrator()
    live.step(live_scene, 20)
    move(live_scene)
    live.step(live_scene, STEPS)
    move(fresh_scene)
    fresh.step(fresh_scene, STEPS)
    a, b = live.patch_radiance(), fresh.patch_radiance()
    print("max relative difference", float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12))))
    assert np.allclose(a, b, rtol=1e-4, atol=0)
    image = np.asarray(live.render_mean(live_scene, spp=16))
    assert _channel_error(image, _path(live_scene)) < 0.05


def test_unchanged_scene_keeps_its_iteration():
    scene = _cornell()
    integ = _integrator()
    integ.step(scene, 3)
    iteration = integ.iteration
    mi.traverse(scene).update()
    integ.step(scene, 2)
    assert integ.iteration is iteration and integ.iterations == 5
    dr.eval()


def test_point_light_intensity_follows_params_update():
    # A delta emitter enters through the first shot: doubling its intensity
    # recomputes it, and the reset iteration doubles (the operator is linear).
    scene = mi.load_dict(
        {
            "type": "scene",
            "floor": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}},
            "wall": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 1, 1]).rotate([1, 0, 0], 90),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
            },
            "lamp": {"type": "point", "position": [0, 0, 1], "intensity": {"type": "rgb", "value": 1.0}},
        }
    )
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 16})
    integ.step(scene, 20)
    once = integ.patch_radiance()
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.startswith("lamp") and "intensity" in k][0]
    params[key] = params[key] * 2
    params.update()
    integ.reset()
    integ.step(scene, 20)
    assert once.max() > 0
    assert np.allclose(integ.patch_radiance(), 2 * once, rtol=1e-5, atol=1e-6 * once.max())


def test_a_change_of_a_value_without_jit_variables_is_seen():
    # A bitmap's to_uv is a scalar transform (no Dr.Jit variable: no ids to compare): the
    # watch compares its content. Before, it fingerprinted as () and a change went unseen.
    scene = _textured_plate()
    watch = SceneWatch(scene)
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("to_uv"))
    params[key] = mi.ScalarTransform3f().scale(2.0)
    params.update()
    assert watch.changes() == {MATERIAL}
    watch.mark()
    params[key] = mi.ScalarTransform3f().scale(2.0)  # the same content assigned again
    params.update()
    assert watch.changes() == set()


def test_a_new_gradient_variable_is_seen_when_the_mark_was_taken_inside_a_render():
    # mi.render marks inside dr.suspend_grad. The mark held the JIT variables but not the AD ones there, so
    # `dr.detach` + `dr.enable_grad` (the same JIT variables, a new AD one) could take the freed AD ids and the
    # change went unseen from the second such assignment on (the AD ids alternated 1-3, 4-6, 1-3: seen once).
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16)
    watch = SceneWatch(scene)
    params = mi.traverse(scene)
    key = "red.reflectance.value"
    for _ in range(4):
        params[key] = dr.detach(params[key])
        dr.enable_grad(params[key])
        params.update()
        with dr.suspend_grad():
            assert watch.changes() == {MATERIAL}
            watch.mark()


# ------------------------------------------------------------ the warm start of a change of materials
def test_rescaled_start_carries_each_patch_s_reflected_light_to_its_new_reflectance():
    from si_mitsuba.transport.iteration.start import rescaled_start

    # x = e + rho G: the start is e' + rho' G exactly; where rho was 0 the reflected part is kept as it is.
    G = mi.Color3f([0.7, 1.3, 0.2], [2.0, 0.1, 0.5], [0.4, 0.9, 1.1])
    rho, rho_new = mi.Color3f([0.5, 0.2, 0.0], [0.8, 0.3, 0.6], [0.1, 0.9, 0.4]), mi.Color3f(0.3)
    e, e_new = mi.Color3f([1.0, 0.0, 0.0], 0.0, 0.0), mi.Color3f([2.0, 0.5, 0.0], 0.0, 0.0)
    x = e + rho * G + mi.Color3f([0, 0, 0.25], 0, 0)  # the third patch's rho = 0 (red): reflected 0.25 kept
    start = np.asarray(rescaled_start(x, rho, e, rho_new, e_new))
    expected = np.asarray(e_new + rho_new * G)
    expected[0, 2] = 0.0 + 0.25
    assert np.allclose(start, expected, rtol=1e-6, atol=1e-7)


def test_rescaled_start_scales_the_reflected_light_with_a_scaled_emission():
    from si_mitsuba.transport.iteration.start import emission_scale, rescaled_start

    # x = e + rho G: a lamp scaled by s per channel scales every G by s (linearity), so the start is e' + rho' s G;
    # a change that is no scaling of the whole emission (one emitter of two) keeps s = 1 (the start of the test above)
    G = mi.Color3f([0.7, 1.3, 0.2], [2.0, 0.1, 0.5], [0.4, 0.9, 1.1])
    rho, rho_new = mi.Color3f([0.5, 0.2, 0.3], [0.8, 0.3, 0.6], [0.1, 0.9, 0.4]), mi.Color3f(0.3)
    e = mi.Color3f([4.0, 0.0, 1.0], [3.0, 0.0, 0.5], [2.0, 0.0, 0.25])
    s = np.array([1.5, 0.8, 2.0])
    e_new = mi.Color3f(*(mi.Float(s[c] * np.asarray(e)[c]) for c in range(3)))
    x = e + rho * G
    assert np.allclose(np.asarray(emission_scale(e, e_new)).ravel(), s, rtol=1e-6)
    start = np.asarray(rescaled_start(x, rho, e, rho_new, e_new))
    assert np.allclose(start, np.asarray(e_new) + s[:, None] * np.asarray(rho_new * G), rtol=1e-6, atol=1e-6)
    one_of_two = mi.Color3f([8.0, 0.0, 1.0], [6.0, 0.0, 0.5], [4.0, 0.0, 0.25])
    assert emission_scale(e, one_of_two) is None and emission_scale(mi.Color3f(0.0), mi.Color3f(1.0)) is None
    assert np.allclose(rescaled_start(x, rho, e, rho_new, one_of_two), one_of_two + rho_new * G, rtol=1e-6)


def test_a_brighter_lamp_warm_starts_from_the_iterate_scaled_with_it():
    # The lamp's radiance x 1.5 after 200 steps (the Cornell box's only emitter): the start is the old
    # iterate scaled by 1.5 (the light every patch gathers scales with the lamp), whose light on the walls
    # is off the new solution by an iterate's noise only, where the start without the scaling (the
    # emission's difference added) is low by a third of the reflected light.
    scene, integ = _cornell(), _integrator()
    integ.step(scene, STEPS)
    old = np.asarray(integ.solve.iteration.current)
    e_old = np.asarray(integ.solve.operator.emission())
    params = mi.traverse(scene)
    (key,) = [k for k in params.keys() if k.endswith("emitter.radiance.value")]
    params[key] = params[key] * 1.5
    params.update()
    integ.prepare(scene)
    start = np.asarray(integ.solve.iteration.start)
    e_new = np.asarray(integ.solve.operator.emission())
    assert np.allclose(e_new, 1.5 * e_old, rtol=1e-6)
    unscaled = e_new + (old - e_old)
    integ.step(scene, STEPS)
    new = integ.patch_radiance().T  # (3, P)
    lit = ~(e_new > 0).any(axis=0)
    area = np.asarray(integ.atlas.area64)[lit]

    def error(x):  # the largest relative error of the light off the lamp, channel by channel
        total, exact = (x[:, lit] * area).sum(axis=1), (new[:, lit] * area).sum(axis=1)
        return float(np.max(np.abs(total / exact - 1)))

    assert np.allclose(start, 1.5 * old, rtol=1e-5, atol=1e-6 * np.abs(old).max())
    assert error(unscaled) > 0.25 and error(start) < 0.2 * error(unscaled)


def test_a_scaled_lamp_carries_the_mean_as_if_the_lamp_had_been_so_bright_from_the_start():
    # The Cornell box's only lamp x (1.5, 0.8, 2) after 100 steps, then 100 more: the mean goes on over all
    # 200 steps, scaled (Solve._carries, StochasticIteration.carry), and equals, to float32 rounding,
    # the mean of 200 steps of the same seed with the lamp that bright from the start (the same lines; the
    # steps are linear in the light's sources). A reflectance change restarts it (the test below).
    s = np.array([1.5, 0.8, 2.0])

    def scaled(params, key):
        value = np.asarray(params[key], np.float64).ravel()
        params[key] = mi.Color3f(*(float(v) for v in s * value))
        params.update()

    scene, integ = _cornell(), _integrator()
    params = mi.traverse(scene)
    (key,) = [k for k in params.keys() if k.endswith("emitter.radiance.value")]
    integ.step(scene, 100)
    before = integ.patch_radiance()
    scaled(params, key)
    integ.prepare(scene)
    assert integ.solve.iteration.iterations == 100
    assert np.allclose(integ.patch_radiance(), s * before, rtol=1e-5, atol=1e-7)
    integ.step(scene, 100)
    carried = integ.patch_radiance()
    scene_b = _cornell()
    scaled(mi.traverse(scene_b), key)
    integ_b = _integrator()
    integ_b.step(scene_b, 200)
    assert integ_b.solve.iteration.iterations == 200
    np.testing.assert_allclose(carried, integ_b.patch_radiance(), rtol=2e-4, atol=1e-6 * np.abs(carried).max())


def test_a_carried_auto_rule_goes_on_with_its_series_scaled():
    from si_mitsuba.transport.iteration.stochastic import StochasticIteration

    # 40 steps of a toy iteration (a fixed operator, x -> 0.5 x + 1): its auto rule is undecided (first
    # check at 64) and has a snapshot (at 32); carried with the scale (2, 2, 2) every array and the series
    # double, and the steps after it go on as the old iteration's would with the doubled source.
    class Half:
        pairs = False

        def apply(self, x, sampler):
            return 0.5 * x

    sampler = mi.load_dict({"type": "independent"})
    one = StochasticIteration(mi.Color3f(1.0, 2.0, 3.0), "auto", start=mi.Color3f(0.0), weights=[1.0])
    one.step(Half(), sampler, 40)
    two = StochasticIteration(mi.Color3f(2.0, 4.0, 6.0), "auto", start=mi.Color3f(0.0), weights=[1.0])
    two.carry(one, mi.Color3f(2.0))
    assert two.iterations == 40 and two.auto_state == one.auto_state and two._auto["snapshot_at"] == 32
    assert np.allclose(two._auto["series"], 2 * np.asarray(one._auto["series"]), rtol=1e-6)
    assert np.allclose(two.mean_numpy(), 2 * one.mean_numpy(), rtol=1e-6)
    one.step(Half(), sampler, 30)
    two.step(Half(), sampler, 30)
    assert two.auto_state == one.auto_state and one.auto_state["decision"] is not None
    assert np.allclose(two.mean_numpy(), 2 * one.mean_numpy(), rtol=1e-6)


def test_a_lamp_scaled_at_every_step_compiles_no_kernel_again():
    # The scale of each change (emission_scale, carry) is opaque: a literal would be baked into the kernels
    # that scale the iterate and the sums, one compilation a change (about 25 ms each). After the first
    # changes (the kernels' first shapes) the changes of other scales compile none again (the kernels'
    # misses as test_integrator's test counts them; the collector held off, as there).
    scene, integ = _cornell(), _integrator()
    params = mi.traverse(scene)
    (key,) = [k for k in params.keys() if k.endswith("emitter.radiance.value")]
    truth = np.asarray(params[key], np.float64).ravel()

    def change_and_step(i):
        params[key] = mi.Color3f(*(float(v) for v in truth * (1.0 + 0.01 * i)))
        params.update()
        integ.step(scene, 1)

    gc.collect()
    gc.disable()
    try:
        for i in range(1, 9):
            change_and_step(i)
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            dr.kernel_history()
            for i in range(9, 17):
                change_and_step(i)
            kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
    finally:
        gc.enable()
    assert integ.solve.iteration.iterations == 16  # the mean was carried through every change
    # The kernels over the patches (what a change's scale reaches): a literal scale compiles at least one of
    # them at each of the 8 changes; Dr.Jit compiles the same code again now and then for an input's
    # alignment (a fresh one-entry array's), which two misses allow (measured: none or one).
    patches = integ.atlas.count
    shape = ("hash", "size", "operation_count")
    misses = [
        tuple(k.get(f) for f in shape)
        for k in kernels
        if k.get("size") == patches and (not k["cache_hit"] or k.get("cache_disk"))
    ]
    assert sum(k.get("size") == patches for k in kernels) >= 4
    assert len(misses) <= 2, f"{len(misses)} of {len(kernels)} kernels compiled again {shape}: {misses}"


def test_a_change_of_materials_warm_starts_from_the_iterate_carried_to_them():
    # The red wall turned blue after 200 steps: the new iteration starts from the old iterate with each
    # patch's reflected light carried to its new reflectance (Solve.warm_start), whose light on the wall is
    # closer to the new scene's solution (200 steps' mean) than the old iterate's.
    scene, integ = _cornell(), _integrator()
    integ.step(scene, STEPS)
    old = np.asarray(integ.solve.iteration.current)
    params = mi.traverse(scene)
    params["red.reflectance.value"] = mi.Color3f(0.05, 0.05, 0.9)
    params.update()
    integ.prepare(scene)
    start = np.asarray(integ.solve.iteration.start)
    atlas = integ.atlas
    wall = np.zeros(atlas.count, bool)
    for rec in atlas.shapes:
        if "red" in rec.name:
            wall[rec.first : rec.first + rec.total] = True
    assert wall.any()
    assert not np.allclose(start[:, wall], old[:, wall])
    integ.step(scene, STEPS)
    new = integ.patch_radiance().T  # (3, P)
    area = np.asarray(atlas.area64)[wall]

    def error(x):  # the largest relative error of the wall's light, channel by channel (an iterate is noisy)
        total, exact = (x[:, wall] * area).sum(axis=1), (new[:, wall] * area).sum(axis=1)
        return float(np.max(np.abs(total / exact - 1)))

    assert error(start) < 0.5 * error(old)
