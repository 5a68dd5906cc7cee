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

The coarse start (:func:`coarse_start`), for an operator whose steps are
costly and whose transport forgets slowly (a medium: the mean-field model
above has no medium term): the mean of the second half of
:data:`COARSE_STEPS` steps of a cheaper operator of the same conditional
mean (the operator's ``coarse(directions)``, :data:`COARSE_SHARE` of its
axes) from the emission, so that the start has already propagated the light
through about ``COARSE_STEPS`` orders of scattering. Its error is the
coarse steps' noise and the rest of their own start-up (``T^(COARSE_STEPS /
2) (E - L)``), which the iteration forgets at its own rate; the fixed point
does not change. It costs about ``COARSE_STEPS / COARSE_SHARE`` of the
operator's steps, and its random values come from a sampler of its own
(Mitsuba's ``ldsampler``, stratified across the coarse steps, a fixed
seed), never from the transport's.

Reflectance 1 (:func:`check_solvable`): patches of reflectance 1 in a
channel whose rays all land on such patches again keep all their light
(contraction 1). If they emit there, ``L = Le + T L`` has no finite
solution and the scene is refused; if not, their fixed point is not unique
and the ambient start leaves them at their emission (0), so light never
emitted is never held there.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ...errors import TransportError
from .stochastic import StochasticIteration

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

CHANNELS = ("red", "green", "blue")

COARSE_STEPS = 32
"""Steps of the coarse start; the mean of the second half is the start."""

COARSE_SHARE = 32
"""The coarse start's operator takes ``max(1, D // COARSE_SHARE)`` of the
operator's ``D`` axes per step (so its steps cost about one of the operator's)."""

COARSE_SEED = 0xC0A25E
"""The fixed seed of the coarse start's own sampler."""


