"""The shooting operator and the combined strategy: convergence to exact
answers in the closed cube furnace (``Le / (1 - rho)``; a cube, not a
sphere, where the point-to-point form factor is constant and the shooting
estimator would be exact whatever its bugs) and on the two-plate form factor
(with and without a constant environment), agreement with the directions
strategy on the Cornell box, the zero-energy step, the G bound at edges and
corners, the values a step takes, and bad parameters."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.iteration.stochastic import StochasticIteration
from si_mitsuba.transport.operators.build import STRATEGIES, make_operator
from si_mitsuba.transport.operators.combined import Combined
from si_mitsuba.transport.operators.shooting import DEFAULT_BOUND, Shooting, bound_loss

SCENES = Path(__file__).resolve().parents[1] / "scenes"

# Howell's catalogue C-11: two parallel, directly opposed unit squares at unit distance.
FORM_FACTOR_PLATES = 0.199825


def _sampler(seed=1):
    s = mi.load_dict({"type": "pcg32", "seed": seed})
    s.seed(0, 1)
    return s


def _np3(v):
    return np.stack([np.asarray(v[k], dtype=np.float64) for k in range(3)], axis=1)


def _solve(op, atlas, steps, seed=1, burn_in=0):
    it = StochasticIteration(atlas.emission, burn_in=burn_in)
    it.step(op, _sampler(seed), steps)
    return it.mean_numpy()


def _area_mean(atlas, m):
    a = atlas.area64
    return float((m[:, 0] * a).sum() / a.sum())


def _rel_l1(atlas, a, b):
    """Area-weighted relative L1 of patch radiance, a against b."""
    w = atlas.area64
    return float((np.abs(a - b).sum(axis=1) * w).sum() / (np.abs(b).sum(axis=1) * w).sum())


# ------------------------------------------------------------ furnace
FURNACE_PATCHES = 1000


@pytest.fixture(scope="module", params=[0.5, 0.9])
def furnace(request):
    rho = request.param
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=rho)
    return rho, scene, build_atlas(scene, patches=FURNACE_PATCHES)


# (strategy, rho) -> (steps, tolerance on the area mean). Measured with seeds
# 1-4 (burn-in 50, 972 patches, 64^2 lines x 6 directions for combined):
#   shooting rho 0.5, 3000 steps: -0.2 %, -0.7 %, -0.9 %, -0.6 %
#   combined rho 0.5, 1500 steps: +0.1 %, -1.0 %, -0.4 %, +0.9 %
#   shooting rho 0.9, 6000 steps: +1.4 %, -3.6 %, -6.4 %, -3.6 %
#   combined rho 0.9, 3000 steps: -5.2 %, +2.5 %, -2.3 %, -4.7 %
# The G bound's loss of 0.18 % per bounce predicts -0.2 % at rho 0.5 and
# -1.6 % at rho 0.9 (shooting; half of that for combined); the rest is the
# stiffness of one shooter per step. A wrong factor of pi in the operator
# scales every bounce by it: 1 / (1 - rho / pi) = 1.19 instead of 2 at
# rho = 0.5 (-40 %) for a G divided by pi twice, a diverging or negative
# mean for a G without its 1 / pi.
FURNACE_RUNS = {
    ("shooting", 0.5): (3000, 0.02),
    ("shooting", 0.9): (6000, 0.08),
    ("combined", 0.5): (1500, 0.02),
    ("combined", 0.9): (3000, 0.08),
}


@pytest.mark.parametrize("strategy", ["shooting", "combined"])
def test_furnace_converges_to_le_over_one_minus_rho(furnace, strategy):
    rho, scene, atlas = furnace
    steps, tol = FURNACE_RUNS[strategy, rho]
    op = make_operator(strategy, scene, atlas, lines=64)
    m = _solve(op, atlas, steps, burn_in=50)
    assert np.all(np.isfinite(m))
    exact = 1.0 / (1.0 - rho)
    assert abs(_area_mean(atlas, m) / exact - 1) < tol


def test_shooting_two_plate_form_factor():
    """The receiver of the two plates gets rho F exactly (far from the G
    bound's reach: the plates are one unit apart)."""
    rho = 0.5
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho=rho)
    atlas = build_atlas(scene, patches=64)
    m = _solve(Shooting(scene, atlas), atlas, 1500)
    receiver = np.asarray(atlas.patch_shape()) == _shape_index(scene, "receiver")
    got = (m[receiver, 0] * atlas.area64[receiver]).sum() / atlas.area64[receiver].sum()
    assert abs(got / (rho * FORM_FACTOR_PLATES) - 1) < 0.02


def _shape_index(scene, name):
    return [s.id() for s in scene.shapes()].index(name)


def _two_plates_in_environment(rho, sky):
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho=rho)
    d = {"type": "scene", "sky": {"type": "constant", "radiance": {"type": "rgb", "value": sky}}}
    for s in scene.shapes():
        d[s.id()] = s
    return mi.load_dict(d)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_constant_environment_is_the_same_in_every_strategy(strategy):
    """Receiver: rho (F * 1 + (1 - F) * sky) exactly (the source's black back
    blocks the sky over its form factor)."""
    rho, sky = 0.5, 0.5
    scene = _two_plates_in_environment(rho, sky)
    atlas = build_atlas(scene, patches=64)
    op = make_operator(strategy, scene, atlas, lines=32)
    m = _solve(op, atlas, 1500 if strategy != "directions" else 300)
    receiver = np.asarray(atlas.patch_shape()) == _shape_index(scene, "receiver")
    got = (m[receiver, 0] * atlas.area64[receiver]).sum() / atlas.area64[receiver].sum()
    exact = rho * (FORM_FACTOR_PLATES + (1 - FORM_FACTOR_PLATES) * sky)
    assert abs(got / exact - 1) < 0.02


