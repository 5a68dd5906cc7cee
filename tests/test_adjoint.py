"""Gradients by the adjoint iteration (si_mitsuba.transport.gradients.adjoint) against
the exact derivative of the discrete patch system (si_mitsuba.study.patch_adjoint),
that derivative against finite differences, forward against reverse mode,
the closed furnace's closed form, and the refusals."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import GeneratorError, ParameterError, TransportError
from si_mitsuba.study.patch_adjoint import adjoint_solution, finite_difference, patch_derivatives
from si_mitsuba.study.patch_solve import FormFactors, form_factors, solve_patch_system

SCENES = Path(__file__).resolve().parents[1] / "scenes"
KEYS = {
    "red.reflectance.value": "red-wall",
    "green.reflectance.value": "green-wall",
    "white.reflectance.value": "white",
    "light.emitter.radiance.value": "light",
}
# Primal steps, and adjoint steps of the one backward pass. Measured (transport seeds 0-3, form-factor
# seeds apart): the largest error of a key's gradient against the exact derivative is about 1 % at 4000
# steps (1.9 % at 2000): the noise of both means and of the reference's form factors, and about half a
# percent on the white mesh from the line operator's transport against the ray-cast form factors.
STEPS = 4000
RAYS = 65536  # form-factor rays per patch and replica (two replicas pooled)


def _cornell():
    return mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16)


def _integrator(**kw):
    # Every setting the measured tolerances depend on is pinned (not left to the defaults).
    return mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 128,
            "lines": 64,
            "directions": 6,
            "offset": "jitter",
            "start": "ambient",
            "burn_in": "auto",
            **kw,
        }
    )


def _mask(atlas, name):
    """The patches of the shapes whose name contains ``name``."""
    m = np.zeros(atlas.count, bool)
    for rec in atlas.shapes:
        if name in rec.name:
            m[rec.first : rec.first + rec.total] = True
    return m


def _rows(c):
    return np.asarray(c, np.float64).T.copy()


@pytest.fixture(scope="module")
def cornell():
    """One reverse pass on the Cornell box (every key of KEYS with gradients,
    loss: the image's mean) and the exact derivative for the same g."""
    scene = _cornell()
    # The exact reference differentiates through the solution alone (g = dl/dL): the patch display, whose
    # own dependence on the parameters cancels (exact emission at the hit less the patch's), not nee's
    # (the visible point's BSDF and the emitters' direct light, by AD: test_display checks it).
    integ = _integrator(adjoint_steps=STEPS, display="patch")
    params = mi.traverse(scene)
    for key in KEYS:
        dr.enable_grad(params[key])
    params.update()
    integ.step(scene, STEPS - 1)
    image = mi.render(scene, params, integrator=integ, spp=4)  # the last primal step
    dr.backward(dr.mean(image, axis=None))
    grads = {key: np.asarray(dr.grad(params[key]), np.float64).ravel() for key in KEYS}
    atlas = integ.atlas
    g = _rows(integ.gradients.last_gradient_source)
    rho, emission = _rows(atlas.rho), _rows(atlas.emission)
    F = FormFactors.pooled(*(form_factors(scene, atlas, RAYS, seed=(7, r)) for r in range(2)))
    L, _ = solve_patch_system(F, rho, emission, bound=False)
    d_rho, d_le = patch_derivatives(F, rho, L, g)
    return dict(
        integ=integ,
        atlas=atlas,
        grads=grads,
        g=g,
        F=F,
        rho=rho,
        emission=emission,
        L=L,
        d_rho=d_rho,
        d_le=d_le,
        mu=_rows(integ.gradients.last_adjoint),
    )


# ------------------------------------------------------------ against the exact derivative
@pytest.mark.parametrize("key", list(KEYS))
def test_stochastic_adjoint_matches_the_exact_derivative(cornell, key):
    exact = (cornell["d_le"] if "emitter" in key else cornell["d_rho"])[_mask(cornell["atlas"], KEYS[key])]
    exact = exact.sum(axis=0)
    assert np.all(np.abs(cornell["grads"][key] / exact - 1) < 0.02), (cornell["grads"][key], exact)


def test_adjoint_iterate_matches_the_exact_adjoint(cornell):
    # mu itself, area-weighted relative L1 over the patches.
    mu, exact = cornell["mu"], adjoint_solution(cornell["F"], cornell["rho"], cornell["g"])
    A = cornell["atlas"].area64[:, None]
    assert float(np.sum(A * np.abs(mu - exact)) / np.sum(A * np.abs(exact))) < 0.02


def test_exact_derivative_matches_finite_differences(cornell):
    F, rho, emission, g, atlas = cornell["F"], cornell["rho"], cornell["emission"], cornell["g"], cornell["atlas"]
    L, _ = solve_patch_system(F, rho, emission, bound=False)
    d_rho, d_le = patch_derivatives(F, rho, L, g)
    for name in ("red-wall", "white"):
        m = _mask(atlas, name)
        fd = finite_difference(F, rho, emission, g, m, h=1e-4, which="rho")
        assert np.allclose(d_rho[m].sum(axis=0), fd, rtol=1e-4, atol=0)
    m = _mask(atlas, "light")
    fd = finite_difference(F, rho, emission, g, m, h=1e-3, which="le")
    assert np.allclose(d_le[m].sum(axis=0), fd, rtol=1e-4, atol=0)


# ------------------------------------------------------------ forward against reverse
def test_forward_mode_agrees_with_reverse_mode():
    # The dot-product test: <w, dI(v)> (forward, tangent iteration) equals
    # <v, dl/dtheta> (reverse, adjoint iteration) for l = <w, I>.
    # Both passes share the primal mean (and so w); they differ by the noise of
    # the tangent and adjoint means: measured 0.03-0.15 % (seeds 0-2) at 1000 steps.
    scene = _cornell()
    integ = _integrator(adjoint_steps=1000)
    params = mi.traverse(scene)
    key = "red.reflectance.value"
    dr.enable_grad(params[key])
    params.update()
    integ.step(scene, 200)
    v = mi.Color3f(0.3, -0.5, 0.8)
    dr.set_grad(params[key], v)
    tangent = np.asarray(integ.render_forward(scene, params, spp=4))
    weights = np.linspace(0.5, 1.5, tangent.size).reshape(tangent.shape)
    forward = float(np.sum(weights * tangent))
    dr.set_grad(params[key], 0.0)
    integ.render_backward(scene, params, mi.TensorXf(weights.astype(np.float32)), spp=4)
    reverse = float(np.dot(np.asarray(dr.grad(params[key])).ravel(), np.array([0.3, -0.5, 0.8])))
    assert forward == pytest.approx(reverse, rel=0.01)


# ------------------------------------------------------------ the closed furnace
@pytest.mark.parametrize("rho,display", [(0.5, "patch"), (0.8, "patch"), (0.8, "gather"), (0.5, "nee"), (0.8, "nee")])
def test_closed_furnace_gradient(rho, display):
    # L = Le / (1 - rho) everywhere, and the image's mean is L: dl/drho = Le / (1 - rho)^2,
    # a third of it per channel of the reflectance (the mean is over channels too). With
    # gather the image is Le + rho L(gathered): d/drho = L + rho dL/drho, the same number,
    # part of it now through the display's own AD. nee shows Le + rho Le (direct, by AD
    # through the BSDF) + rho (L - Le) (indirect) = L: the same number again.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=str(rho))
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 96,
            "lines": 32,
            "adjoint_steps": 400,
            "directions": 6,
            "display": display,
        }
    )
    assert integ.display == display
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith("reflectance.value")][0]
    dr.enable_grad(params[key])
    params.update()
    integ.step(scene, 99)
    image = mi.render(scene, params, integrator=integ, spp=4)
    dr.backward(dr.mean(image, axis=None))
    grad = np.asarray(dr.grad(params[key])).ravel()
    assert np.allclose(grad, 1.0 / (1 - rho) ** 2 / 3, rtol=0.02)


