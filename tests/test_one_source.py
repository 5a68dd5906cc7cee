"""A lamp's gradient without the adjoint iteration (si_mitsuba.transport.gradients.one_source):
where the differentiated parameters only scale the scene's one source of light, the reverse pass's term
is ``(g . L) / sum(Le)`` per channel and the tangent ``L dLe / Le``, from the gradient chain's mean,
which goes on scaled across an optimiser's changes of the lamp (as the primal mean does). Against the
direct patch solve's central differences (the closed furnace's closed form and forward against reverse
mode: tests/test_surface.py); which scenes have one source; the chain carried; the materials refreshed
shape by shape."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba import surface_radiance
from si_mitsuba.study.patch_solve import FormFactors, form_factors, solve_patch_system
from si_mitsuba.transport.gradients.one_source import one_source

SCENES = Path(__file__).resolve().parents[1] / "scenes"
LAMP = "light.emitter.radiance.value"


def _integrator(**kw):
    return mi.load_dict(
        {"type": "stochastic_iteration", "patches": 64, "lines": 64, "directions": 6, "offset": "jitter", **kw}
    )


def _rows(c):
    return np.asarray(c, np.float64).T.copy()


# ------------------------------------------------------------ exact answers
def test_lamp_gradient_matches_central_differences():
    # The Cornell box's lamp alone differentiated, with the first shot of area lights; the floor's MSE
    # against 0.3. Over transport seeds 0-3 the gradient lies +0.2 .. +2.2 % from the central difference of
    # the direct patch solve (an offset of the line transport against ray-cast form factors; the adjoint's
    # is -0.3 .. +3.4 %, tests/test_surface.py): 4 % is the offset and 4 spreads (0.2 %), rounded up.
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16, optimize=False)
    integ = _integrator(emitter_shot=True, sampler={"type": "pcg32", "seed": 0})
    params = mi.traverse(scene)
    dr.enable_grad(params[LAMP])
    params.update()
    integ.step(scene, 999)
    floor = surface_radiance(scene, params, ["floor"], integrator=integ)
    dr.backward(dr.sum(floor.area * dr.square(floor.radiance - 0.3), axis=None))
    grad = np.asarray(dr.grad(params[LAMP]), np.float64).ravel()
    assert integ.gradients.adjoint == {}
    atlas = integ.atlas
    F = FormFactors.pooled(*(form_factors(scene, atlas, 16384, seed=(7, r)) for r in range(2)))
    rho, emission = _rows(atlas.rho), _rows(atlas.emission)
    patches = np.asarray(floor.patches)
    area = atlas.area64[patches, None]
    lamp = np.zeros(atlas.count, bool)
    for rec in atlas.shapes:
        if rec.name == "light":
            lamp[rec.first : rec.first + rec.total] = True
    fd, h = np.zeros(3), 1e-3
    for c in range(3):
        values = []
        for sign in (1.0, -1.0):
            e = emission.copy()
            e[lamp, c] += sign * h
            L, _ = solve_patch_system(F, rho, e, bound=False)
            values.append(float(np.sum(area * (L[patches] - 0.3) ** 2)))
        fd[c] = (values[0] - values[1]) / (2 * h)
    assert np.all(np.abs(grad / fd - 1) < 0.04), (grad, fd)


# ------------------------------------------------------------ which scenes have one source
def _room(**lamps):
    """A floor under the lamps of ``lamps`` (name: emitter dict), seen by nothing."""
    scene = {
        "type": "scene",
        "floor": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}},
    }
    for n, (name, emitter) in enumerate(lamps.items()):
        scene[name] = {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().translate([0, 0, 1 + n]).scale(0.2)
            @ mi.ScalarTransform4f().rotate([1, 0, 0], 180),
            "emitter": emitter,
        }
    return mi.load_dict(scene)


def _area(value):
    return {"type": "area", "radiance": {"type": "rgb", "value": value}}


def _le(scene):
    integ = _integrator()
    integ.step(scene, 1)
    return integ.atlas.emission_area


def test_which_scenes_have_one_source():
    one = _room(lamp=_area([4.0, 3.0, 2.0]))
    assert one_source(one, _le(one))
    two = _room(a=_area([4.0, 3.0, 2.0]), b=_area([4.0, 3.0, 2.0]))
    assert not one_source(two, _le(two))  # two lamps: one of them may change alone
    black = _room(lamp=_area([4.0, 3.0, 0.0]))
    assert not one_source(black, _le(black))  # L_b = 0 says nothing of dL_b / dLe_b
    texels = np.linspace(1.0, 2.0, 4 * 4 * 3, dtype=np.float32).reshape(4, 4, 3)
    textured = _room(lamp={"type": "area", "radiance": {"type": "bitmap", "bitmap": mi.Bitmap(texels)}})
    assert not one_source(textured, _le(textured))  # its texels change parts of the lamp
    sky = mi.load_dict(
        {
            "type": "scene",
            "floor": {"type": "rectangle"},
            "lamp": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).rotate([1, 0, 0], 180),
                "emitter": _area(1.0),
            },
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.1}},
        }
    )
    assert not one_source(sky, _le(sky))  # the environment is a second source


# ------------------------------------------------------------ the gradient chain carried
def test_the_gradient_chain_goes_on_scaled_with_the_lamp():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16, optimize=False)
    integ = _integrator(emitter_shot=True, render_steps=2)
    params = mi.traverse(scene)
    dr.enable_grad(params[LAMP])
    params.update()
    floor = surface_radiance(scene, params, ["floor"], integrator=integ)
    dr.backward(dr.sum(floor.area * floor.radiance, axis=None))
    grads = integ.gradients
    before, chain = _rows(grads.chain_mean()), grads.chain
    scale = np.array([2.0, 1.0, 0.5])
    lamp = np.asarray(params[LAMP], np.float64).ravel()
    params[LAMP] = mi.Color3f(*(float(v) for v in lamp * scale))
    dr.enable_grad(params[LAMP])
    params.update()
    integ.prepare(scene)  # follows the change: the primal mean goes on scaled, no step taken
    after = _rows(grads.chain_mean())
    assert grads.chain is not chain and grads.chain.iterations == chain.iterations == 2
    assert np.allclose(after, before * scale, rtol=1e-6, atol=1e-7)
    # A change of a reflectance restarts both means (from a warm start).
    params["red.reflectance.value"] = mi.Color3f(0.5, 0.1, 0.1)
    params.update()
    integ.prepare(scene)
    grads.chain_mean()
    assert integ.iteration.iterations == 0 and grads.chain.iterations == 0


# ------------------------------------------------------------ the materials refreshed shape by shape
def _rho_le(integ):
    return _rows(integ.atlas.rho), _rows(integ.atlas.emission_area)


def test_a_shared_texture_refreshes_every_shape_that_reads_it():
    tex = mi.load_dict({"type": "rgb", "value": [0.2, 0.4, 0.6]})
    scene = mi.load_dict(
        {
            "type": "scene",
            "a": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": tex}},
            "b": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).rotate([1, 0, 0], 180),
                "bsdf": {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": tex}},
            },
            "lamp": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 0.5]).scale(0.1),
                "emitter": _area(5.0),
            },
        }
    )
    integ = _integrator()
    integ.step(scene, 1)
    params = mi.traverse(scene)
    # the shared texture, listed once (under the last shape that reads it)
    (key,) = [k for k in params.keys() if k.endswith("reflectance.value") and not k.startswith("lamp")]
    params[key] = mi.Color3f(0.7, 0.5, 0.3)
    params.update()
    integ.step(scene, 1)
    rho, _ = _rho_le(integ)
    for rec in integ.atlas.shapes:
        if rec.name in ("a", "b"):
            assert np.allclose(rho[rec.first : rec.first + rec.total], [0.7, 0.5, 0.3], atol=1e-6), rec.name


def test_a_shape_by_shape_refresh_equals_a_whole_one():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16, optimize=False)
    integ = _integrator()
    integ.step(scene, 1)
    params = mi.traverse(scene)
    params[LAMP] = mi.Color3f(10.0, 8.0, 6.0)
    params["red.reflectance.value"] = mi.Color3f(0.4, 0.2, 0.1)
    params.update()
    integ.step(scene, 1)
    fresh = _integrator()
    fresh.step(scene, 1)
    for got, want in zip(_rho_le(integ), _rho_le(fresh)):
        assert np.array_equal(got, want)
