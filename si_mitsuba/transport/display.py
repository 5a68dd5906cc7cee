"""The camera image of a patch solution.

Each camera ray's first hit shows the radiance of its patch: the area
emission evaluated exactly at the hit (so emitters seen directly show their
own emission, textures included) plus the patch's solution less its area
emission (what the patch reflects, and first-shot light). Rays that leave the
scene show the environment emitter. With ``gather``, one bounce of final
gather replaces the visible patch's reflected light: a cosine-distributed
direction from the hit (drawn from the *sensor's* sampler, never the
transport's) picks up the solution of the patch it meets, times the
reflectance of the patch seen: this hides the patch grid at one extra ray
per sample.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .environment import environment_radiance


def camera_rays(scene: mi.Scene, per_pixel: int, seed: int = 0):
    """``(rays, (H, W))``: rays of the scene's first sensor through
    ``per_pixel`` uniform positions in each pixel (pixel-major order), for
    views that do not go through ``mi.render`` (averaging a pixel's rays
    gives the box-filtered image)."""
    sensor = scene.sensors()[0]
    W, H = sensor.film().size()
    rng = np.random.default_rng(seed)
    pix = np.repeat(np.arange(W * H), per_pixel)
    px = (pix % W + rng.random(pix.size)) / W
    py = (pix // W + rng.random(pix.size)) / H
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(px.astype(np.float32), py.astype(np.float32)),
                               mi.Point2f(0.5, 0.5))
    return mi.Ray3f(ray), (H, W)


def _sky(scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool) -> mi.Color3f:
    """The environment's radiance along ``ray`` (zero without one)."""
    return environment_radiance(scene.environment(), ray.d, active, ray.wavelengths)


def surface_radiance(scene: mi.Scene, atlas, radiance: mi.Color3f, ray: mi.Ray3f,
                     active: mi.Bool, gather: bool = False, sampler: mi.Sampler = None):
    """Radiance arriving along ``ray`` from the patch solution ``radiance``
    (``mi.Color3f`` over the atlas's patches); returns ``(L, hit)``."""
    pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
    hit = active & pi.is_valid()
    if atlas.count == 0:               # no patch anywhere: surfaces are black
        return _sky(scene, ray, active & ~hit), hit
    si = pi.compute_surface_interaction(ray, mi.RayFlags.All, hit)
    patch, has_patch = atlas.lookup(pi, ray, hit)
    has_patch &= hit

    # Area emission at the hit itself (the patch holds its average); a null
    # emitter pointer evaluates to zero.
    L = mi.Color3f(si.emitter(scene, hit).eval(si, hit))

    if not gather:
        L += dr.gather(mi.Color3f, radiance - atlas.emission_area, patch, has_patch)
    else:
        # One bounce of final gather from the side the camera sees.
        n = dr.select(dr.dot(si.n, ray.d) < 0, si.n, -si.n)
        local = mi.warp.square_to_cosine_hemisphere(sampler.next_2d(has_patch))
        d = mi.Frame3f(n).to_world(local)
        ray2 = si.spawn_ray(d)
        pi2 = scene.ray_intersect_preliminary(ray2, coherent=False, active=has_patch)
        hit2 = has_patch & pi2.is_valid()
        patch2, ok2 = atlas.lookup(pi2, ray2, hit2)
        incoming = dr.gather(mi.Color3f, radiance, patch2, ok2 & hit2)
        incoming += _sky(scene, ray2, has_patch & ~hit2)
        first_shot = atlas.emission - atlas.emission_area
        L += dr.gather(mi.Color3f, first_shot, patch, has_patch)
        L += dr.gather(mi.Color3f, atlas.rho, patch, has_patch) * incoming

    L += _sky(scene, ray, active & ~hit)
    return L, hit
