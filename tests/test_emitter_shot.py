"""The first shot of area lights (si_mitsuba.transport.operators.emitter_shot,
design 5.4.2): the lamps' light carried by one shadow ray a patch every step.
Its transpose is exact step by step; it converges to the plain operator's
solution on the Cornell box with far less noise on the floor; the closed
furnace (every patch emits: no lamp) keeps the plain steps; the refusals."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import ParameterError, TransportError
from si_mitsuba.transport.operators.directions import RandomDirections
from si_mitsuba.transport.operators.emitter_shot import EmitterShot, emitting_patches
from si_mitsuba.transport.operators.protocol import lane_streams

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _cornell():
    return mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16, optimize=False)


def _integrator(seed=0, **kw):
    settings = {"patches": 1024, "lines": 64, "directions": 6, "control": "none", **kw}
    return mi.load_dict({"type": "stochastic_iteration", **settings, "sampler": {"type": "pcg32", "seed": seed}})


def _sampler(seed):
    s = mi.load_dict({"type": "independent"})
    s.seed(seed, 1)
    return s


def test_the_draw_takes_the_shots_seed_in_the_lines_kernel():
    # One bundle: the direction, the offset and the shadow rays' seed (the fifth value) in one kernel,
    # the values the plain operator's draw and one more value of the same sampler give, bit for bit.
    from si_mitsuba.transport.atlas.build import build_atlas

    scene = _cornell()
    plain = RandomDirections(scene, build_atlas(scene, 256), 16, 1)
    shot = EmitterShot(plain)
    assert shot.count > 0 and shot.values_per_step == 5
    a, b = _sampler(2), _sampler(2)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        (dirs, jitter), seed = shot.draw(a)
        kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(kernels) == 1
    dirs_b, jitter_b = plain.draw(b)
    assert float(mi.Float(seed)[0]) == float(mi.Float(b.next_1d())[0])
    for x, y in ((dirs, dirs_b), (jitter, jitter_b)):
        assert all(np.array_equal(np.asarray(x[k]), np.asarray(y[k])) for k in range(len(x)))


def test_the_lamp_is_shot_and_its_transpose_is_exact_step_by_step():
    # <mu, T* x> = <(T*)^T mu, x> for the same draws (the same lines and the same shadow rays), to rounding.
    scene = _cornell()
    integ = _integrator(patches=256, lines=32, emitter_shot=True)
    integ.step(scene, 1)
    op = integ.operator
    assert isinstance(op, EmitterShot) and isinstance(op.bundles, RandomDirections)
    names = {r.name for r in integ.atlas.shapes if r.first <= int(emitting_patches(integ.atlas)[0]) < r.first + r.total}
    assert names == {"light"} and op.count == len(emitting_patches(integ.atlas)) > 0
    assert op.values_per_step == op.bundles.values_per_step + 1
    rng = np.random.default_rng(3)
    n = integ.atlas.count
    x = mi.Color3f(rng.uniform(0.1, 1.0, (3, n)).astype(np.float32))
    mu = mi.Color3f(rng.uniform(0.1, 1.0, (3, n)).astype(np.float32))
    assert op.with_directions(64).rays > op.rays  # more rays a patch where the lines are more a patch
    with integ.in_scene(scene):
        for seed in range(3):
            many = op.with_directions(64)
            a = float(np.sum(np.asarray(mu, np.float64) * np.asarray(many.apply(x, _sampler(seed)), np.float64)))
            b = float(
                np.sum(np.asarray(x, np.float64) * np.asarray(many.apply_transposed(mu, _sampler(seed)), np.float64))
            )
            assert a == pytest.approx(b, rel=1e-4), seed
            forward = op.apply(x, _sampler(seed))
            backward = op.apply_transposed(mu, _sampler(seed))
            a = float(np.sum(np.asarray(mu, np.float64) * np.asarray(forward, np.float64)))
            b = float(np.sum(np.asarray(x, np.float64) * np.asarray(backward, np.float64)))
            assert a == pytest.approx(b, rel=1e-4), seed
            # the lamp's own entries of the transpose come from the shadow rays alone (the lines' are masked)
            plain = op.bundles.apply_transposed(mu, _sampler(seed))
            assert not np.allclose(np.asarray(backward[0])[emitting_patches(integ.atlas)], 0.0)
            assert not np.allclose(np.asarray(plain[0]), np.asarray(backward[0]))


def test_the_shot_converges_to_the_lines_solution_with_less_noise_on_the_floor():
    # Both operators are unbiased for the same T. Measured over transport seeds 0-3 at 200 steps (1024
    # patches, 64^2 lines x 6): the area mean of all patches 0.1719-0.1732 (lines) and 0.1723-0.1725
    # (shot); the floor's 0.0878-0.0931 and 0.0920-0.0921; the floor patches' spread between seeds 19 %
    # (lines) and 1.7 % (shot) of their radiance.
    scene = _cornell()
    runs = {}
    for shot in (False, True):
        for seed in (0, 1):
            integ = _integrator(seed, emitter_shot=shot)
            integ.step(scene, 200)
            rec = next(r for r in integ.atlas.shapes if r.name == "floor")
            runs[shot, seed] = integ.patch_radiance(), integ.patch_areas(), slice(rec.first, rec.first + rec.total)
    scene_mean = {k: float((a[:, None] * L).sum() / (3 * a.sum())) for k, (L, a, _) in runs.items()}
    floor_mean = {k: float((a[f, None] * L[f]).sum() / (3 * a[f].sum())) for k, (L, a, f) in runs.items()}
    assert scene_mean[True, 0] == pytest.approx(scene_mean[False, 0], rel=0.015)
    assert floor_mean[True, 0] == pytest.approx(floor_mean[False, 0], rel=0.12)  # the lines' floor: 3 % a seed
    assert floor_mean[True, 0] == pytest.approx(floor_mean[True, 1], rel=0.005)
    floor = runs[True, 0][2]
    spread = {
        shot: float(np.abs(runs[shot, 0][0][floor] - runs[shot, 1][0][floor]).mean() / runs[shot, 0][0][floor].mean())
        for shot in (False, True)
    }
    assert spread[True] < spread[False] / 4, spread


def test_a_closed_furnace_has_no_lamp_and_keeps_the_plain_steps():
    # Every patch emits and touches emitting neighbours: no shape is a lamp (LAMP_SHARE), nothing is shot.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.5")
    settings = {"patches": 1536, "line_budget": 6 * 64 * 64, "emitter_shot": True}
    integ = mi.load_dict({"type": "stochastic_iteration", **settings})
    integ.step(scene, 200)  # measured over transport seeds 0-2: 0.41-0.45 % relative L1 error
    assert isinstance(integ.operator, EmitterShot) and integ.operator.count == 0
    L, A = integ.patch_radiance(), integ.patch_areas()
    assert float(np.sum(A[:, None] * np.abs(L - 2.0)) / (3 * np.sum(A) * 2.0)) < 0.01


@pytest.mark.parametrize(
    "settings,match",
    [
        ({"control": "optimal"}, "control 'none' or 'auto'"),
        ({"strategy": "shooting"}, "strategy 'directions'"),
        ({"display": "smooth"}, "display 'nee'"),
    ],
)
def test_refusals_of_the_settings(settings, match):
    from si_mitsuba.transport.settings import IntegratorSettings

    with pytest.raises(ParameterError, match=match):
        IntegratorSettings(emitter_shot=True, **settings)


def test_delta_surfaces_are_refused_by_name():
    scene = mi.load_file(str(SCENES / "cornell_spheres.xml"), resx=8, resy=8)
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 256, "emitter_shot": True})
    with pytest.raises(TransportError, match="emitter_shot.*shadow rays stop at them"):
        integ.step(scene, 1)


def test_the_lanes_streams_are_uncorrelated_lane_to_lane():
    # The shot's (and shooting's) per-patch random numbers come from lane_streams: one PCG32 stream a lane,
    # seeded from one value of the transport's sampler. Unhashed (state floor(u 2^32) for every lane,
    # sequence i) some pairs of lanes were correlated across seeds up to 0.34 (lanes i and i + 23, ...),
    # which correlated the patches' shadow rays of one step. Over 1000 seeds (fixed), every pair of 278
    # lanes' values for each of the first five draws: correlation within 5.5 standard errors (the most of
    # 38503 independent pairs exceeds 4.4 of them in a typical draw; 5.5 by chance: about 0.0015 pairs).
    # Measured unhashed: 73-953 pairs a draw beyond 5 standard errors, the largest 21 of them.
    lanes, seeds, draws = 278, 1000, 5
    values = np.empty((seeds, draws, lanes))
    for k, u in enumerate(np.random.default_rng(0).random(seeds)):
        seed = mi.Float(float(u))
        dr.make_opaque(seed)
        rng = lane_streams(seed, lanes)
        out = [rng.next_float32() for _ in range(draws)]
        dr.eval(out)
        values[k] = np.stack([np.asarray(v) for v in out])
    assert 0.49 < values.mean() < 0.51
    upper = np.triu_indices(lanes, 1)
    for d in range(draws):
        corr = np.corrcoef(values[:, d, :].T)[upper]
        assert np.abs(corr).max() * np.sqrt(seeds) < 5.5, d


def _rooms_scene():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_instances import _room_with_camera

    return _room_with_camera(0.5)


def test_on_instanced_rooms_the_shots_step_has_the_lines_expectation():
    # Two instanced rooms with a sphere lamp each (tests/test_instances.py): the mean of 200 steps of the
    # shot and of its own lines alone, applied to one fixed radiance, per shape (area means), within 4 of
    # their standard errors (estimated from the same steps). Measured over 5000 steps: the rooms' walls
    # -0.5 % (1.6 standard errors) and -0.03 %; the lamps' rows are the lines' own in both.
    scene = _rooms_scene()
    integ = _integrator(patches=256, lines=32, emitter_shot=True)
    integ.step(scene, 40)
    op = integ.operator
    assert isinstance(op, EmitterShot) and op.count > 0
    L = mi.Color3f(np.asarray(integ.patch_radiance(), np.float32).T)
    A = integ.patch_areas()
    steps = 200
    sums = {k: [np.zeros((integ.atlas.count, 3)), np.zeros((integ.atlas.count, 3))] for k in ("shot", "lines")}
    with integ.in_scene(scene):
        for s in range(steps):
            for key, o in (("shot", op), ("lines", op.bundles)):
                y = np.asarray(o.apply(L, _sampler(100 + s)), np.float64).T
                sums[key][0] += y
                sums[key][1] += y * y
    for rec in integ.atlas.shapes:
        rows = slice(rec.first, rec.first + rec.total)
        a = A[rows, None] / A[rows].sum()
        per_step = {}
        for key, (total, _) in sums.items():
            per_step[key] = (a * total[rows] / steps).sum()
        # the area mean's standard error from the per-patch variances (the patches' estimates of one step are
        # independent given the lines only approximately, so also check against the steps' own spread below)
        var = sum(((a**2) * (sq[rows] / steps - (t[rows] / steps) ** 2)).sum() / steps for t, sq in sums.values())
        assert abs(per_step["shot"] - per_step["lines"]) <= 4 * np.sqrt(var) + 1e-12, rec.name


def _operator(scene, **settings):
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 256, "lines": 16, "directions": 2, **settings})
    integ.step(scene, 1)
    return integ.operator


def test_auto_takes_the_shot_where_it_applies_and_the_users_setting_wins():
    from si_mitsuba.transport.operators.control import ControlVariate
    from si_mitsuba.transport.settings import PAPER, IntegratorSettings

    cornell = _cornell()
    assert IntegratorSettings().emitter_shot == "auto"
    assert isinstance(_operator(cornell), EmitterShot)  # the default: a lamp, directions, no delta surface
    assert isinstance(_operator(cornell, emitter_shot="auto", control="none"), EmitterShot)
    assert not isinstance(_operator(cornell, emitter_shot=False), EmitterShot)  # the user's choice
    assert not isinstance(_operator(cornell, **PAPER), EmitterShot)  # the paper's iteration
    assert not isinstance(_operator(cornell, control="optimal"), EmitterShot)  # a control variate asked for
    assert not isinstance(_operator(cornell, display="smooth"), EmitterShot)  # reads the direct part apart
    assert not isinstance(_operator(cornell, strategy="shooting"), EmitterShot)
    # delta surfaces: off, not refused (an explicit True is: test_delta_surfaces_are_refused_by_name)
    spheres = mi.load_file(str(SCENES / "cornell_spheres.xml"), resx=8, resy=8)
    assert not isinstance(_operator(spheres), EmitterShot)
    # a closed furnace (everything emits, no lamp) keeps its control variate
    furnace = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.5")
    assert isinstance(_operator(furnace), ControlVariate)
    # an open scene lit by the environment alone: no lamp, no shot
    T = mi.ScalarTransform4f
    sky = mi.load_dict(
        {
            "type": "scene",
            "sky": {"type": "constant"},
            "floor": {"type": "rectangle", "to_world": T().scale(3.0)},
            "box": {"type": "cube", "to_world": T().translate([0, 0, 0.5]).scale(0.5)},
        }
    )
    assert not isinstance(_operator(sky), EmitterShot)
    with pytest.raises(ParameterError, match="emitter_shot.*'auto'"):
        IntegratorSettings(emitter_shot="sometimes")


def test_a_step_of_the_shot_reads_nothing_on_the_host():
    # After its first step (the lamp choice's probes are read once), a step of the shot and of its
    # transpose runs on the device alone: a read back would fail under ForbidSynchronization.
    scene = _rooms_scene()
    integ = _integrator(patches=256, lines=32, emitter_shot=True)
    integ.step(scene, 2)
    assert isinstance(integ.operator, EmitterShot) and integ.operator.lamps == 2
    with dr.scoped_set_flag(dr.JitFlag.ForbidSynchronization, True):
        integ.step(scene, 2)
    mu = mi.Color3f(np.ones((3, integ.atlas.count), np.float32))
    with integ.in_scene(scene):
        with dr.scoped_set_flag(dr.JitFlag.ForbidSynchronization, True):
            out = integ.operator.apply_transposed(mu, _sampler(1))
            dr.eval(out)
    assert np.all(np.isfinite(np.asarray(out)))
