"""The stochastic_iteration integrator: the closed furnace with its default
settings, the Cornell box against Mitsuba's path tracer, the display, the
iteration's float64 mean and burn-in, the Python API and bad parameters."""

import gc
import weakref
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import ParameterError, TransportError
from si_mitsuba.plugins.stochastic_iteration import StochasticIterationIntegrator
from si_mitsuba.transport.iteration.stochastic import StochasticIteration
from si_mitsuba.transport.settings import PAPER

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _furnace(rho, **kw):
    return mi.load_file(str(SCENES / "furnace_cube.xml"), rho=str(rho), **kw)


def _relative_l1(integ, exact):
    """Area-weighted relative L1 error of the patch solution, all channels."""
    L, A = integ.patch_radiance(), integ.patch_areas()
    return float(np.sum(A[:, None] * np.abs(L - exact)) / (3 * np.sum(A) * exact))


def _registered(name):
    try:
        mi.load_dict({"type": name})
        return True
    except RuntimeError:
        return False


# ------------------------------------------------------------ closed furnace
# Uniform Le = 1 and albedo rho inside a closed cube: L = 1 / (1 - rho)
# everywhere. The integrator's defaults (the XML names no parameter), a fixed
# number of steps; the mean starts low (L_0 = Le) and its start-up bias is
# about rho / (M (1 - rho)) after M steps, which sets the step counts.
@pytest.mark.parametrize("rho,steps,tolerance", [(0.5, 200, 0.01), (0.9, 500, 0.03), (0.99, 2500, 0.10)])
def test_closed_furnace_with_default_settings(rho, steps, tolerance):
    scene = _furnace(rho)
    integ = scene.integrator()
    integ.step(scene, steps - 1)
    image = np.asarray(mi.render(scene, spp=1))  # the last step, and the image
    assert integ.iterations == steps
    exact = 1 / (1 - rho)
    assert _relative_l1(integ, exact) < tolerance
    # Every pixel sees a patch of the solution.
    assert np.all(np.isfinite(image))
    assert abs(image.mean() / exact - 1) < tolerance


def test_final_gather_of_a_uniform_solution_is_the_solution():
    # In the furnace, Le + rho * (mean radiance gathered) equals the mean
    # radiance of a patch once the solution is uniform: the gathered image
    # matches the plain one to the solution's own non-uniformity.
    scene = _furnace(0.5)
    plain = scene.integrator()
    plain.step(scene, 100)
    gathered = mi.load_dict({"type": "stochastic_iteration", "gather": True})
    gathered.step(scene, 100)
    a = np.asarray(plain.render_mean(scene, spp=4))
    b = np.asarray(gathered.render_mean(scene, spp=4))
    assert np.all(np.isfinite(b))
    assert b.mean() == pytest.approx(a.mean(), rel=0.01)
    assert b.mean() == pytest.approx(2.0, rel=0.01)


# ------------------------------------------------------------ Cornell box
def _path_reference(scene):
    return np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=256))


@pytest.fixture(scope="module")
def cornell_reference():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="64", resy="64", spp="16")
    return _path_reference(scene)


# Channel means of the image against Mitsuba's path tracer (256 spp, full
# depth) on the same XML. The patch solution is piecewise constant (16384
# patches), so its image differs from the path tracer's in the shading within
# each patch, which averages out in the mean (measured: within 0.6 % after
# 600 steps, and not drifting with the patch budget, 1024 to 65536). What
# remains is noise: of 200 iterates (1-2 %), of the reference, and of the
# small bright light's pixel coverage (+1.3 % at 16 spp, hence 64 spp): 3 %.
@pytest.mark.parametrize("transport", ["independent", "pcg32", "rand", "mt19937"])
def test_cornell_box_xml_renders_close_to_path(transport, cornell_reference):
    if not _registered(transport):
        pytest.skip(f"sampler {transport!r} is not registered yet")
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), transport=transport, resx="64", resy="64", spp="16")
    integ = scene.integrator()
    assert isinstance(integ, StochasticIterationIntegrator)
    integ.step(scene, 199)
    image = np.asarray(mi.render(scene, spp=64))
    assert integ.iterations == 200
    assert np.all(np.isfinite(image))
    ref_mean = cornell_reference.mean(axis=(0, 1))
    assert image.mean(axis=(0, 1)) == pytest.approx(ref_mean, rel=0.03)


