"""The control variate of the random-directions operator
(si_mitsuba.transport.operators.control): zero spread in a uniform closed
furnace, unbiased steps on an open and a closed scene, an escape estimate
independent of the transport's sequence, and the setting's refusals."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import ParameterError, TransportError
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.operators.control import ControlVariate
from si_mitsuba.transport.operators.directions import RandomDirections
from si_mitsuba.transport.settings import IntegratorSettings

SCENES = Path(__file__).resolve().parents[1] / "scenes"
PLATES_F = 0.199825  # two facing unit squares at unit distance (Howell, C-11)


def _sampler(seed=0):
    s = mi.load_dict({"type": "independent", "seed": seed})
    s.seed(0, 1)
    return s


def _operators(scene, patches, lines, mode="optimal"):
    atlas = build_atlas(scene, patches)
    plain = RandomDirections(scene, atlas, lines, 6)
    return atlas, plain, ControlVariate(RandomDirections(scene, atlas, lines, 6), mode)


def _steps(op, L, count, seed=0):
    """``count`` steps of ``op`` applied to the fixed ``L``: numpy ``(count, P)`` (red)."""
    s = _sampler(seed)
    out = []
    for _ in range(count):
        out.append(np.asarray(op.apply(L, s)[0], np.float64))
        s.advance()
    return np.array(out)


@pytest.mark.parametrize("mode", ["mean", "optimal"])
def test_uniform_closed_furnace_steps_have_no_spread(mode):
    # L uniform in a closed furnace: L - c = 0 and every escape ray meets a patch (e = 0),
    # so each step is rho * L exactly, whatever the lines (optimal: its learned weight is 1 to
    # rounding there, the centred moments of X and V being equal); the plain step swings by percents.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.9")
    atlas, plain, cv = _operators(scene, 256, 32, mode)
    L = mi.Color3f(dr.full(mi.Float, 10.0, atlas.count), dr.full(mi.Float, 10.0, atlas.count), 0.0)
    rho = float(np.float32(0.9))
    with_cv, without = _steps(cv, L, 20), _steps(plain, L, 20)
    assert np.allclose(with_cv, rho * 10.0, rtol=1e-5, atol=0)
    assert np.std(without) / np.mean(without) > 0.05


@pytest.mark.parametrize("mode", ["mean", "optimal"])
@pytest.mark.parametrize("scene_name", ["two_plates", "furnace"])
def test_steps_are_unbiased(scene_name, mode):
    # The mean of 400 steps on a fixed L against the exact expected step: on the two plates
    # (open: the receiver's area mean is rho F L_source) and in the furnace with a
    # non-uniform L (closed: the area mean of T L is rho times the area mean of L, since the
    # form factors are symmetric in area and every row sums to one). Both operators meet it
    # within 4 standard errors of their own steps (the means are over independent steps).
    if scene_name == "two_plates":
        scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
        atlas, plain, cv = _operators(scene, 64, 32, mode)
        rec = next(s for s in atlas.shapes if s.name == "receiver")
        part = np.zeros(atlas.count, bool)
        part[rec.first : rec.first + rec.total] = True
        L = mi.Color3f(atlas.emission)
        exact = 0.5 * PLATES_F
    else:
        scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.9")
        atlas, plain, cv = _operators(scene, 96, 24, mode)
        part = np.ones(atlas.count, bool)
        ramp = mi.Float(np.linspace(1.0, 3.0, atlas.count).astype(np.float32))
        L = mi.Color3f(ramp, ramp, ramp)
        A = np.asarray(atlas.area64)
        exact = float(np.float32(0.9)) * float(A @ np.linspace(1.0, 3.0, atlas.count) / A.sum())
    A = np.asarray(atlas.area64)[part]
    for op in (plain, cv):
        per_step = _steps(op, L, 400)[:, part] @ A / A.sum()
        stderr = per_step.std(ddof=1) / np.sqrt(len(per_step))
        assert abs(per_step.mean() - exact) < 4 * stderr + 1e-6 * exact


def test_escape_estimate_is_independent_of_the_transport_sequence():
    # The escape rays come from the control's own PCG32 (stream: the step's number): the same
    # for two transport samplers of different seeds, and the sampler takes the same values
    # with the control as without (it is advanced exactly as the plain operator's).
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas, plain, cv = _operators(scene, 256, 32)
    a, b = np.asarray(cv.stay_fractions(3)), np.asarray(cv.stay_fractions(3))
    assert np.array_equal(a, b) and not np.array_equal(a, np.asarray(cv.stay_fractions(4)))
    assert 0.5 < float(np.asarray(atlas.area64) @ a / atlas.area64.sum()) < 1.0  # the open box lets light out
    L = mi.Color3f(atlas.emission)
    s1, s2 = _sampler(1), _sampler(1)
    cv.apply(L, s1)
    plain.apply(L, s2)
    assert float(mi.Float(s1.next_1d())[0]) == float(mi.Float(s2.next_1d())[0])
    assert cv.values_per_step == plain.values_per_step and cv.bundles is cv.inner


def test_escape_rays_cast_in_blocks_are_each_steps_own():
    # The rays of a block of steps, cast in one kernel, are those each step casts alone (the same
    # patches, the same escapes, bit for bit), for a step at any place in its block: the Cornell box
    # (open at the front, with a window of closed patches), three rays a patch. A step's escape
    # estimate from the block is the weighted count of its own rays that escaped.
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas = build_atlas(scene, 256)
    cv = ControlVariate(RandomDirections(scene, atlas, 16, 6), rays=3)
    total, steps = cv.rays_per_step, cv.escape_block_steps
    assert cv.open.size > 0 and cv.window > 0 and 3 <= steps <= 64
    first = 2 * steps  # the third block
    block = [np.asarray(x) for x in cv.escape_rays(first, steps)]
    assert 0 < block[1].mean() < 1  # some rays escape, others land
    weight = np.asarray(cv._ray_weight)
    for m in (first, first + 1, first + steps - 1):
        own = [np.asarray(x) for x in cv.escape_rays(m, 1)]
        lanes = slice((m - first) * total, (m - first + 1) * total)
        assert all(np.array_equal(a[lanes], b) for a, b in zip(block, own))
        expected = np.bincount(own[0], weights=weight * own[1], minlength=atlas.count)
        np.testing.assert_allclose(np.asarray(cv.escape_fractions(m)), expected, rtol=1e-6)
    assert not np.array_equal(np.asarray(cv.escape_rays(first, 1)[1]), np.asarray(cv.escape_rays(first + 1, 1)[1]))


def test_integrator_with_the_control_converges_in_the_closed_furnace():
    # Le / (1 - rho) = 10 at rho 0.9: with the control the mean sits on it within 0.1 % after
    # 50 steps from the ambient start (exact in a furnace), the plain operator's swings more.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.9")
    exact = 1.0 / (1.0 - float(np.float32(0.9)))
    errors = {}
    for control in ("mean", "none"):
        integ = mi.load_dict({"type": "stochastic_iteration", "patches": 96, "lines": 24, "control": control})
        integ.step(scene, 50)
        L = integ.patch_radiance()[:, 0]
        errors[control] = float(np.max(np.abs(L / exact - 1)))
    assert errors["mean"] < 1e-3 < errors["none"]


def test_escape_estimate_is_unbiased_and_cheap_where_closed():
    # Cornell box (open at the front): the mean of ehat over 300 steps, area-weighted, against a
    # dense estimate of e (256 cosine rays a patch, another seed), within 4 standard errors of
    # both; the window's closed patches are weighted n_closed / w. In the closed furnace every
    # patch is closed: a step casts only the window's ceil(P / 64) rays and ehat is 0 exactly.
    from si_mitsuba.transport.iteration.start import landing_patches

    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas, _, cv = _operators(scene, 256, 16)
    A = np.asarray(atlas.area64) / np.asarray(atlas.area64).sum()
    per_step = np.array([A @ np.asarray(cv.escape_fractions(m), np.float64) for m in range(300)])
    dense = (landing_patches(scene, atlas, np.arange(atlas.count), 256) < 0).mean(axis=1)
    stderr = np.hypot(per_step.std(ddof=1) / np.sqrt(len(per_step)), np.sqrt(A**2 @ (dense * (1 - dense)) / 256))
    assert abs(per_step.mean() - A @ dense) < 4 * stderr
    assert 0.1 < A @ dense < 0.9 and cv.rays_per_step < atlas.count + cv.window
    furnace = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.9")
    atlas, _, cv = _operators(furnace, 1024, 16)
    assert cv.open.size == 0 and cv.rays_per_step == cv.window == int(np.ceil(atlas.count / 64))
    assert all(float(dr.max(cv.escape_fractions(m))[0]) == 0.0 for m in range(5))


def test_optimal_weight_does_no_harm_on_an_open_scene():
    # The two plates (open, one bright plate and one dark): the mean control's c is far from
    # both, and its step has about 2.7x the plain step's area-weighted patch variance; the
    # learned weight brings it below the plain step's (measured 0.965-0.979 over six seeds,
    # spread about 0.005: 1 is over 4 spreads above).
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
    atlas = build_atlas(scene, 64)
    A = np.asarray(atlas.area64)
    L = mi.Color3f(atlas.emission)
    var = {}
    for mode in ("plain", "mean", "optimal"):
        op = RandomDirections(scene, atlas, 32, 6)
        op = op if mode == "plain" else ControlVariate(op, mode)
        var[mode] = float(A @ _steps(op, L, 200).var(axis=0) / A.sum())
    assert var["optimal"] < var["plain"] < var["mean"] / 2


def test_auto_is_the_default_where_the_control_applies():
    # control = auto: the learned control for directions on a scene without a medium or delta
    # surfaces; the plain operator for shooting and beside a mirror (no refusal), and in PAPER.
    from si_mitsuba.transport.settings import PAPER

    assert IntegratorSettings().control == "auto" and PAPER["control"] == "none"
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.5")
    for props, kind in (({}, ControlVariate), ({"strategy": "shooting"}, None), (dict(PAPER), RandomDirections)):
        integ = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 8, **props})
        integ.step(scene, 1)
        if kind is None:
            assert not isinstance(integ.operator, ControlVariate)
        else:
            assert type(integ.operator) is kind
    assert integ.operator.bundles is integ.operator
    mirror = mi.load_dict(
        {
            "type": "scene",
            "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"}},
            "mirror": {"type": "sphere", "center": [0, 0, 1], "radius": 0.3, "bsdf": {"type": "conductor"}},
            "light": {"type": "constant"},
        }
    )
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 8})
    integ.step(mirror, 1)
    assert not isinstance(integ.operator, ControlVariate)
    cv = ControlVariate(RandomDirections(scene, build_atlas(scene, 64), 8, 6))
    assert cv.follower().mode == "mean" and cv.follower().seed != cv.seed  # closed: the mean mode
    plates = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
    inner = RandomDirections(plates, build_atlas(plates, 64), 8, 6)
    assert ControlVariate(inner).follower() is inner  # open: the plain operator


@pytest.mark.parametrize("strategy", ["shooting", "combined"])
def test_control_needs_the_directions_strategy(strategy):
    with pytest.raises(ParameterError, match="parameter 'control' 'mean' needs strategy 'directions'"):
        IntegratorSettings(strategy=strategy, control="mean")
    with pytest.raises(RuntimeError, match="parameter 'control' 'mean' needs strategy 'directions'"):
        mi.load_dict({"type": "stochastic_iteration", "strategy": strategy, "control": "mean"})


def test_control_is_refused_beside_delta_surfaces():
    # Its escape rays stop at a mirror, so rho (1 - ehat) c would not be E[T* c] there.
    scene = mi.load_dict(
        {
            "type": "scene",
            "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"}},
            "mirror": {
                "type": "sphere",
                "center": [0, 0, 1],
                "radius": 0.3,
                "bsdf": {"type": "conductor", "material": "none"},
            },
            "light": {"type": "constant"},
        }
    )
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 16, "control": "mean"})
    with pytest.raises(TransportError, match="control 'mean'.*delta surfaces.*'mirror'"):
        integ.step(scene, 1)


def test_a_resumed_run_steps_as_an_unbroken_one(tmp_path):
    # The open Cornell box, where the learned weight and the escape rays' stream matter (without the
    # saved sums the weight would be its prior 0 for 8 more steps, far beyond rounding): 20 steps,
    # a state file, 21 more (the weight fitted at 24 and 32 in between, 20 % 8 != 0) against 41 in a row.
    from si_mitsuba.study.state import load_state, save_state

    scene = mi.load_file(str(SCENES / "cornell_box.xml"))

    def integ():
        # (control optimal: auto is off from the start on an open scene)
        return mi.load_dict(
            {"type": "stochastic_iteration", "patches": 64, "lines": 16, "directions": 2, "control": "optimal"}
        )

    whole = integ()
    whole.step(scene, 41)
    first = integ()
    first.step(scene, 20)
    assert isinstance(first.operator, ControlVariate) and first.operator.learned == 20
    save_state(first, scene, tmp_path / "s.npz")
    resumed = integ()
    load_state(resumed, scene, tmp_path / "s.npz")
    resumed.step(scene, 21)
    # To rounding: the scatter-adds of the walk and of the channel sums add in the threads' order.
    np.testing.assert_allclose(resumed.patch_radiance(), whole.patch_radiance(), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(resumed.operator.weight()), np.asarray(whole.operator.weight()), rtol=1e-5)


def test_the_control_switches_itself_off_where_it_does_not_pay():
    # At 64 learned steps the control compares the share R of the step's variance its weight removes
    # with its cost (escape rays per line): in the closed furnace R is 1 (on, beta 1); in the open
    # Cornell box it is near 0 (measured under 0.001 at 1024 patches) and the control goes off for good:
    # its steps are then the plain operator's (no escape rays), one for one.
    cases = {"furnace": (mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.9"), False)}
    cases["cornell"] = (mi.load_file(str(SCENES / "cornell_box.xml")), True)
    for name, (scene, off) in cases.items():
        integ = mi.load_dict(
            {"type": "stochastic_iteration", "patches": 128, "lines": 16, "directions": 3, "control": "optimal"}
        )
        integ.step(scene, 63)
        assert integ.operator.decision is None and not integ.operator.off
        integ.step(scene, 2)
        op = integ.operator
        assert op.off is off and (op.decision["removed_share"] > 0.99) is (not off), (name, op.decision)
    if op.off:
        s1, s2 = _sampler(5), _sampler(5)
        L = mi.Color3f(op.atlas.emission)
        assert np.array_equal(np.asarray(op.apply(L, s1)[0]), np.asarray(op.inner.apply(L, s2)[0]))


def test_auto_is_off_from_the_start_on_an_open_scene():
    # The open Cornell box: auto's survey finds openings, so the control is off before its first
    # step (its pooled weight would add noise of the mean radiance's scale to the dim patches),
    # and the steps are the plain operator's, one for one; the closed furnace keeps it.
    # (The first shot of area lights, on by default where there is a lamp, takes the control's place: off here.)
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    settings = {"patches": 128, "lines": 16, "directions": 3, "emitter_shot": False}
    integ = mi.load_dict({"type": "stochastic_iteration", **settings})
    integ.step(scene, 1)
    op = integ.operator
    assert isinstance(op, ControlVariate) and op.off and op.decision["open_patches"] > 0
    s1, s2 = _sampler(5), _sampler(5)
    L = mi.Color3f(op.atlas.emission)
    assert np.array_equal(np.asarray(op.apply(L, s1)[0]), np.asarray(op.inner.apply(L, s2)[0]))
    furnace = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.9")
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 128, "lines": 16, "directions": 3})
    integ.step(furnace, 1)
    assert isinstance(integ.operator, ControlVariate) and not integ.operator.off