# ------------------------------------------------------------ refusals
@pytest.mark.parametrize(
    "key,settings,error,match",
    [
        # geometry has no adjoint: refused by the parameter's name
        ("light.to_world", {}, ParameterError, "light.to_world"),
        # shooting's transpose is not the same walk: refused by the strategy's name
        ("red.reflectance.value", {"strategy": "shooting"}, TransportError, "shooting"),
        # pi_powers has 50000 exact values; the gradient chain starts at GRADIENT_STREAM = 2^20
        (
            "red.reflectance.value",
            {"sampler": {"type": "pi_powers"}},
            GeneratorError,
            "independent primal chain.*1048576.*PI_POWERS_MAX = 50000",
        ),
    ],
    ids=["geometry", "shooting", "finite_sequence"],
)
def test_gradients_are_refused_saying_why(key, settings, error, match):
    scene = _cornell()
    integ = _integrator(**settings)
    params = mi.traverse(scene)
    dr.enable_grad(params[key])
    params.update()
    image = mi.render(scene, params, integrator=integ, spp=1)
    with pytest.raises(error, match=match):
        dr.backward(dr.mean(image, axis=None))


# ------------------------------------------------------------ textures
def _plate(reflectance):
    return mi.load_dict(
        {
            "type": "scene",
            "plate": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": reflectance}},
            "back": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 1.5]).rotate([1, 0, 0], 180),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
            "sensor": {
                "type": "perspective",
                "to_world": mi.ScalarTransform4f().look_at([0, 0, 1.2], [0, 0, 0], [0, 1, 0]),
                "film": {"type": "hdrfilm", "width": 8, "height": 8},
            },
        }
    )