def test_cornell_box_with_the_first_shot_of_area_lights_renders_close_to_path(cornell_reference):
    # The lamp's light by shadow rays every step (design 5.4.2), unbiased as the lines are: the same 3 %.
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="64", resy="64", spp="16")
    integ = mi.load_dict({"type": "stochastic_iteration", "emitter_shot": True})
    integ.step(scene, 199)
    assert integ.operator.count > 0  # the lamp's patches are shot
    image = np.asarray(mi.render(scene, integrator=integ, spp=64))
    assert np.all(np.isfinite(image))
    assert image.mean(axis=(0, 1)) == pytest.approx(cornell_reference.mean(axis=(0, 1)), rel=0.03)


def test_cornell_box_with_final_gather(cornell_reference):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx="64", resy="64", spp="16")
    integ = mi.load_dict({"type": "stochastic_iteration", "gather": True})
    integ.step(scene, 199)
    image = np.asarray(mi.render(scene, integrator=integ, spp=64))
    assert np.all(np.isfinite(image))
    assert image.mean(axis=(0, 1)) == pytest.approx(cornell_reference.mean(axis=(0, 1)), rel=0.03)


# ------------------------------------------------------------ display
@pytest.mark.parametrize("display", ["patch", "nee", "gather"])
def test_emitters_seen_directly_show_their_emission(display):
    # The source plate is black and emits 1: pixels entirely on it show 1,
    # the receiver rho * F = 0.0999, the void 0. Box filter: pixels are exact.
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    integ = scene.integrator()
    integ.display = display
    integ.step(scene, 200)
    image = np.asarray(integ.render_mean(scene))[..., 0]
    emission_only = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 1})))[..., 0]
    on_source = emission_only == 1.0
    assert on_source.sum() > 500
    assert np.all(image[on_source] == pytest.approx(1.0, abs=1e-6))
    if display != "patch":  # the others estimate within a patch: no bound by its mean
        return
    # Elsewhere the image shows the receiver's patches (mixed within pixels)
    # or nothing: between 0 and the brightest receiver patch.
    receiver = integ.atlas.patch_shape() == [s.id() for s in scene.shapes()].index("receiver")
    brightest = integ.patch_radiance()[receiver, 0].max()
    others = image[emission_only == 0]
    assert others.min() >= 0 and others.max() <= brightest * (1 + 1e-5)
    assert (others > 0).sum() > 500


# ------------------------------------------------------------ Python API
def test_one_render_is_one_step_and_reset_repeats_the_run():
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    integ = scene.integrator()
    assert integ.iterations == 0
    mi.render(scene)
    assert integ.iterations == 1
    mi.render(scene)
    integ.step(scene, count=5)
    assert integ.iterations == 7
    integ.render_mean(scene)
    assert integ.iterations == 7
    first = integ.patch_radiance()
    assert first.shape == (integ.atlas.count, 3) and integ.patch_areas().shape == (integ.atlas.count,)
    assert integ.patch_areas().sum() == pytest.approx(2.0, rel=1e-6)  # two unit squares

    integ.reset()
    assert integ.iterations == 0
    # back to L_0: the start (Le plus the ambient estimate by default), not yet a mean
    assert np.array_equal(integ.patch_radiance(), integ.atlas.to_numpy(integ.iteration.start).astype(np.float64))
    mi.render(scene)
    mi.render(scene)
    integ.step(scene, count=5)
    assert np.array_equal(integ.patch_radiance(), first)  # the same sequence again


def test_a_different_scene_rebuilds_the_atlas():
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 512})
    plates = mi.load_file(str(SCENES / "two_plates.xml"))
    furnace = _furnace(0.5)
    mi.render(plates, integrator=integ, spp=1)
    mi.render(plates, integrator=integ, spp=1)
    n_plates = integ.atlas.count
    mi.render(furnace, integrator=integ, spp=1)
    assert integ.iterations == 1
    assert integ.atlas.count != n_plates
    assert integ.patch_areas().sum() == pytest.approx(24.0, rel=1e-6)  # the cube's six faces


def test_api_before_a_scene_raises():
    integ = mi.load_dict({"type": "stochastic_iteration"})
    with pytest.raises(RuntimeError, match="patch_radiance"):
        integ.patch_radiance()


def test_nested_sampler_is_found_seeded_once_and_advanced():
    integ = mi.load_dict({"type": "stochastic_iteration", "sampler": {"type": "independent", "seed": 11}})
    assert "Independent" in str(integ.transport_sampler)
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    integ.step(scene, 3)
    # Three steps took values_per_step values each and advanced after each:
    # the sampler now continues the same stream (independent: one PCG32).
    ref = mi.load_dict({"type": "independent", "seed": 11})
    ref.seed(0, 1)
    for _ in range(3 * integ.values_per_step):
        ref.next_1d()
    assert float(integ.transport_sampler.next_1d()[0]) == float(ref.next_1d()[0])


