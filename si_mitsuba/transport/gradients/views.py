"""Several views of one optimiser iteration in one derivative pass
(docs/design.md section 5.13, "Views of one round").

:func:`render_views` renders the sensors ``sensors`` of ``scene`` as a loop
of ``mi.render(scene, params, sensor=k)`` does (the views of one round share
its primal steps: ``Solve.render_steps``) and returns the images, attached
to the scene parameters as ``mi.render``'s are. What differs is that the
views are one wavefront (:mod:`~si_mitsuba.transport.display.wavefront`:
the display traced once for all of them, in the primal images and in the
derivative pass), and that the reverse pass is one node for all the views,
so one pass
(:meth:`~si_mitsuba.transport.gradients.adjoint.Gradients.backward_views`)
runs the views' display on the gradient chain's mean (each view's image
traversed for its part of the summed source ``g = sum_k J_k^T grad_k`` on
the patches), then one adjoint solve of ``g`` (the round's ``adjoint_steps``
steps of the whole operator) and one second pass, where a plain loop's
passes take a view's share of the adjoint lines each, with a step's fixed
kernels, a display, a second pass and its traversal a view. By linearity
the two have the same expectation (the sum of the views' adjoints is the
adjoint of the summed source); the helper's iterate is the views' one
(keyed by the tuple of sensors), warm-started from its last solution as a
view's is. The first view's camera samples are the loop's; the others'
are other lanes of the wavefront's sampler. The pass evaluates the
materials with their derivatives for itself and its last traversal clears
every edge it recorded (none is kept across passes, as the plain loop's
rounds keep them).

Usage::

    for it in range(iterations):
        images = render_views(scene, params, integrator=integrator, spp=4, seed=it, seed_grad=10_000 + it)
        loss = sum(dr.mean(dr.square(image - ref)) for image, ref in zip(images, refs))
        dr.backward(loss)
        opt.step()
        params.update(opt)

For an integrator other than ``stochastic_iteration`` (``prb``) it is the
plain loop of ``mi.render`` calls, so one study's code serves both.
What it leaves out: an image whose gradient is never read still has its
display run in the pass (its adjoint is zero). Forward mode solves the
tangent once for all the views, then runs the views' display once.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ...errors import ParameterError
from ..display.wavefront import view_images
from ..lines import SceneLink
from .surface import bound_solve

__all__ = ["render_views"]


def render_views(
    scene: mi.Scene,
    params=None,
    sensors=None,
    integrator=None,
    seed: int = 0,
    seed_grad: int = 0,
    spp: int = 0,
    spp_grad: int = 0,
) -> list:
    """The images of ``sensors`` (indices or Sensors; default: every sensor
    of the scene) of ``scene`` under ``integrator`` (default: the scene's),
    differentiable with respect to ``params`` (``mi.traverse(scene)``) as
    ``mi.render``'s images are, every view with the same ``seed``,
    ``seed_grad`` and ``spp`` as ``mi.render`` takes them (module
    docstring)."""
    if params is not None and not isinstance(params, mi.SceneParameters):
        raise ParameterError(
            f"render_views: parameter 'params' must be mi.traverse(scene), got {type(params).__name__}"
        )
    integrator = scene.integrator() if integrator is None else integrator
    if integrator is None:
        raise ParameterError("render_views: the scene has no integrator; pass integrator=mi.load_dict({...})")
    count = len(scene.sensors())
    sensors = list(range(count)) if sensors is None else list(sensors)
    if not sensors:
        raise ParameterError("render_views: parameter 'sensors' is empty; name at least one sensor")
    for s in sensors:
        if isinstance(s, int) and not 0 <= s < count:
            raise ParameterError(f"render_views: parameter 'sensors': no sensor {s} (the scene has {count})")
    sensors = [SceneLink.sensor(scene, s) for s in sensors]
    if not hasattr(integrator, "in_scene") or not hasattr(integrator, "solve"):  # prb and the like: the plain loop
        return [
            mi.render(
                scene,
                params,
                sensor=s,
                integrator=integrator,
                seed=seed,
                seed_grad=seed_grad,
                spp=spp,
                spp_grad=spp_grad,
            )
            for s in sensors
        ]
    if seed_grad == 0:
        seed_grad = mi.sample_tea_32(seed, 1)[0]
    elif seed_grad == seed:
        raise ParameterError(
            "render_views: parameter 'seed_grad' equals 'seed'; the derivative pass's samples must be "
            "independent of the images' for an unbiased gradient (leave it 0 or give another value)"
        )
    spp_grad = spp if spp_grad == 0 else spp_grad
    return dr.custom(
        _ViewsOp, integrator, scene, sensors, dict(params or {}), params, (seed, seed_grad), (spp, spp_grad)
    )


class _ViewsOp(dr.CustomOp):
    """:func:`render_views`'s node in the AD graph: the images, and the two
    derivative passes through the solve's
    :class:`~si_mitsuba.transport.gradients.adjoint.Gradients`."""

    def eval(self, integrator, scene, sensors, _, params, seed, spp):
        # `_`: the parameters as a detached dict (their gradients connect this node); `params` attached.
        self.integrator, self.scene, self.sensors, self.params = integrator, scene, sensors, params
        self.seed, self.spp = seed, spp
        with dr.suspend_grad(), integrator.in_scene(scene):
            solve = integrator.solve
            for sensor in sensors:  # as a loop of mi.render: the round's first view takes its steps
                solve.step(solve.render_steps(sensor, spp[0]))

            def radiance(ray, sampler, active):
                return solve.radiance(scene, ray, sampler, active)

            return view_images(integrator, scene, sensors, seed[0], spp[0], radiance, record=False)

    def backward(self):
        bound, solve = bound_solve(self.integrator, self.scene)
        with bound:
            gradients = solve.gradients_for(self.scene)
            gradients.backward_views(
                self.integrator, self.scene, self.grad_out(), self.sensors, self.seed[1], self.spp[1]
            )

    def forward(self):
        bound, solve = bound_solve(self.integrator, self.scene)
        with bound:
            gradients = solve.gradients_for(self.scene)
            self.set_grad_out(
                gradients.forward_views(self.integrator, self.scene, self.sensors, *self.seed[1:], self.spp[1])
            )

    def name(self):
        return "RenderViewsOp"