# ------------------------------------------------------------ escape fractions
def landing_patches(scene: mi.Scene, atlas, patches: np.ndarray, rays_per_patch: int) -> np.ndarray:
    """numpy ``(len(patches), n)``: the patch each of ``n`` cosine-distributed
    rays from each of ``patches`` (a uniform point on it, its side's
    hemisphere) lands on, -1 where it hits no patch. One ray-cast kernel of
    ``len(patches) x n`` rays, ``n = rays_per_patch`` capped so that they
    number at most :data:`MAX_RAYS` (at least one each), drawn from a PCG32
    of the fixed :data:`SEED`."""
    patches = np.asarray(patches, np.uint32)
    count = len(patches)
    n = max(1, min(rays_per_patch, MAX_RAYS // max(count, 1)))
    if count == 0:
        return np.zeros((0, n), np.int64)
    index = dr.arange(mi.UInt32, count * n)
    patch = dr.gather(mi.UInt32, mi.UInt32(patches), index // n)
    rng = mi.PCG32(size=count * n, initstate=mi.UInt64(SEED))
    u_point = mi.Point2f(rng.next_float32(), rng.next_float32())
    hit, valid = atlas.cosine_landing(patch, u_point, mi.Point2f(rng.next_float32(), rng.next_float32()))
    return np.where(np.asarray(valid), np.asarray(hit, np.int64), -1).reshape(count, n)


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
    medium term). Patches that keep all their light in a channel
    (:func:`lossless_enclosures`) start there at their emission: light put
    there would stay for ever (:func:`check_solvable` refuses them where
    they emit)."""
    if start == "emission" or int(atlas.count) == 0:
        return mi.Color3f(emission)
    count = int(atlas.count)
    E = np.stack([np.asarray(emission[k], np.float64) for k in range(3)], axis=1)
    rho = np.stack([np.asarray(atlas.rho[k], np.float64) for k in range(3)], axis=1)
    landing = landing_patches(scene, atlas, np.arange(count), RAYS_PER_PATCH)
    L0, _ = ambient_start(np.asarray(atlas.area64, np.float64), rho, E[:count], (landing < 0).mean(axis=1))
    for c in range(3):
        keep = lossless_enclosures(landing, rho[:, c] >= 1.0)
        L0[keep, c] = E[:count][keep, c]
    full = E.copy()
    full[:count] = L0
    return mi.Color3f(*(mi.Float(full[:, k].astype(np.float32)) for k in range(3)))


def coarse_start(operator, emission: mi.Color3f, steps: int = COARSE_STEPS) -> mi.Color3f:
    """The coarse start (module docstring): the mean of the iterates ``steps
    // 2 + 1 .. steps`` of ``L_m = E + T*_m L_{m-1}`` from ``L_0 = E``
    (``emission``) under ``operator.coarse(max(1, D // COARSE_SHARE))``
    (``D = operator.directions``), its values drawn from Mitsuba's
    ``ldsampler`` (stratified across the steps) of the fixed :data:`COARSE_SEED`."""
    steps = max(int(steps), 1)
    cheap = operator.coarse(max(1, int(operator.directions) // COARSE_SHARE))
    # The steps' values stratified across the steps (a (0, 2)-sequence per pair of dimensions, of
    # 4^k >= steps samples): the few directions of each coarse step then cover the sphere evenly over
    # the run, where a bright patch of an environment map is otherwise hit by chance.
    samples = 4 ** math.ceil(math.log(steps, 4)) if steps > 1 else 1
    sampler = mi.load_dict({"type": "ldsampler", "sample_count": samples})
    sampler.seed(COARSE_SEED, 1)
    run = StochasticIteration(emission, burn_in=steps // 2)
    run.step(cheap, sampler, steps)
    return mi.Color3f(run.mean())


# ------------------------------------------------------------ scenes without a solution
def lossless_enclosures(landing: np.ndarray, lossless: np.ndarray) -> np.ndarray:
    """numpy ``(P,)`` bool: the largest set of patches, among those marked
    ``lossless`` (``(P,)`` bool), whose rays all land in the set, from the
    ``landing`` patch of each ray (``(P, n)``, -1: none; rows of patches
    not marked are never read). Patches whose rays leave the set are
    dropped until none does."""
    keep = np.asarray(lossless, bool).copy()
    while keep.any():
        sub = np.flatnonzero(keep)
        hit = landing[sub]
        stays = ((hit >= 0) & keep[np.maximum(hit, 0)]).all(axis=1)
        if stays.all():
            break
        keep[sub[~stays]] = False
    return keep


def check_solvable(scene: mi.Scene, atlas, emission: mi.Color3f, volume=None) -> None:
    """Refuse (:class:`~si_mitsuba.errors.TransportError`) a scene whose
    transport has no finite solution in some channel: patches of
    reflectance 1 there (float32, as the transport holds it) that keep all
    their light, every one of :data:`RAYS_PER_PATCH` cosine rays from each
    landing on them again (:func:`lossless_enclosures`: the contraction is
    1), and emit in that channel (``emission``, the iteration's ``Le``; its
    first ``atlas.count`` entries). ``L = Le + T L`` then has no solution and
    the mean grows without bound. A set that emits nothing keeps ``L = 0``
    and passes. With a ``volume`` (the scene's voxels) a channel is checked
    only where the medium absorbs nothing in it (albedo 1 wherever
    ``sigma_t > 0``). The rays are cast only from patches of reflectance 1
    in a channel where such patches emit; an opening too small for them to
    find counts as closed."""
    count = int(atlas.count)
    if count == 0:
        return
    lossless = atlas.to_numpy(atlas.rho).reshape(count, 3) >= 1.0
    if volume is not None:
        dense = np.asarray(volume.sigma_t_numpy) > 0
        if dense.any():
            lossless[:, np.asarray(volume.albedo_numpy)[dense].min(axis=0) < 1.0] = False
    if not lossless.any():
        return
    E = atlas.to_numpy(emission).reshape(-1, 3)[:count]
    # A channel whose reflectance-1 patches emit nothing in it has nothing to refuse.
    lossless[:, (E * lossless).sum(axis=0) <= 0] = False
    if not lossless.any():
        return
    candidates = np.flatnonzero(lossless.any(axis=1))
    rays = landing_patches(scene, atlas, candidates, RAYS_PER_PATCH)
    landing = np.full((count, rays.shape[1]), -1, np.int64)
    landing[candidates] = rays
    closed = {c: lossless_enclosures(landing, lossless[:, c]) for c in range(3)}
    bad = [c for c, keep in closed.items() if keep.any() and E[keep, c].sum() > 0]
    if not bad:
        return
    keep = closed[bad[0]]
    shapes = scene.shapes()
    members = {m.slot: m.member for m in atlas.slots.instances}
    names = []
    for index in np.unique(atlas.patch_shape()[keep]):
        shape = members[int(index)] if int(index) in members else shapes[int(index)]
        bsdf = shape.bsdf()
        names.append(f"'{shape.id()}' (BSDF '{bsdf.id()}')" if bsdf is not None and bsdf.id() else f"'{shape.id()}'")
    if len(names) > 6:
        names = names[:5] + [f"{len(names) - 5} more"]
    channels = ", ".join(CHANNELS[c] for c in bad[:-1]) + (" and " if len(bad) > 1 else "") + CHANNELS[bad[-1]]
    one = len(names) == 1
    its, patches = ("its" if one else "their"), int(keep.sum())
    emits = "it emits" if one else "they emit"
    raise TransportError(
        f"shape{'' if one else 's'} {', '.join(names)} {'has' if one else 'have'} no finite solution in "
        f"channel{'s' if len(bad) > 1 else ''} {channels}: {its} reflectance there is 1 (in float32, as the "
        f"transport holds it) and every one of the {patches * landing.shape[1]} cosine rays cast from {its} "
        f"{patches} patches lands on patches of reflectance 1 again, so the light {emits} never leaves "
        f"(contraction 1) and the mean would grow without bound; lower the reflectance below 1 (at 1 - d "
        f"the answer is about 1 / d times the emission) or open the enclosure"
    )


def rescaled_start(
    current: mi.Color3f, rho_old: mi.Color3f, emission_old: mi.Color3f, rho, emission, scale=None
) -> mi.Color3f:
    """The warm start of a change of materials: the iterate ``current``
    (of reflectance ``rho_old`` and emission ``emission_old``, per patch and
    channel) carried to the new ``rho`` and ``emission``. A patch's iterate
    is its emission plus what it reflects, ``x_i = e_i + rho_i G_i`` (``G_i``
    the light it gathers, the environment's included), and a change of the
    patch's own materials changes ``G_i`` only through the other patches, so
    ``x0_i = e_i' + (rho_i' / rho_i) s (x_i - e_i)`` carries the first-order
    change at once and leaves the mean's start-up bias to the rest (where
    ``rho_i = 0`` the reflected part is kept as it is). ``s`` per channel
    (:func:`emission_scale`): where the new emission is the old one scaled
    (one lamp's radiance changed, or every emitter's alike), the light every
    patch gathers scales with it by linearity (exactly, without an
    environment's light), so it is that factor; else 1 (where one emitter of
    several changed, no one factor is right for every patch). ``scale``:
    that ``s`` where the caller has it already (1.0 for no scaling), else
    found here."""
    kept = rho_old > 0
    ratio = dr.select(kept, rho / dr.select(kept, rho_old, 1.0), 1.0)
    if scale is None:
        found = emission_scale(emission_old, emission)
        scale = 1.0 if found is None else found
    return mi.Color3f(emission + ratio * scale * (current - emission_old))


def emission_scale(emission_old: mi.Color3f, emission: mi.Color3f) -> mi.Color3f | None:
    """``s`` per channel with ``emission = s emission_old`` on every patch (to
    float32 rounding: :data:`SCALE_TOLERANCE` of the largest emission; 1 in a
    channel that emits neither before nor after), or None where the change
    is no such scaling."""
    old = np.asarray(emission_old, np.float64).reshape(3, -1)
    new = np.asarray(emission, np.float64).reshape(3, -1)
    total = old.sum(axis=1)
    s = np.divide(new.sum(axis=1), total, out=np.ones(3), where=total > 0)
    largest = max(float(np.abs(new).max(initial=0.0)), float(np.abs(old).max(initial=0.0)))
    if not np.isfinite(s).all() or np.abs(new - s[:, None] * old).max(initial=0.0) > SCALE_TOLERANCE * largest:
        return None
    scale = mi.Color3f(*(float(v) for v in s))
    dr.make_opaque(scale)  # a literal would be baked into the kernels that read it: one compilation a change
    return scale


SCALE_TOLERANCE = 1e-5
"""The largest departure from ``s emission_old``, relative to the largest
emission, that :func:`emission_scale` still takes for a scaling."""