# ------------------------------------------------------------ iteration and mean
class _Scale:
    """A deterministic operator T* L = a L: L_m = Le (1 + a + ... + a^m)."""

    def __init__(self, a):
        self.a = a

    def apply(self, L, sampler):
        return self.a * L


class _NoSampler:
    def advance(self):
        pass


@pytest.mark.parametrize("burn_in", [0, 3, 50])
def test_mean_of_kept_iterates_in_float64(burn_in):
    a, M = 0.75, 200
    it = StochasticIteration(mi.Color3f(1.0, 2.0, 4.0), burn_in=burn_in)
    it.step(_Scale(a), _NoSampler(), M)
    m = np.arange(burn_in + 1, M + 1)
    iterates = (1 - a ** (m + 1)) / (1 - a)  # L_m / Le
    expected = iterates.astype(np.float32).mean()  # the iterates are float32, the mean is not
    got = it.mean_numpy()
    assert got.shape == (1, 3)
    assert got[0] == pytest.approx(np.array([1, 2, 4]) * expected, rel=1e-6)
    assert isinstance(it.mean(), mi.Array3f64)


def test_float64_mean_does_not_stagnate():
    # 2^25 + 1 in float32 is 2^25: a float32 running sum of ones would stop
    # growing there. The float64 sum does not.
    it = StochasticIteration(mi.Color3f(1.0))
    it.total = mi.Array3f64(2.0**25)
    it.iterations = 2**25
    it.step(_Scale(0.0), _NoSampler(), 1)
    assert it.mean_numpy()[0, 0] * it.kept == 2.0**25 + 1


def test_mean_compiles_one_kernel_whatever_the_number_of_kept_iterates():
    # The count of kept iterates changes every step: baked into the mean's
    # kernel as a literal, each render compiled a kernel of its own (a miss
    # on a cold kernel cache). Same kernel hash for every count, whatever
    # the cache holds. (An emission held in memory: literal sums fold away.)
    it = StochasticIteration(mi.Color3f(dr.arange(mi.Float, 1, 9)))
    hashes = []
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for _ in range(3):
            it.step(_Scale(0.5), _NoSampler())
            dr.kernel_history()
            it.mean32()
            hashes.append(sorted(k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert hashes[0] and hashes[0] == hashes[1] == hashes[2], hashes


@pytest.mark.parametrize("scene_file, control_on", [("cornell_box.xml", False), ("furnace_cube.xml", True)])
def test_a_step_reads_nothing_on_the_host_and_two_kernels_run_over_the_patches(scene_file, control_on):
    # Between the rule's checks a step reads nothing back (the auto burn-in's scalar, the
    # control's mean and sums stay on the device: a read would fail under ForbidSynchronization),
    # and its work over the patches is two kernels: the packing of L dA (with the control's
    # mean) and the update of the iterate and its float64 sum (with the burn-in's scalar and
    # the control's sums); apart, they were up to five. Open box: the control is off; closed
    # furnace: it runs, learning (steps 11-14, no refit) and settled (steps 71-74).
    scene = mi.load_file(str(SCENES / scene_file))
    # The lines' step (the first shot of area lights, on by default in the box, adds its own kernels over
    # the patches; that it reads nothing on the host either: tests/test_emitter_shot.py).
    settings = {"patches": 1024, "lines": 32, "directions": 1, "emitter_shot": False}
    integ = mi.load_dict({"type": "stochastic_iteration", **settings})
    integ.step(scene, 10)
    assert integ.iteration.auto_state["decision"] is None  # the burn-in still watches
    count = integ.atlas.count
    assert count not in (32 * 32, integ.operator.rays_per_step)

    def kernels_over_patches(steps):
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            dr.kernel_history()
            per_step = []
            for _ in range(steps):
                with dr.scoped_set_flag(dr.JitFlag.ForbidSynchronization, True):
                    integ.step(scene, 1)
                dr.sync_thread()
                history = dr.kernel_history()
                per_step.append(sum(k["type"] == dr.KernelType.JIT and k["size"] == count for k in history))
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
        return per_step

    assert kernels_over_patches(4) == [2] * 4
    assert (integ.operator.off, integ.operator.settled) == (not control_on, not control_on)
    integ.step(scene, 56)  # past the control's decision and the burn-in's first check (64)
    assert integ.operator.settled and integ.operator.off == (not control_on)
    assert kernels_over_patches(4) == [2] * 4


# ------------------------------------------------------------ extreme cases
def test_tiny_patches_and_a_small_bright_emitter_stay_finite():
    T = mi.ScalarTransform4f
    diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.8}}
    scene = mi.load_dict(
        {
            "type": "scene",
            "floor": {"type": "rectangle", "to_world": T().scale(10), "bsdf": diffuse},
            "speck": {"type": "rectangle", "to_world": T().translate([0.3, 0.2, 1e-3]).scale(1e-5), "bsdf": diffuse},
            "lamp": {
                "type": "rectangle",
                "to_world": T().translate([0, 0, 1]).rotate([1, 0, 0], 180).scale(1e-3),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1e7}},
            },
            "wall": {"type": "cube", "to_world": T().translate([2, 0, 1]).scale([0.1, 3, 1]), "bsdf": diffuse},
        }
    )
    integ = mi.load_dict({"type": "stochastic_iteration"})
    integ.step(scene, 30)
    L = integ.patch_radiance()
    areas = integ.patch_areas()
    assert areas.min() < 1e-7 * areas.max()  # the speck's patches are tiny indeed
    assert np.all(np.isfinite(L)) and np.all(L >= 0)
    assert np.all(np.isfinite(integ.iteration.current_numpy()))