def test_bitmap_texels_receive_the_patch_average_gradient():
    # A bitmap of one value and the uniform rgb of that value give the same
    # patches and the same iterations (same seeds): the texels' gradients,
    # each weighted by its share of the patches' averages, sum to the
    # uniform reflectance's gradient.
    grads = []
    for reflectance in (
        {"type": "bitmap", "bitmap": mi.Bitmap(np.full((4, 4, 3), 0.25, np.float32)), "raw": True},
        {"type": "rgb", "value": 0.25},
    ):
        scene = _plate(reflectance)
        integ = _integrator(patches=64, lines=32, adjoint_steps=64)
        params = mi.traverse(scene)
        key = "plate.bsdf.reflectance." + ("data" if reflectance["type"] == "bitmap" else "value")
        dr.enable_grad(params[key])
        params.update()
        integ.step(scene, 49)
        image = mi.render(scene, params, integrator=integ, spp=4)
        dr.backward(dr.mean(image, axis=None))
        grads.append(np.asarray(dr.grad(params[key]), np.float64).reshape(-1, 3))
    texels, uniform = grads
    assert texels.shape == (16, 3) and np.all(texels > 0)
    assert np.allclose(texels.sum(axis=0), uniform.ravel(), rtol=1e-3)


# ------------------------------------------------------------ a black reflectance
def _plates_with(key, value):
    """The two plates with ``key`` set to the grey ``value``, and their parameters."""
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
    params = mi.traverse(scene)
    params[key] = mi.Color3f(value)
    params.update()
    return scene, params


@pytest.mark.parametrize(
    "key,display",
    [
        # the receiver black: its layer (black, emitting nothing) was left out of the atlas
        ("grey.reflectance.value", "nee"),
        ("grey.reflectance.value", "patch"),
        # the source black (it emits, so it has patches): nee's BSDF sample of zero weight was skipped
        ("black.reflectance.value", "nee"),
    ],
)
def test_gradient_at_a_black_reflectance(key, display):
    # d(image mean)/d(rho) at rho = 0 against central differences of path (max_depth -1) around
    # rho = h, same seeds (the image is nearly linear in either plate's rho: the other plate is
    # black or grey 0.5 at form factor 0.2). Measured over seeds 0-3: ours within 5 % (nee) and
    # 6 % (patch) of the difference, which varies by 0.1 % between path's seeds; before the fix
    # the gradient was 11x too small (source, nee) or zero (receiver, patch).
    h = 0.02
    reference = []
    for value in (2 * h, 0.0):
        scene, _ = _plates_with(key, value)
        image = mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=1024, seed=1)
        reference.append(float(np.asarray(image).mean()))
    expected = (reference[0] - reference[1]) / (2 * h)
    scene, params = _plates_with(key, 0.0)
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 256,
            "lines": 64,
            "adjoint_steps": 32,
            "render_steps": 64,
            "display": display,
            "sampler": {"type": "pcg32", "seed": 1},
        }
    )
    dr.enable_grad(params[key])
    params.update()
    image = mi.render(scene, params, integrator=integ, spp=16, seed=1)
    dr.backward(dr.mean(image, axis=None))
    # (the mean is over the three channels too: the derivative of an equal change of all three is the sum)
    assert float(np.sum(dr.grad(params[key]))) == pytest.approx(expected, rel=0.1)
