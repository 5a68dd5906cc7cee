"""Objectives on surfaces: the patch radiance of named shapes as a
differentiable Dr.Jit array (docs/design.md section 5.13, "Objectives on
surfaces").

:func:`surface_radiance` returns the mean radiance ``Lbar_i`` of every
patch of the named shapes, attached to the scene parameters as
``mi.render`` attaches an image: a loss computed from it is differentiated
by ``dr.backward`` (or ``dr.forward``) through the adjoint (tangent)
iteration of the fixed point ``L = b + T L`` with the loss gradient on the
patches as its source, ``g = dl/dL`` (zero on the patches of other shapes):

    mu = g + T^T mu,     dl/dtheta = mu^T (dLe/dtheta + drho/dtheta w),

exactly the second half of an image's reverse pass (``adjoint.py``), with
no camera and no display in it. Lighting design is the use: the radiance
a floor reflects (its irradiance is ``pi (L - Le) / rho``), or its spread
over a work surface, as a loss of the lamps' radiance and the walls'
reflectance.

A call is one view of the optimiser iteration's round (``Solve.render_steps``):
the first call after ``params.update()`` takes the ``render_steps`` primal
steps; another surface or camera view of the same round shares them, and
the adjoint steps are shared among the round's views as for images. The
returned values are of the primal mean; the derivative pass reads the
gradient chain for ``w`` (``adjoint.py``: no covariance bias for a loss
whose gradient is affine in ``L``, an MSE among them), and each objective
(its tuple of shape names) keeps its own warm-started adjoint iterate.

Usage::

    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.05)
    opt["light.emitter.radiance.value"] = params["light.emitter.radiance.value"]
    params.update(opt)
    for i in range(100):
        floor = surface_radiance(scene, params, ["floor"], integrator=integrator)
        loss = dr.sum(floor.area * dr.square(floor.radiance - target)) / dr.sum(floor.area)
        dr.backward(dr.sum(loss, axis=None))
        opt.step()
        params.update(opt)

What it leaves out: media (refused, as for images), shapes without patches
(a delta surface, a shape that neither reflects nor emits: named in the
error).
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from ...errors import ParameterError


def bound_solve(integrator, scene) -> tuple:
    """``(bound, solve)`` for a custom op's derivative pass: ``integrator``
    held in ``scene`` (a context manager, made with AD suspended) and
    its solve."""
    with dr.suspend_grad():
        bound = integrator.in_scene(scene)
    return bound, integrator.solve


__all__ = ["SurfaceRadiance", "surface_patches", "surface_radiance"]


class SurfaceRadiance(NamedTuple):
    """The patches of the named shapes, in the order named (each shape's
    patches in the atlas's order)."""

    radiance: mi.Color3f  # the mean radiance per patch; differentiable in the scene parameters
    area: mi.Float  # the exact area per patch (no gradients)
    patches: mi.UInt32  # the atlas's patch indices


def surface_patches(atlas, shapes) -> np.ndarray:
    """numpy (n,) the patch indices of the shapes named ``shapes`` (their
    ids as ``transport.lines.shape_name`` gives them; every layer of each);
    :class:`~si_mitsuba.errors.ParameterError` for a name that is no shape
    with patches (listing those there are), a name given twice, or none."""
    if isinstance(shapes, str):
        shapes = [shapes]
    names = [str(s) for s in shapes]
    if not names:
        raise ParameterError("surface_radiance: parameter 'shapes' is empty; name at least one shape by its id")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ParameterError(f"surface_radiance: parameter 'shapes' names {twice} more than once; name each once")
    records = {rec.name: rec for rec in atlas.shapes}
    missing = [n for n in names if n not in records]
    if missing:
        raise ParameterError(
            f"surface_radiance: parameter 'shapes': no shape with patches is named {missing}; the scene's shapes "
            f"with patches are {sorted(records)} (a delta surface, or a shape that neither reflects nor emits, "
            "has none; a mesh Mitsuba merged with others of its BSDF lost its id: load the scene with "
            "mi.load_file(..., optimize=False))"
        )
    return np.concatenate([np.arange(records[n].first, records[n].first + records[n].total) for n in names])


def surface_radiance(scene: mi.Scene, params=None, shapes=(), integrator=None) -> SurfaceRadiance:
    """The mean patch radiance of ``shapes`` (names, or one name) of
    ``scene`` under ``integrator`` (default: the scene's), differentiable
    with respect to ``params`` (``mi.traverse(scene)``, the keys with
    gradients enabled: diffuse reflectance and area-emitter radiance) as
    ``mi.render``'s image is (module docstring). Takes the round's primal
    steps first."""
    if params is not None and not isinstance(params, mi.SceneParameters):
        raise ParameterError(
            f"surface_radiance: parameter 'params' must be mi.traverse(scene), got {type(params).__name__}"
        )
    integrator = scene.integrator() if integrator is None else integrator
    if integrator is None or not hasattr(integrator, "in_scene") or not hasattr(integrator, "solve"):
        raise ParameterError(
            "surface_radiance: parameter 'integrator' must be a stochastic_iteration integrator (the patch "
            f"radiance is its solution), got {type(integrator).__name__}; pass integrator=mi.load_dict("
            "{'type': 'stochastic_iteration', ...})"
        )
    names = (shapes,) if isinstance(shapes, str) else tuple(str(s) for s in shapes)
    with dr.suspend_grad():
        integrator.prepare(scene)
    patches = mi.UInt32(surface_patches(integrator.atlas, names).astype(np.uint32))
    view = ("surface", names)
    radiance = dr.custom(_SurfaceOp, integrator, scene, view, patches, dict(params or {}), params)
    area = dr.gather(mi.Float, integrator.atlas.area, patches)
    return SurfaceRadiance(radiance, area, patches)


class _SurfaceOp(dr.CustomOp):
    """:func:`surface_radiance`'s node in the AD graph: the primal mean of
    the patches, and the two derivative passes through the solve's
    :class:`~si_mitsuba.transport.gradients.adjoint.Gradients`."""

    def eval(self, integrator, scene, view, patches, _, params):
        # `_`: the parameters as a detached dict (their gradients connect this node); `params` attached.
        self.integrator, self.scene, self.view, self.patches, self.params = integrator, scene, view, patches, params
        with dr.suspend_grad(), integrator.in_scene(scene):
            solve = integrator.solve
            solve.step(solve.render_steps(view))
            return dr.gather(mi.Color3f, solve.iteration.mean32(), patches)

    def backward(self):
        bound, solve = bound_solve(self.integrator, self.scene)
        with bound:
            gradients = solve.gradients_for(self.scene)
            g = dr.zeros(mi.Color3f, solve.atlas.count)
            dr.scatter(g, mi.Color3f(self.grad_out()), self.patches)
            gradients.backward_source(self.scene, g, self.view)

    def forward(self):
        bound, solve = bound_solve(self.integrator, self.scene)
        with bound:
            dL = solve.gradients_for(self.scene).tangent_solution(self.scene)
            self.set_grad_out(dr.gather(mi.Color3f, dL, self.patches))

    def name(self):
        return "SurfaceRadianceOp"