# ------------------------------------------------------------ bad parameters
@pytest.mark.parametrize(
    "props,name",
    [
        ({"lines": 0}, "lines"),
        ({"patches": 0}, "patches"),
        ({"directions": 0}, "directions"),
        ({"lines": 2.5}, "lines"),
        ({"burn_in": -1}, "burn_in"),
        ({"offset": "random"}, "offset"),
        ({"strategy": "photon"}, "strategy"),
        ({"line": 16}, "line"),
        ({"shooting_probability": 1.5}, "shooting_probability"),
        ({"shooting_probability": -0.1}, "shooting_probability"),
        ({"bound": 0.0}, "bound"),
    ],
)
def test_bad_parameters_name_themselves(props, name):
    with pytest.raises(RuntimeError, match=f"'?{name}'?"):
        mi.load_dict({"type": "stochastic_iteration", **props})
    p = mi.Properties("stochastic_iteration")
    for k, v in props.items():
        p[k] = v
    with pytest.raises(ValueError, match=name):
        StochasticIterationIntegrator(p)


# Every strategy through the plugin: the box furnace at rho = 0.5, where
# L = 2 exactly. Shooting's G bound removes 0.2-0.5 % (measured in
# tests/test_shooting.py). Measured after 1500 steps (972 patches): the area
# mean +1.4 % (shooting) and -0.6 % (combined) off, the per-patch L1 5.9 %
# and 2.9 % (one shooter per step leaves single patches noisy); a wrong
# factor of pi would be off by 40 %.
@pytest.mark.parametrize("strategy", ["shooting", "combined"])
def test_other_strategies_converge_in_the_box_furnace(strategy):
    scene = _furnace(0.5)
    # The paper's start and plain mean, as measured above: this checks the operators, not the start.
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "strategy": strategy,
            "patches": 1024,
            **PAPER,
            "sampler": {"type": "independent"},
        }
    )
    integ.step(scene, 1500)
    assert integ.iterations == 1500
    assert _relative_l1(integ, 2.0) < 0.08
    assert (
        abs(np.sum(integ.patch_areas()[:, None] * integ.patch_radiance()) / (3 * np.sum(integ.patch_areas())) / 2.0 - 1)
        < 0.02
    )


def test_unknown_strategy_lists_the_valid_ones():
    with pytest.raises(RuntimeError, match="parameter 'strategy' must be one of 'directions', 'shooting', 'combined'"):
        mi.load_dict({"type": "stochastic_iteration", "strategy": "photon"})


def test_scene_errors_surface_at_the_first_render():
    # The atlas refuses an area emitter on a glossy surface (no patches to hold it), naming the shape;
    # the integrator builds the atlas on the first render, so the error comes from mi.render.
    scene = mi.load_dict(
        {
            "type": "scene",
            "mirror": {"type": "rectangle", "bsdf": {"type": "principled"}, "emitter": {"type": "area"}},
            "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8}},
            "integrator": {"type": "stochastic_iteration"},
        }
    )
    with pytest.raises(Exception) as info:
        mi.render(scene)
    chain, e = [], info.value
    while e is not None:  # mi.render wraps it in a Dr.Jit custom-op error
        chain.append(e)
        e = e.__cause__ or e.__context__
    atlas_errors = [e for e in chain if isinstance(e, ValueError)]
    assert atlas_errors and "mirror" in str(atlas_errors[0]) and "Principled" in str(atlas_errors[0])
    # Without mi.render's wrapper the atlas's error arrives as it is.
    with pytest.raises(ValueError, match="mirror"):
        scene.integrator().step(scene)
    # ... unless the diffuse approximation is asked for.
    integ = mi.load_dict({"type": "stochastic_iteration", "diffuse_approximation": True})
    with pytest.warns(UserWarning):
        mi.render(scene, integrator=integ)
    assert integ.iterations == 1


