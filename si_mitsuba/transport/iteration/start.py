"""The start ``L_0`` of the iteration: the emission, or the emission plus an
ambient term that accounts for the light that stays in the scene
(docs/design.md section 5.8).

The mean of ``L_1 .. L_M`` from a start ``L_0`` has the start-up bias
``(1/M) sum_m T^m (L_0 - L)`` (``T`` the expected operator, ``L`` the
fixed point): it decays like ``|L_0 - L| / (M (1 - rho))``. ``L_0 = Le``
(the paper's start) is low by all the reflected light; a start nearer ``L``
shrinks the bias in proportion, and the fixed point does not change.

The ambient start, a mean-field model of the classical radiosity ambient
term (Cohen et al. 1988), generalised to scenes that let light escape:

* ``e_i``: the fraction of cosine-distributed rays leaving patch ``i``'s
  side that hit no patch (they leave the scene, or hit a surface without a
  patch on that side). By reciprocity it is also the cosine-weighted part
  of the patch's hemisphere that sees no patch.
* The model: every patch sees patches of one common radiance ``a`` over
  the part ``1 - e_i`` of its hemisphere, so ``L_i = E_i + rho_i (1 - e_i) a``;
  ``a`` is the mean radiance of the patches as they are seen, each weighted
  by the light it sends to other patches, ``A_j (1 - e_j)``. Solving that
  one linear equation for ``a``:

      a = sum_j A_j (1 - e_j) E_j / sum_j A_j (1 - e_j) (1 - rho_j (1 - e_j))

  per colour channel, and ``L_0 = E + rho (1 - e) a``.
* A closed scene (``e = 0``) gives the classical ``a = sum A E / (sum A
  (1 - rho_avg))``, ``rho_avg`` the area-weighted reflectance: exact where
  the answer is uniform (a closed furnace of uniform ``E`` and ``rho``,
  whatever its shape). Where most light escapes (``e -> 1``), ``a -> 0``
  and the start falls back to ``L_0 = E``.
* Bias: the model replaces each patch's incident radiance by the mean
  radiance of what it sees, so ``L_0`` is too high on patches that see
  mostly dark patches (shadowed corners, patches beside a black surface) and
  too low near the lights; its error is the start's, which the iteration
  forgets at the rate ``1 - rho``. ``e_i`` is estimated with
  ``rays_per_patch`` rays per patch (binomial noise ``sqrt(e (1-e) / n)``
  per patch, and the ratio ``a`` is then slightly biased); the rays come
  from a PCG32 of a fixed internal seed, never from the transport's
  sampler, so the studied sequence is untouched and a scene always gets the
  same start.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int

STARTS = ("ambient", "emission")
"""``ambient``: ``L_0 = E + rho (1 - e) a`` (this module); ``emission``: ``L_0 = E`` (the paper)."""

RAYS_PER_PATCH = 16
"""Escape rays per patch of the ambient start (a patch's ``e_i`` has binomial
noise ``sqrt(e (1 - e) / 16) <= 0.125``; the iteration smooths it within a
few steps)."""

MAX_RAYS = 1 << 21
"""At most this many escape rays in all (fewer per patch in huge atlases,
at least one each)."""

SEED = 0x5171A
"""The fixed seed of the escape rays' own PCG32."""

# Rays start this many times the scene's ``eps`` off the surface, along its
# normal (as the shooting operator's shadow rays).
_OFFSET_SCALE = 16.0


# ------------------------------------------------------------ escape fractions
def escape_fractions(scene: mi.Scene, atlas, rays_per_patch: int = RAYS_PER_PATCH) -> np.ndarray:
    """numpy ``(P,)``: the fraction of cosine-distributed rays from every
    patch (a uniform point on it, its side's hemisphere) that hit no patch.
    One ray-cast kernel of ``P x rays_per_patch`` rays (capped at
    :data:`MAX_RAYS`), drawn from a PCG32 of the fixed :data:`SEED`."""
    rays_per_patch = check_int(rays_per_patch, "escape_fractions: rays_per_patch", 1)
    count = int(atlas.count)
    if count == 0:
        return np.zeros(0)
    n = max(1, min(rays_per_patch, MAX_RAYS // count))
    index = dr.arange(mi.UInt32, count * n)
    patch = index // n
    rng = mi.PCG32(size=count * n, initstate=mi.UInt64(SEED))
    u_point = mi.Point2f(rng.next_float32(), rng.next_float32())
    u_dir = mi.Point2f(rng.next_float32(), rng.next_float32())
    p, normal = atlas.sample(patch, u_point)
    w = mi.Frame3f(normal).to_world(mi.warp.square_to_cosine_hemisphere(u_dir))
    ray = mi.Ray3f(p + normal * (_OFFSET_SCALE * atlas.extent.eps), w)
    pi = scene.ray_intersect_preliminary(ray)
    _, valid = atlas.lookup(pi, ray)
    stays = np.asarray(dr.select(valid, 1.0, 0.0), dtype=np.float64).reshape(count, n)
    return 1.0 - stays.mean(axis=1)


# ------------------------------------------------------------ the ambient start
def ambient_start(
    areas: np.ndarray, reflectance: np.ndarray, emission: np.ndarray, escape: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(L_0, a)``: the ambient start ``E + rho (1 - e) a`` (numpy ``(P, 3)``)
    and the ambient radiance ``a`` per channel (``(3,)``), from the patches'
    ``areas`` ``(P,)``, ``reflectance`` and ``emission`` ``(P, 3)`` and
    escape fractions ``e`` ``(P,)`` (see the module docstring). A channel
    whose denominator vanishes (no patch keeps light) gets ``a = 0``."""
    A = np.asarray(areas, np.float64)
    rho = np.asarray(reflectance, np.float64)
    E = np.asarray(emission, np.float64)
    stay = 1.0 - np.clip(np.asarray(escape, np.float64), 0.0, 1.0)
    w = (A * stay)[:, None]
    num = (w * E).sum(axis=0)
    den = (w * (1.0 - rho * stay[:, None])).sum(axis=0)
    a = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return E + rho * stay[:, None] * a[None, :], a


def start_radiance(start: str, scene: mi.Scene, atlas, emission: mi.Color3f) -> mi.Color3f:
    """The iteration's ``L_0`` for ``start`` (one of :data:`STARTS`):
    ``emission`` itself, or for ``ambient`` the ambient start on the
    patches (the first ``atlas.count`` entries of ``emission``; any entries
    beyond them, a medium's voxels, keep their emission: the model has no
    medium term)."""
    if start == "emission" or int(atlas.count) == 0:
        return mi.Color3f(emission)
    count = int(atlas.count)
    E = np.stack([np.asarray(emission[k], np.float64) for k in range(3)], axis=1)
    rho = np.stack([np.asarray(atlas.rho[k], np.float64) for k in range(3)], axis=1)
    L0, _ = ambient_start(np.asarray(atlas.area64, np.float64), rho, E[:count], escape_fractions(scene, atlas))
    full = E.copy()
    full[:count] = L0
    return mi.Color3f(*(mi.Float(full[:, k].astype(np.float32)) for k in range(3)))