# ------------------------------------------------------------ Cornell box
@pytest.fixture(scope="module")
def cornell():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas = build_atlas(scene, patches=1000)
    ref = _solve(make_operator("directions", scene, atlas, lines=64), atlas, 1500, seed=7)
    return scene, atlas, ref


# Measured (area-weighted relative L1 against the 1500-step directions
# reference, 972 patches, 64^2 lines x 6 directions): a second directions
# run of 1500 steps 3.3 % (the reference's own noise), shooting 3000 steps
# 4.5-4.7 % (seeds 3-5), combined 1500 steps 5.0-5.1 % (seeds 3-4);
# shooting without its shadow rays (V = 1): 37.5 %.
@pytest.mark.parametrize("strategy", ["shooting", "combined"])
def test_cornell_box_agrees_with_directions(cornell, strategy):
    scene, atlas, ref = cornell
    op = make_operator(strategy, scene, atlas, lines=64)
    m = _solve(op, atlas, 3000 if strategy == "shooting" else 1500, seed=3)
    assert np.all(np.isfinite(m))
    assert _rel_l1(atlas, m, ref) < 0.07


# ------------------------------------------------------------ robustness, values
def test_bound_loss_is_as_documented():
    """The paired per-bounce loss of the G bound (same draws with and without
    it, uniform radiance): measured 4.0 % at c = 1 and 0.18 % at the default
    0.01 over 4000 steps (shooting.py's docstring); the unbounded factor is 1
    (the cube is closed: sum_j F_ij = 1)."""
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=0.5)
    atlas = build_atlas(scene, patches=FURNACE_PATCHES)
    unbounded, loss, err = bound_loss(scene, atlas, (1.0, DEFAULT_BOUND), 1000, _sampler)
    assert abs(unbounded - 1) < 0.03
    assert 0.025 < loss[0] < 0.06
    assert 0 <= loss[1] < 0.006


def test_zero_energy_step_returns_zero(furnace):
    rho, scene, atlas = furnace
    op = Shooting(scene, atlas)
    out = _np3(op.apply(dr.zeros(mi.Color3f, atlas.count), _sampler()))
    assert out.shape == (atlas.count, 3) and np.all(out == 0)


def test_a_step_takes_four_values():
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"))
    atlas = build_atlas(scene, patches=100)
    s, fresh = _sampler(5), _sampler(5)
    Shooting(scene, atlas).apply(atlas.emission, s)
    expected = [float(dr.slice(fresh.next_1d(), 0)) for _ in range(5)][-1]
    assert float(dr.slice(s.next_1d(), 0)) == expected
    assert Shooting.values_per_step == 4


def test_corners_and_tiny_neighbours_stay_finite_and_bounded():
    """A tiny cube on the furnace's floor: patches of very different sizes
    meet at edges and corners. Every step's transport stays finite and under
    the G bound's ceiling."""
    big = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=0.9)
    d = {"type": "scene"}
    for s in big.shapes():
        d["furnace"] = s
    d["tiny"] = {
        "type": "cube",
        "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.9}},
        # (small enough that a face, its two triangles grouped into one patch, is under 5 % of a patch)
        "to_world": mi.ScalarTransform4f().translate([0, -0.995, 0]).scale(0.005),
    }
    scene = mi.load_dict(d)
    atlas = build_atlas(scene, patches=4000)
    op = Shooting(scene, atlas)
    area = atlas.area64
    rho = float(np.max(_np3(atlas.rho)))
    L, s = atlas.emission, _sampler(2)
    for _ in range(300):
        prev = _np3(L)
        L = atlas.emission + op.apply(L, s)
        s.advance()
        x = _np3(L)
        assert np.all(np.isfinite(x))
        # The ceiling of one step: rho / pi * W * max(L_j / lum_j) / r_min^2
        # with W = sum lum(L) A and r_min^2 >= bound * min(A).
        lum = prev @ np.array([0.212671, 0.715160, 0.072169])
        W = float((lum * area).sum())
        lit = lum > 0
        ceiling = rho / np.pi * W * float(np.max(prev[lit].max(axis=1) / lum[lit])) / (DEFAULT_BOUND * area.min())
        assert x.max() <= 1.0 + ceiling * (1 + 1e-4)
    assert np.min(area) < 0.05 * np.max(area)


def test_bad_parameters_name_the_parameter():
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"))
    atlas = build_atlas(scene, patches=100)
    with pytest.raises(ValueError, match="strategy"):
        make_operator("shoot", scene, atlas)
    for p in (-0.1, 1.5, float("nan"), "half"):
        with pytest.raises(ValueError, match="shooting_probability"):
            make_operator("combined", scene, atlas, shooting_probability=p)
    for b in (0, -1, float("inf")):
        with pytest.raises(ValueError, match="bound"):
            Shooting(scene, atlas, bound=b)
    with pytest.raises(ValueError, match="shooting_probability"):
        Combined(None, None, 2.0)