def test_scene_without_emitters_gives_the_zero_solution():
    scene = mi.load_dict(
        {
            "type": "scene",
            "plate": {"type": "rectangle"},
            "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8}},
        }
    )
    integ = mi.load_dict({"type": "stochastic_iteration"})
    with pytest.warns(UserWarning, match="no emitter"):
        image = np.asarray(mi.render(scene, integrator=integ))
    assert integ.iterations == 1
    assert np.all(integ.patch_radiance() == 0) and np.all(image == 0)


@pytest.mark.parametrize("directions,display", [(1, "nee"), (6, "nee"), (6, "smooth")])
def test_steps_reuse_their_compiled_kernels(directions, display):
    # Each step's random values are opaque and the sampler's state is
    # evaluated with them: after the first steps no kernel is compiled again
    # (a literal per step would compile every step, about 10x slower); the
    # smooth display's direct part and its image too.
    # Dr.Jit specialises a kernel's virtual calls (BSDFs, emitters, shapes) on
    # the instances alive in the process: when an earlier test's scene is
    # freed, the next render compiles its kernel once more (measured: one
    # 256-wide image kernel, same code, after another scene is collected).
    # So earlier tests' garbage is collected first and the collector is held
    # off while the kernels are counted.
    gc.collect()
    gc.disable()
    try:
        _count_recompiled_kernels(directions, display)
    finally:
        gc.enable()


def _count_recompiled_kernels(directions, display):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), transport="independent", resx="16", resy="16", spp="1")
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "directions": directions,
            "lines": 32,
            "display": display,
            "sampler": {"type": "independent"},
        }
    )
    for _ in range(3):
        mi.render(scene, integrator=integ)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        for _ in range(4):
            mi.render(scene, integrator=integ)
        integ.step(scene, 4)
        kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(kernels) >= 8
    # A kernel loaded from the on-disk cache (~/.drjit) is new to this
    # process too: counting it keeps the check from passing on a warm cache
    # what fails on a cold one.
    shape = ("hash", "size", "input_count", "output_count", "operation_count")
    misses = [tuple(k.get(f) for f in shape) for k in kernels if not k["cache_hit"] or k.get("cache_disk")]
    sizes = {m[1] for m in misses}
    hits = [tuple(k.get(f) for f in shape) for k in kernels if k["cache_hit"] and k.get("size") in sizes]
    assert misses == [], (
        f"{len(misses)} of {len(kernels)} kernels compiled again {shape}: {misses}; "
        f"the kernels of those sizes that were reused: {hits}"
    )


# ------------------------------------------------------------ participating media
# Through the plugin: a closed sphere emitting Le = 1 with black walls holds a
# non-absorbing medium (albedo 1, optical radius 2): the radiance is Le in
# every voxel and on every pixel. The operator-level checks (optical radii
# 0.5 to 4, the furnace, volpath) are in tests/test_media.py.
def test_medium_through_the_plugin_keeps_le():
    scene = mi.load_file(str(SCENES / "media_sphere.xml"))
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 512,
            "media_resolution": 8,
            "media_directions": 16,
            "burn_in": 30,
            "sampler": {"type": "independent"},
        }
    )
    integ.step(scene, 120)
    voxels, vol = integ.voxel_radiance(), integ.volume
    assert voxels.shape[0] == vol.count and integ.values_per_step == 5
    # Voxels whose centre lies well inside the sphere (the box's corners are
    # outside the medium and scatter nothing).
    ix, iy, iz = np.meshgrid(*[np.arange(n) for n in vol.resolution], indexing="ij")
    centres = vol.lo + (np.stack([a.ravel(order="F") for a in (ix, iy, iz)], axis=1) + 0.5) * vol.cell
    inside = np.linalg.norm(centres, axis=1) < 0.8
    assert inside.sum() > 100
    assert np.max(np.abs(voxels[inside] - 1.0)) < 0.03 and abs(voxels[inside].mean() - 1.0) < 0.02
    image = np.asarray(integ.render_mean(scene, spp=4))
    assert np.all(np.isfinite(image)) and abs(image.mean() - 1.0) < 0.02


