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
patch is resolved to 1 / m^2 of its area (the default m = 4: 16 shadow rays
per patch and emitter; ``tests/test_first_shot.py`` bounds both errors).
The patch reflects ``rho / pi * E`` (:func:`reflected_first_shot`).

**Through a medium** (``transmittance``: ``MediaTransport.transmittance``)
the shadow rays cross index-matched boundaries and weigh the light by the
transmittance of the voxels on the way, and the voxels get their own first
shot: the light of the delta emitters scattered once,

    S_v[j] = albedo_v * mean over the voxel of (E(x) T(x)) * pbar_j(w_e),

``E`` the emitter's irradiance at ``x`` (``intensity / r^2`` for point and
spot lights, ``irradiance`` for the sun), ``T`` the transmittance to it,
``pbar_j(w_e)`` the phase function averaged over bin ``j`` for light
travelling along ``w_e`` (``1 / (4 pi)`` when isotropic; for point lights
``w_e`` of the voxel's centre), the mean taken over ``m^3`` stratified points
of the voxel that lie in the medium (default ``m = 2``).

Area and environment emitters are not handled here (lines hit them).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from . import geometry as g

# Shadow-ray points traced per kernel launch (bounds the memory of a build).
_CHUNK_POINTS = 1 << 21


def delta_emitters(scene: mi.Scene) -> list:
    """Point, spot and directional emitters of the scene."""
    delta = int(mi.EmitterFlags.DeltaPosition) | int(mi.EmitterFlags.DeltaDirection)
    return [
        e for e in scene.emitters() if int(e.flags()) & delta and not mi.has_flag(e.flags(), mi.EmitterFlags.Surface)
    ]


def reflected_first_shot(rho: np.ndarray, irradiance: np.ndarray) -> np.ndarray:
    """``rho / pi * E``: the radiance a diffuse patch of reflectance ``rho``
    reflects from the mean irradiance ``E`` (numpy ``(P, 3)`` each)."""
    return rho / math.pi * irradiance


def stratified_parameters(m: int):
    """(s, t) of m^2 stratified points for triangle and grid patches.

    Triangles: centroids of the m^2 sub-triangles (barycentric in the patch);
    grids: midpoints of the m x m cells. Both have equal-area strata.
    """
    i, j, down = g.decode_subtriangle_numpy(np.arange(m * m), m)
    tri = np.stack([(i + np.where(down, 2, 1) / 3) / m, (j + np.where(down, 2, 1) / 3) / m], axis=1)
    a, b = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    grid = np.stack([(a.ravel() + 0.5) / m, (b.ravel() + 0.5) / m], axis=1)
    return tri, grid


def _visibility(scene: mi.Scene):
    """The transmittance of an empty scene: 1 unless a surface is in the way."""

    def transmittance(o, w, t_max, active):
        ray = mi.Ray3f(o, w)
        ray.maxt = t_max
        blocked = scene.ray_test(ray, active)
        return dr.select(blocked, 0.0, 1.0), mi.Bool(False)

    return transmittance


def first_shot_irradiance(scene: mi.Scene, atlas, m: int = 4, transmittance=None):
    """numpy (P, 3): mean irradiance from delta emitters on every patch's
    side, or None when the scene has none. ``transmittance(o, w, t_max,
    active) -> (T, in_medium)`` weighs each shadow ray (default: 1 or 0 by
    ``scene.ray_test``)."""
    transmittance = transmittance or _visibility(scene)
    emitters = delta_emitters(scene)
    if not emitters or atlas.count == 0:
        return None
    tri_st, grid_st = stratified_parameters(m)
    per_patch = m * m
    is_mesh = atlas.patch_kind() == g.KIND_MESH
    total = np.zeros((atlas.count, 3))
    step = max(1, _CHUNK_POINTS // per_patch)
    for start in range(0, atlas.count, step):
        stop = min(atlas.count, start + step)
        count = stop - start
        patch = np.repeat(np.arange(start, stop, dtype=np.uint32), per_patch)
        mesh = np.repeat(is_mesh[start:stop], per_patch)
        st = np.where(mesh[:, None], np.tile(tri_st, (count, 1)), np.tile(grid_st, (count, 1)))
        p, n, _, _ = atlas.locate(
            mi.UInt32(patch), mi.Float(st[:, 0].astype(np.float32)), mi.Float(st[:, 1].astype(np.float32))
        )
        it = dr.zeros(mi.SurfaceInteraction3f, patch.size)
        it.p, it.n = p, n
        it.sh_frame = mi.Frame3f(n)
        irradiance = mi.Color3f(0.0)
        for emitter in emitters:
            # Delta emitters ignore the sample; T by a shadow ray that
            # stops short of the light.
            ds, weight = emitter.sample_direction(it, mi.Point2f(0.5))
            cos = dr.dot(n, ds.d)
            lit = (cos > 0) & (ds.pdf > 0)
            ray = it.spawn_ray_to(ds.p)
            length = dr.norm(ray.d)
            T, _ = transmittance(ray.o, ray.d / length, length * ray.maxt, lit)
            irradiance += dr.select(lit, weight * cos * T, 0.0)
        e = np.asarray(irradiance, dtype=np.float64).T
        total[start:stop] = e.reshape(count, per_patch, 3).mean(axis=1)
    return total


def first_shot_voxels(scene: mi.Scene, volume, transmittance, m: int = 2):
    """``(binned, lights)``: numpy ``(V, K, 3)``, the first-shot radiance every
    voxel scatters into each of its ``K`` direction bins (module docstring),
    and per delta emitter ``(strength, direction)``, numpy ``(V, 3)`` each:
    ``albedo_v * mean(E T)`` and the unit direction the light travels in at
    the voxel (so that ``strength * p(direction . w)`` is the exact first
    shot scattered into ``w``); ``(None, [])`` when the scene has no delta
    emitter."""
    emitters = delta_emitters(scene)
    if not emitters:
        return None, []
    V, K = volume.count, volume.phase.count
    h = float(volume.cell[0])
    sub = (np.stack(np.meshgrid(*[np.arange(m)] * 3, indexing="ij"), axis=-1).reshape(-1, 3) + 0.5) / m
    centre = volume.centres
    corner = centre - 0.5 * h
    out = np.zeros((V, K, 3))
    lights = [(np.zeros((V, 3)), np.zeros((V, 3))) for _ in emitters]
    step = max(1, _CHUNK_POINTS // len(sub))
    for start in range(0, V, step):
        stop = min(V, start + step)
        p = (corner[start:stop, None, :] + sub[None, :, :] * h).reshape(-1, 3)
        it = dr.zeros(mi.Interaction3f, len(p))
        it.p = mi.Point3f(p.T.astype(np.float32))
        for emitter, (strength, direction) in zip(emitters, lights):
            ds, weight = emitter.sample_direction(it, mi.Point2f(0.5))
            ok = ds.pdf > 0
            T, inside = transmittance(it.p, ds.d, ds.dist, ok)
            lit = np.asarray(weight * T, dtype=np.float64).T.reshape(stop - start, len(sub), 3)
            inside = np.asarray(inside & ok).reshape(stop - start, len(sub))
            # The mean over the voxel's points in the medium.
            count = inside.sum(axis=1)
            mean = (lit * inside[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
            # The light travels from the emitter: along -ds.d.
            if mi.has_flag(emitter.flags(), mi.EmitterFlags.DeltaDirection):
                w_e = np.broadcast_to(-np.asarray(ds.d, dtype=np.float64).T[:1], (stop - start, 3))
                rows = np.broadcast_to(volume.phase.rows(w_e[:1]), (stop - start, K))
            else:
                w_e = centre[start:stop] - np.asarray(ds.p, dtype=np.float64).T[:1]
                w_e = w_e / np.maximum(np.linalg.norm(w_e, axis=1, keepdims=True), 1e-30)
                rows = volume.phase.rows(w_e)
            strength[start:stop] = mean * volume.albedo_numpy[start:stop]
            direction[start:stop] = w_e
            out[start:stop] += rows[:, :, None] * strength[start:stop, None, :]
    return out, lights
