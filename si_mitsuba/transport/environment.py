"""The radiance of a scene's environment emitter, for every line, ray and
gather direction of the transport that leaves the scene."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi


def environment_radiance(environment, toward: mi.Vector3f, active: mi.Bool = True, wavelengths=None) -> mi.Color3f:
    """Radiance of the environment emitter ``environment`` (``scene.environment()``)
    arriving from direction ``toward``, i.e. seen along a ray leaving the
    scene in direction ``toward``; zero (one lane) without an environment.
    ``wavelengths``: the ray's, where the caller has them (RGB variants
    ignore them). Zero where ``active`` is false."""
    if environment is None:
        return mi.Color3f(0)
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = -toward
    if wavelengths is not None:
        si.wavelengths = wavelengths
    # Emitters' eval need not honour the mask (``constant`` returns its radiance on every lane).
    return dr.select(active, mi.Color3f(environment.eval(si, active)), 0.0)