def test_hg_medium_through_the_plugin_keeps_le_in_every_direction_bin():
    # The same sphere with a Henyey-Greenstein medium (g = 0.5) and
    # media_phase_bins 2 (24 bins per voxel): Le in every bin.
    medium = {"type": "homogeneous", "sigma_t": 2.0, "albedo": 1.0, "phase": {"type": "hg", "g": 0.5}}
    scene = mi.load_dict(
        {
            "type": "scene",
            "walls": {
                "type": "sphere",
                "flip_normals": True,
                "bsdf": {"type": "diffuse", "reflectance": 0.0},
                "emitter": {"type": "area", "radiance": 1.0},
                "exterior": medium,
            },
            "sensor": {
                "type": "perspective",
                "fov": 90,
                "medium": medium,
                "film": {"type": "hdrfilm", "width": 8, "height": 8},
            },
        }
    )
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 256,
            "media_resolution": 6,
            "media_directions": 16,
            "media_phase_bins": 2,
            "burn_in": 30,
            "sampler": {"type": "independent"},
        }
    )
    integ.step(scene, 200)
    vol = integ.volume
    per_bin = integ.voxel_radiance(per_bin=True)
    assert per_bin.shape == (vol.count, 24, 3) and integ.voxel_radiance().shape == (vol.count, 3)
    ix, iy, iz = np.meshgrid(*[np.arange(n) for n in vol.resolution], indexing="ij")
    centres = vol.lo + (np.stack([a.ravel(order="F") for a in (ix, iy, iz)], axis=1) + 0.5) * vol.cell
    inside = np.linalg.norm(centres, axis=1) < 0.8
    assert np.max(np.abs(per_bin[inside] - 1.0)) < 0.04
    assert np.max(np.abs(integ.voxel_radiance()[inside] - 1.0)) < 0.01
    image = np.asarray(integ.render_mean(scene, spp=4))
    assert np.all(np.isfinite(image)) and abs(image.mean() - 1.0) < 0.02
    # Mitsuba's parser wraps the plugin's ValueError in a RuntimeError.
    with pytest.raises(RuntimeError, match="parameter 'media_phase_bins' must be an integer >= 1, got 0"):
        mi.load_dict({"type": "stochastic_iteration", "media_phase_bins": 0})


def test_medium_refuses_shooting():
    scene = mi.load_file(str(SCENES / "media_sphere.xml"))
    integ = mi.load_dict({"type": "stochastic_iteration", "strategy": "shooting"})
    with pytest.raises(ValueError, match="participating media"):
        integ.step(scene, 1)


# ------------------------------------------------------------ no reference cycle
def test_a_collected_scene_frees_its_integrator():
    # A scene loaded with its own <integrator type="stochastic_iteration"> holds the
    # integrator; the solve holds the scene only during calls, so dropping the scene
    # frees both (before, they held each other through Mitsuba's C++ objects, which
    # Python's collector cannot see: every scene a process loaded stayed).
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    integrator = scene.integrator()
    assert isinstance(integrator, StochasticIterationIntegrator)
    first = np.asarray(mi.render(scene, spp=1))
    second = np.asarray(mi.render(scene, spp=1))  # the same solve, a second step
    assert integrator.iterations == 2 and first.shape == second.shape
    alive = weakref.ref(integrator)
    del integrator, scene
    gc.collect()
    assert alive() is None


def test_a_scene_own_integrator_lends_its_operator_inside_in_scene():
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    integrator = scene.integrator()
    integrator.step(scene, 1)
    sampler = integrator.transport_sampler
    with pytest.raises(TransportError, match=r"in_scene\(scene\)"):
        integrator.operator.apply(integrator.iteration.current, sampler)
    with integrator.in_scene(scene):
        out = integrator.operator.apply(integrator.iteration.current, sampler)
    assert dr.width(out) == integrator.atlas.count
    assert integrator.prepared_for(scene) and integrator.scene is None  # held during calls only


# ------------------------------------------------------------ views of one round
def _plates_with_views(views: int, target=(0, 0, 0)):
    """The two plates seen by ``views`` sensors (from either side of the gap, looking at ``target``)."""
    scene = {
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
    }
    for k in range(views):
        scene[f"view{k}"] = {
            "type": "perspective",
            "to_world": mi.ScalarTransform4f().look_at(
                origin=[0.45 * (-1) ** k, 0.1 * k, 0.5], target=list(target), up=[0, 0, 1]
            ),
            "film": {"type": "hdrfilm", "width": 8, "height": 8},
        }
    return mi.load_dict(scene)


