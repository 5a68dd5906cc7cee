"""The gradient of a loss nonlinear in the image (an MSE) is unbiased: the
derivative pass reads the gradient chain, independent of the mean that made
the image (si_mitsuba.transport.gradients.adjoint, module docstring). At the loss's
optimum, with one primal iterate per call (an optimiser's setting: every
call warm-starts the mean), the old estimator (``w`` from the image's own
mean) is off the exact derivative of the discrete system by the
covariance of ``g`` and ``w``; the new one is not."""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.study.patch_adjoint import patch_derivatives
from si_mitsuba.study.patch_solve import FormFactors, form_factors, solve_patch_system
from si_mitsuba.transport.gradients.adjoint import reflected_weight

SCENES = Path(__file__).resolve().parents[1] / "scenes"
KEYS = ("red.reflectance.value", "green.reflectance.value", "white.reflectance.value")
# Many patches and few lines (a noisy iterate), where the covariance is large against the gradient's noise.
CALLS = 600
PATCHES, LINES, ADJOINT_STEPS = 2048, 16, 16


def _rows(c):
    return np.asarray(c, np.float64).T.copy()


def _key_sums(atlas, per_patch):
    """Per key (the BSDF whose patches it owns), the patches' sum: ``(3 keys, 3 channels)``."""
    names = {
        "red.reflectance.value": ("red-wall",),
        "green.reflectance.value": ("green-wall",),
        "white.reflectance.value": ("'white'", "light"),
    }
    out = []
    for key in KEYS:
        m = np.zeros(atlas.count, bool)
        for rec in atlas.shapes:
            if any(n in rec.name for n in names[key]):
                m[rec.first : rec.first + rec.total] = True
        out.append(per_patch[m].sum(axis=0))
    return np.array(out)


def test_mse_gradient_has_no_covariance_bias():
    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=16, resy=16)
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": PATCHES,
            "lines": LINES,
            "directions": 6,
            "offset": "jitter",
            "start": "ambient",
            "burn_in": "auto",
            "adjoint_steps": ADJOINT_STEPS,
            # one primal iterate per call, the lines alone (set: the optimisation pace would pick its own steps)
            "render_steps": 1,
            "emitter_shot": False,
            # The image is the solution itself (the piecewise-constant display), so the exact derivative of
            # the discrete system is the whole derivative; nee adds its own term by AD (tests/test_display.py).
            "display": "patch",
            "sampler": {"type": "pcg32", "seed": 0},
        }
    )
    params = mi.traverse(scene)
    integ.step(scene, 1000)
    # The target: the image of the (nearly converged) mean, so the loss is at its optimum and the exact
    # gradient small against what the covariance adds.
    target = mi.TensorXf(np.asarray(integ.render_mean(scene, spp=4)))
    new, old, sources = [], [], []
    for call in range(CALLS):
        for key in KEYS:
            # Assigned anew (the same value, new variables made from the host's copy, as an optimiser's step
            # makes new ones): the mean restarts from the current iterate. (With `dr.detach` + `dr.enable_grad`
            # the change watch, whose mark inside mi.render held no AD variables, saw the first call's change
            # only, and the mean ran on over the others: tests/test_live.py, fixed.)
            params[key] = type(params[key])(np.asarray(params[key], np.float64).ravel().tolist())
            dr.enable_grad(params[key])
        params.update()
        image = mi.render(scene, params, integrator=integ, spp=4, seed=call)
        assert integ.iteration.iterations == 1  # the mean restarted: one primal iterate per call
        dr.backward(dr.mean(dr.square(image - target), axis=None))
        atlas, grads = integ.atlas, integ.gradients
        mu = _rows(grads.last_adjoint)
        w_image, _ = reflected_weight(integ.iteration.mean32(), atlas.emission, atlas.rho, None)
        new.append([np.asarray(dr.grad(params[key]), np.float64).ravel() for key in KEYS])
        old.append(_key_sums(atlas, mu * _rows(w_image)))
        sources.append(_rows(grads.last_gradient_source))
    atlas = integ.atlas
    rho, emission = _rows(atlas.rho), _rows(atlas.emission)
    F = FormFactors.pooled(*(form_factors(scene, atlas, 4096, seed=(7, r)) for r in range(2)))
    L, _ = solve_patch_system(F, rho, emission, bound=False)
    # patch_derivatives is linear in g: the exact derivative for the calls' mean source.
    exact = _key_sums(atlas, patch_derivatives(F, rho, L, np.mean(sources, axis=0))[0])

    def totals(estimates):
        """Per call, the sum over keys and channels (the covariance has one sign: it adds up)."""
        return np.asarray(estimates).reshape(CALLS, -1).sum(axis=1)

    new, old = totals(new), totals(old)
    se_new = new.std() / np.sqrt(CALLS)  # the standard error of the new estimator's mean
    tolerance = 2.5 * se_new
    # Measured (seed 0, 600 calls, every call a restarted mean), in units of se_new: new +0.49 off the exact
    # derivative, old +69.9; paired (old - new per call) 24.6 of its own standard errors. (Before the calls made
    # new variables, the mean ran on over some calls: old +4.46, and a new test module's mere collection, which
    # moved the garbage collector's timing, took the paired difference below 3.)
    assert abs(new.mean() - exact.sum()) < tolerance, (new.mean(), exact.sum(), se_new)
    assert old.mean() - exact.sum() > tolerance, (old.mean(), exact.sum(), se_new)
    paired = old - new
    assert paired.mean() > 3.0 * paired.std() / np.sqrt(CALLS), (paired.mean(), paired.std())
