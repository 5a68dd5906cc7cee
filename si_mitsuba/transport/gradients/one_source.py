"""A lamp's gradient without the adjoint iteration: the second term of the
reverse pass, and the tangent, where the scene's light has one source
(docs/design.md section 5.13, "One source of light").

Where the differentiated parameters change only the emission and the
scene's light comes from **one source**, the area emission of one shape,
uniform over it (no texture varying over its surface), with no
environment, no other emitter and no medium, every parameter with
gradients scales that source channel by channel, and the solution is
linear in it: ``L = Le_c G`` per channel ``c``, the first shot of area
lights included (its irradiance is the lamp's too). Then the adjoint
identity ``mu . dLe = g . (I - T)^{-1} dLe = g . dL`` gives the reverse
pass's term without solving for ``mu``:

    sum_i mu_i dLe_i / dtheta  =  sum_c (g . L)_c / (sum_i Le_i)_c  sum_i dLe_ic / dtheta,

the per-channel weight ``lambda_c = (g . L)_c / (sum_i Le_i)_c`` in place of
``mu`` (:func:`source_weight`), and the tangent ``dL = L (sum_i dLe_i) /
(sum_i Le_i)`` per channel (:func:`source_tangent`). ``L`` is the gradient
chain's mean (independent of the primal mean behind ``g``, as the adjoint's
``w`` is, so ``E[g . L]`` is the product of the expectations): where an
optimiser changes only the lamp, the primal mean goes on scaled across its
steps (``Solve._carries``) and the chain with it
(``Gradients.chain_mean``), so the gradient's noise falls with every step
the optimisation has taken, where the adjoint's ``adjoint_steps`` fresh
iterates keep theirs. A channel in which the source is black (``sum_i Le_ic
= 0``: ``L_c = 0`` however the lamp's parameter would change it) has no
such identity; the adjoint iteration serves there (:func:`one_source`
answers no).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..textures import is_spatially_varying

__all__ = ["one_source", "source_tangent", "source_weight"]


def one_source(scene: mi.Scene, le: mi.Color3f, volume=None) -> bool:
    """Whether the scene's light has one source (module docstring): one
    emitter, an area emitter whose radiance is uniform over its shape, no
    environment, no medium (``volume`` None), and the patches' area emission
    ``le`` (detached values) positive in every channel's sum."""
    emitters = scene.emitters()
    if len(emitters) != 1 or scene.environment() is not None or volume is not None:
        return False
    lamp = emitters[0]
    if not mi.has_flag(lamp.flags(), mi.EmitterFlags.Surface) or lamp.get_shape() is None:
        return False
    if is_spatially_varying(lamp):
        return False
    totals = np.asarray(dr.sum(mi.Array3f64(dr.detach(le)), axis=1), np.float64).ravel()
    return bool(np.all(totals > 0) and np.all(np.isfinite(totals)))


def source_weight(g: mi.Color3f, mean: mi.Color3f, le: mi.Color3f) -> mi.Color3f:
    """``lambda_c = (g . L)_c / (sum_i Le_i)_c`` per channel (module
    docstring), one value broadcast over the patches: the reverse pass's
    ``mu`` for a parameter that scales the one source. Sums in float64;
    :func:`one_source` has checked that the source's sums are positive."""
    gl = dr.sum(mi.Array3f64(g) * mi.Array3f64(mean), axis=1)
    total = dr.sum(mi.Array3f64(dr.detach(le)), axis=1)
    return mi.Color3f(gl / total)


def source_tangent(d_le: mi.Color3f, mean: mi.Color3f, le: mi.Color3f) -> mi.Color3f:
    """``dL = L (sum_i dLe_i)_c / (sum_i Le_i)_c`` per channel (module
    docstring): the tangent of a change that scales the one source."""
    ratio = dr.sum(mi.Array3f64(d_le), axis=1) / dr.sum(mi.Array3f64(dr.detach(le)), axis=1)
    return mi.Color3f(mi.Array3f64(mean) * ratio)