def test_the_views_of_one_round_share_its_step():
    # K sensors rendered with unchanged parameters take one step between them; a sensor
    # shown again starts a new round (one render, one step, as for a single view); a change
    # of the parameters starts one too.
    scene = _plates_with_views(3)
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 32, "lines": 16})
    for k in range(3):
        mi.render(scene, integrator=integ, sensor=k, spp=1)
    assert integ.iterations == 1
    mi.render(scene, integrator=integ, sensor=0, spp=1)
    mi.render(scene, integrator=integ, sensor=scene.sensors()[2], spp=1)  # a Sensor object: the same view as 2
    assert integ.iterations == 2
    mi.render(scene, integrator=integ, sensor=2, spp=1)
    assert integ.iterations == 3
    params = mi.traverse(scene)
    params["receiver.bsdf.reflectance.value"] = mi.Color3f(0.25)
    params.update()
    mi.render(scene, integrator=integ, sensor=1, spp=1)  # a view of the round, but new parameters
    assert integ.iterations == 1 and integ.iteration.kept == 1  # the mean restarted, one step taken


def test_the_views_of_one_round_share_the_adjoint_steps_and_agree_with_separate_solves():
    # Two views in one round: one primal solve, and each view's adjoint takes half of
    # adjoint_steps from its own warm start. Their summed gradient against the sum of two
    # separate solves (an integrator each, all the steps): measured over seeds 0-3 the two
    # agree within 1.4 % (each one's spread between seeds is 4 %); the views look at the
    # source, whose image depends on the receiver's reflectance through the transport only.
    key = "receiver.bsdf.reflectance.value"

    def plates():
        scene = _plates_with_views(2, target=(0, 0, 1))
        params = mi.traverse(scene)
        dr.enable_grad(params[key])
        params.update()
        return scene, params

    def integrator(seed):
        settings = {"patches": 64, "lines": 32, "adjoint_steps": 64, "render_steps": 64}
        return mi.load_dict({"type": "stochastic_iteration", **settings, "sampler": {"type": "pcg32", "seed": seed}})

    scene, params = plates()
    shared = integrator(0)
    loss = sum(dr.mean(mi.render(scene, params, integrator=shared, sensor=k, spp=16), axis=None) for k in (0, 1))
    dr.backward(loss)
    together = float(np.sum(dr.grad(params[key])))
    assert shared.iterations == 64 and len(shared.gradients.adjoint) == 2

    apart = 0.0
    for k in (0, 1):
        scene, params = plates()
        image = mi.render(scene, params, integrator=integrator(100 * (k + 1)), sensor=k, spp=16)
        dr.backward(dr.mean(image, axis=None))
        apart += float(np.sum(dr.grad(params[key])))
    assert together == pytest.approx(apart, rel=0.05)


def _views_round_gradient(views: int, adjoint_steps: int, render=None, spp: int = 4):
    """``(integrator, gradient)``: 6 optimiser rounds of ``views`` views of the plates (64 patches, 32^2 lines x 6,
    8 render steps a round, pcg32 seed 1), the summed image means' gradient for the receiver's reflectance
    averaged over the last 4. ``render(scene, params, integrator, r)`` gives a round's images (default: the
    plain loop of ``mi.render`` over the sensors at ``spp``, seed ``r``; a render of view 0 again begins the
    next round)."""
    key = "receiver.bsdf.reflectance.value"
    scene = _plates_with_views(views, target=(0, 0, 1))
    params = mi.traverse(scene)
    dr.enable_grad(params[key])
    params.update()
    settings = {"patches": 64, "lines": 32, "directions": 6, "adjoint_steps": adjoint_steps, "render_steps": 8}
    integ = mi.load_dict({"type": "stochastic_iteration", **settings, "sampler": {"type": "pcg32", "seed": 1}})
    grads = []
    for r in range(6):
        if render is None:
            images = [mi.render(scene, params, integrator=integ, sensor=k, spp=spp, seed=r) for k in range(views)]
        else:
            images = render(scene, params, integ, r)
        dr.backward(sum(dr.mean(image, axis=None) for image in images))
        grads.append(float(np.sum(dr.grad(params[key]))))
        dr.set_grad(params[key], 0.0)
    return integ, float(np.mean(grads[2:]))


def test_views_beyond_the_adjoint_steps_share_its_lines():
    # Four views and adjoint_steps 2: each view's adjoint takes one step of the same lines with
    # D' = 6 x 2 / 4 = 3 directions (the round's adjoint lines are those of 2 steps, whatever K).
    # Its summed gradient, averaged over the last 4 of 6 rounds, against the same with 8 adjoint steps
    # (2 whole steps a view) on the same primal: measured over seeds 0-5 the paired difference is
    # 0.10 % +- 0.25 % (each setting's spread between seeds 1.2 %); the tolerance is 2 %.
    views = 4
    shared, g_shared = _views_round_gradient(views, 2)
    share = shared.gradients.view_share()
    assert share[0] == 1 and share[1].bundles.directions == 3 and share[1].bundles.lines == 32
    assert all(it.steps == 6 for it in shared.gradients.adjoint.values()) and len(shared.gradients.adjoint) == views
    whole, g_whole = _views_round_gradient(views, 8)
    assert whole.gradients.view_share() == (2, whole.operator.bundles)
    assert g_shared == pytest.approx(g_whole, rel=0.02)


