"""First-shot emission: the direct light of emitters no line can hit.

Point, spot and directional emitters (Mitsuba's delta-position and
delta-direction emitters) are invisible to the line bundles of the random
transport, so their light enters the iteration once, reflected: each
reflecting patch gets ``rho / pi * E`` added to its emission, ``E`` the
mean irradiance on the patch's side,

    E_i = (1 / A_i) * integral over patch i of  I(x) cos(theta_x) / r^2 V(x) dA

estimated by shadow rays from ``m^2`` stratified points per patch (the
centroids of the patch's own ``m x m`` barycentric subdivision on triangles,
the midpoints of an ``m x m`` grid of equal-area cells on spheres, disks and
cylinders): a midpoint rule, so the error of a smooth, unshadowed patch is
O((h / m)^2 |f''| / f) with h the patch size, and a shadow edge through a
patch is resolved to 1 / m^2 of its area. Measured (tests/test_first_shot.py:
a point light 1 above a floor of patches about 0.1 wide): the largest
relative error of a patch's E is 1.9e-3 with m = 1 and 1.2e-4 with the
default m = 4 (16 shadow rays per patch and emitter), falling as 1 / m^2;
the area of a box's shadow comes out 0.7 % off at 16384 patches.

Area and environment emitters are not handled here (lines hit them).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from . import geometry as g

# Shadow-ray points traced per kernel launch (bounds the memory of a build).
_CHUNK_POINTS = 1 << 21


def delta_emitters(scene: mi.Scene) -> list:
    """Point, spot and directional emitters of the scene."""
    delta = int(mi.EmitterFlags.DeltaPosition) | \
        int(mi.EmitterFlags.DeltaDirection)
    return [e for e in scene.emitters()
            if int(e.flags()) & delta and
            not mi.has_flag(e.flags(), mi.EmitterFlags.Surface)]


def stratified_parameters(m: int):
    """(s, t) of m^2 stratified points for triangle and grid patches.

    Triangles: centroids of the m^2 sub-triangles (barycentric in the patch);
    grids: midpoints of the m x m cells. Both have equal-area strata.
    """
    i, j, down = g.decode_subtriangle_numpy(np.arange(m * m), m)
    tri = np.stack([(i + np.where(down, 2, 1) / 3) / m,
                    (j + np.where(down, 2, 1) / 3) / m], axis=1)
    a, b = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    grid = np.stack([(a.ravel() + 0.5) / m, (b.ravel() + 0.5) / m], axis=1)
    return tri, grid


def first_shot_irradiance(scene: mi.Scene, atlas, m: int = 4):
    """numpy (P, 3): mean irradiance from delta emitters on every patch's
    side, or None when the scene has none."""
    emitters = delta_emitters(scene)
    if not emitters or atlas.count == 0:
        return None
    tri_st, grid_st = stratified_parameters(m)
    per_patch = m * m
    is_mesh = atlas._shape_kind_np[atlas.patch_shape()] == g.KIND_MESH
    total = np.zeros((atlas.count, 3))
    step = max(1, _CHUNK_POINTS // per_patch)
    for start in range(0, atlas.count, step):
        stop = min(atlas.count, start + step)
        count = stop - start
        patch = np.repeat(np.arange(start, stop, dtype=np.uint32), per_patch)
        mesh = np.repeat(is_mesh[start:stop], per_patch)
        st = np.where(mesh[:, None], np.tile(tri_st, (count, 1)),
                      np.tile(grid_st, (count, 1)))
        p, n, _, _ = atlas._locate(mi.UInt32(patch),
                                   mi.Float(st[:, 0].astype(np.float32)),
                                   mi.Float(st[:, 1].astype(np.float32)))
        it = dr.zeros(mi.SurfaceInteraction3f, patch.size)
        it.p, it.n = p, n
        it.sh_frame = mi.Frame3f(n)
        irradiance = mi.Color3f(0.0)
        for emitter in emitters:
            # Delta emitters ignore the sample; V by a shadow ray that
            # stops short of the light.
            ds, weight = emitter.sample_direction(it, mi.Point2f(0.5))
            cos = dr.dot(n, ds.d)
            lit = (cos > 0) & (ds.pdf > 0)
            ray = it.spawn_ray_to(ds.p)
            lit &= ~scene.ray_test(ray, lit)
            irradiance += dr.select(lit, weight * cos, 0.0)
        e = np.asarray(irradiance, dtype=np.float64).T
        total[start:stop] = e.reshape(count, per_patch, 3).mean(axis=1)
    return total