def test_render_views_one_pass_agrees_with_the_plain_loop():
    # render_views: the renders of a loop of mi.render over 4 views (the views' rays in one wavefront), one
    # derivative pass (one adjoint solve of the summed source, on one iterate: 2 steps a round of the whole
    # operator, where the loop's views take one step of 3 directions each). The summed gradient, averaged
    # over the last 4 of 6 rounds at 64 spp, against the plain loop's on the same integrator seed (the views
    # after the first have other camera samples): measured over seeds 0-9, the camera seeds varied with them,
    # the difference is +0.13 % +- 0.26 % (spread between seeds 0.81 %); the tolerance is 4 % (5 spreads).
    from si_mitsuba.transport.gradients.views import render_views

    views = 4
    plain, g_plain = _views_round_gradient(views, 2, spp=64)
    helper, g_helper = _views_round_gradient(
        views, 2, lambda scene, params, integ, r: render_views(scene, params, integrator=integ, spp=64, seed=r)
    )
    assert helper.iterations == plain.iterations == 6 * 8  # a round of 8 steps an iteration, the views sharing it
    (iterate,) = helper.gradients.adjoint.values()  # the views' one iterate, 2 steps a round
    assert iterate.steps == 12 and len(plain.gradients.adjoint) == views
    assert g_helper == pytest.approx(g_plain, rel=0.04)


def test_render_views_is_the_plain_loop_for_another_integrator_and_refuses_bad_arguments():
    from si_mitsuba.transport.gradients.views import render_views

    scene = _plates_with_views(2, target=(0, 0, 1))
    path = mi.load_dict({"type": "path", "max_depth": -1})
    images = render_views(scene, integrator=path, spp=4, seed=3)
    assert len(images) == 2
    for k, image in enumerate(images):
        # the same render: equal but for the last bit of a pixel, the film's parallel sums' order
        again = np.asarray(mi.render(scene, integrator=path, sensor=k, spp=4, seed=3))
        np.testing.assert_allclose(np.asarray(image), again, rtol=1e-5, atol=0)
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 32, "lines": 16})
    with pytest.raises(ParameterError, match="seed_grad"):
        render_views(scene, integrator=integ, seed=5, seed_grad=5)
    with pytest.raises(ParameterError, match="no sensor 2"):
        render_views(scene, sensors=[0, 2], integrator=integ)
    with pytest.raises(ParameterError, match="'params'"):
        render_views(scene, {}, integrator=integ)


def test_render_views_forward_mode_solves_the_tangent_once_for_the_views():
    # dr.forward through render_views: one tangent solve (adjoint_steps steps) for the 3 views, then their
    # displays in one wavefront. The first view's derivative is the plain loop's to rounding (the same
    # transport draws, the same camera lanes). Each later view's is that of the same view rendered alone
    # from the same transport draws (the same tangent) but for its camera samples (other lanes of the
    # wavefront): at 256 spp measured over seeds 0-7 the means' ratios are 1.001 +- 0.006 and 1.001 +- 0.008
    # (spread between seeds); the tolerance is 4 % (5 of those spreads).
    from si_mitsuba.transport.gradients.views import render_views

    key = "receiver.bsdf.reflectance.value"

    def run(sensors, spp=4):
        scene = _plates_with_views(3, target=(0, 0, 1))
        params = mi.traverse(scene)
        dr.enable_grad(params[key])
        params.update()
        settings = {"patches": 64, "lines": 32, "adjoint_steps": 4, "render_steps": 8}
        integ = mi.load_dict({"type": "stochastic_iteration", **settings, "sampler": {"type": "pcg32", "seed": 1}})
        if sensors is None:
            images = [mi.render(scene, params, integrator=integ, sensor=k, spp=spp, seed=2) for k in range(3)]
        else:
            images = render_views(scene, params, sensors, integrator=integ, spp=spp, seed=2)
        dr.forward(params[key])
        return integ, [np.asarray(dr.grad(image), np.float64) for image in images]

    _, plain = run(None)
    helper, ours = run([0, 1, 2])
    assert helper.gradients.tangent.steps == 4
    assert np.allclose(ours[0], plain[0], rtol=1e-5, atol=1e-7) and ours[0].mean() > 0.05
    _, ours = run([0, 1, 2], spp=256)
    for k in (1, 2):
        _, (alone,) = run([k], spp=256)
        assert ours[k].mean() == pytest.approx(alone.mean(), rel=0.04) and alone.mean() > 0.05
