"""The converged patch solution: a direct solve of the patch system that
stochastic iteration's random operator has as its expectation.

For a patch atlas, the random-directions operator satisfies
``E[(T* L)_i] = rho_i sum_j F_ij L_j`` with ``F_ij`` the fraction of lines
leaving patch ``i`` (cosine-weighted) whose first hit is patch ``j``: the
form factor. The fixed point of the expected iteration is

    (I - diag(rho) F) L = Le + rho * E_env          (per RGB channel)

where ``E_env_i`` is the environment radiance the escaping lines of patch i
gather (zero without an environment emitter). This module estimates ``F``
by casting from every patch ``rays_per_patch = k^2`` rays — stratified
cosine-weighted directions (a k x k grid of jittered strata) from
stratified points on the patch (the same strata in a random pairing) — and
counting the patch each first hits (:meth:`PatchAtlas.lookup`; a hit on a
side without patches or a miss absorbs, ``F``'s rows sum to one minus the
escape). Then it solves the system: numpy's dense solve up to
``dense_limit`` patches, else Jacobi iteration on the sparse ``F`` with the
a-posteriori stopping rule ``q / (1 - q) |L_k+1 - L_k| <= tol |L|``,
``q = max_i rho_i sum_j F_ij`` (< 1 required).

``F``'s Monte Carlo error, stated two ways. :func:`converged_patch_solution`
traces two independent replicas of ``rays_per_patch`` rays per patch,
solves with their pooled ``F`` (``2 rays_per_patch`` rays) and with each
alone: half their difference, ``info["error_estimate"]`` (P x 3), estimates
the pooled solution's error, and ``info["relative_error_estimate"]`` its
area-weighted relative L1 error (``info["relative_error_estimate_non_emitting"]``
the same over the patches that emit in no channel, :func:`non_emitting`:
an error without the lamps must be judged by it, since a bright lamp's
radiance fills the other's denominator). A conservative figure,
``info["stderr_bound"]`` / ``info["relative_error_bound"]``, propagates the
per-patch standard error of ``(F L)_i`` through the solve — at most
``sqrt(var_i / N)``, ``var_i`` the spread of the radiance the rays of i see
(:meth:`FormFactors.spread`), as for independent rays (stratification
only lowers it); an entry's own standard error is at most
``sqrt(F_ij (1 - F_ij) / N)`` (``info["binomial_stderr_max"]``). The bound
is conservative, several times the actual error; the error itself falls
like ``1 / sqrt(N)`` (the light source's edges are what the strata do not
smooth). A closed scene of uniform radiance (the furnace: rows sum to
one, every ray sees the same L) has both zero and the solve is exact,
``Le / (1 - rho)``, whatever F's noise.

What it leaves out: the grid bias of the paper's fixed offset (this is the
expectation of the unbiased, jittered operator), and the variation within
a patch (as the integrator, piecewise-constant radiance).

Usage::

    atlas = build_atlas(scene, patches=4096)
    L, info = converged_patch_solution(scene, atlas, rays_per_patch=1024,
                                       cache_dir=out, scene_file="scenes/cornell_box.xml")
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files import atomic_write

# Rays traced per Dr.Jit launch: bounds memory whatever the patch count.
_CHUNK_RAYS = 1 << 20
# Per-patch arrays of a solution's info (stored beside L in the cache).
_ARRAYS = ("stderr_bound", "error_estimate")


class PatchSolveError(ValueError):
    """Bad argument, or a system the solve cannot handle (names it and why)."""


@dataclass
class FormFactors:
    """Monte Carlo form factors of an atlas, as a sparse matrix (COO)."""

    count: int  # P
    rows: np.ndarray  # int64 (nnz,) patch i
    cols: np.ndarray  # int64 (nnz,) patch j
    values: np.ndarray  # float64 (nnz,) F_ij
    escape: np.ndarray  # float64 (P,) fraction of rays that leave the scene
    environment: np.ndarray  # float64 (P, 3) mean environment radiance over all rays of i
    rays_per_patch: int

    @classmethod
    def pooled(cls, a: FormFactors, b: FormFactors) -> FormFactors:
        """The estimate from both ray sets (equal counts): the mean of a and b."""
        if a.count != b.count or a.rays_per_patch != b.rays_per_patch:
            raise PatchSolveError("pooled: form factors of different atlases or ray counts")
        keys = np.concatenate([a.rows * a.count + a.cols, b.rows * b.count + b.cols])
        uniq, inverse = np.unique(keys, return_inverse=True)
        vals = np.bincount(inverse, weights=np.concatenate([a.values, b.values])) / 2.0
        return cls(
            a.count,
            uniq // a.count,
            uniq % a.count,
            vals,
            (a.escape + b.escape) / 2.0,
            (a.environment + b.environment) / 2.0,
            2 * a.rays_per_patch,
        )

    def row_sums(self) -> np.ndarray:
        return np.bincount(self.rows, weights=self.values, minlength=self.count)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """``F x`` for x of shape (P,) or (P, C)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 1:
            return np.bincount(self.rows, weights=self.values * x[self.cols], minlength=self.count)
        return np.stack([self.matvec(x[:, c]) for c in range(x.shape[1])], axis=1)

    def spread(self, x: np.ndarray) -> np.ndarray:
        """Per row, the variance over rays of what a ray sees, for x (P, C):
        ``sum_j F_ij (x_j - m_i)^2 + (1 - sum_j F_ij) m_i^2`` with ``m = F x``
        (a miss or an absorbing hit sees zero); centred, so no cancellation."""
        m = self.matvec(x)
        dev = (x[self.cols] - m[self.rows]) ** 2
        var = np.stack(
            [np.bincount(self.rows, weights=self.values * dev[:, c], minlength=self.count) for c in range(x.shape[1])],
            axis=1,
        )
        return var + np.maximum(1.0 - self.row_sums(), 0.0)[:, None] * m**2

    def dense(self) -> np.ndarray:
        F = np.zeros((self.count, self.count))
        F[self.rows, self.cols] = self.values
        return F

    def binomial_stderr_max(self) -> float:
        """The largest binomial standard error of an entry (``<= 0.5/sqrt(N)``)."""
        v = self.values
        return float(np.sqrt(np.max(v * (1.0 - v)) / self.rays_per_patch)) if v.size else 0.0


def _check_rays(rays_per_patch) -> int:
    if isinstance(rays_per_patch, bool) or not isinstance(rays_per_patch, (int, np.integer)):
        raise PatchSolveError(f"rays_per_patch must be an integer, got {rays_per_patch!r}")
    k = math.isqrt(int(max(rays_per_patch, 0)))
    if rays_per_patch < 1 or k * k != rays_per_patch:
        raise PatchSolveError(f"rays_per_patch must be a positive perfect square (k x k strata), got {rays_per_patch}")
    return k


def form_factors(scene, atlas, rays_per_patch: int = 256, seed=0) -> FormFactors:
    """Estimate ``F`` of ``atlas`` (see the module docstring) from
    ``rays_per_patch`` rays per patch; ``seed``: an int or a tuple of ints
    (numpy's ``default_rng`` seeds the jitter and the pairing)."""
    import drjit as dr
    import mitsuba as mi

    k = _check_rays(rays_per_patch)
    n = k * k
    P = int(atlas.count)
    if P == 0:
        raise PatchSolveError("atlas has no patches (no shape reflects or emits)")
    rng = np.random.default_rng(seed)
    env = scene.environment()
    patches_per_chunk = max(1, _CHUNK_RAYS // n)
    stratum = np.arange(n)
    rows, cols, vals = [], [], []
    escape = np.zeros(P)
    environment = np.zeros((P, 3))
    for first in range(0, P, patches_per_chunk):
        last = min(P, first + patches_per_chunk)
        m = last - first
        patch = np.repeat(np.arange(first, last, dtype=np.uint32), n)
        # Directions: stratum r of each patch; points: a random pairing of
        # the same strata (independent per patch), both jittered.
        d_idx = np.tile(stratum, m)
        p_idx = np.argsort(rng.random((m, n)), axis=1).ravel()
        jit = rng.random((4, m * n))
        u_dir = mi.Point2f(
            ((d_idx % k + jit[0]) / k).astype(np.float32), ((d_idx // k + jit[1]) / k).astype(np.float32)
        )
        u_pt = mi.Point2f(((p_idx % k + jit[2]) / k).astype(np.float32), ((p_idx // k + jit[3]) / k).astype(np.float32))
        # rand-like edge values: keep strictly inside [0, 1)
        u_dir = dr.minimum(u_dir, 1.0 - 2.0**-24)
        u_pt = dr.minimum(u_pt, 1.0 - 2.0**-24)

        p, normal = atlas.sample(mi.UInt32(patch), u_pt)
        d = mi.Frame3f(normal).to_world(mi.warp.square_to_cosine_hemisphere(u_dir))
        # Offset as Mitsuba's spawn_ray does, so a ray does not hit its own patch.
        eps = (1.0 + dr.max(dr.abs(p))) * mi.math.RayEpsilon
        ray = mi.Ray3f(p + normal * eps, d)
        pi = scene.ray_intersect_preliminary(ray, coherent=False)
        hit, valid = atlas.lookup(pi, ray, True)
        escaped = ~pi.is_valid()
        if env is not None:
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.wi = -d
            radiance = dr.select(escaped, mi.Color3f(env.eval(si, escaped)), 0.0)
            rad = np.asarray(radiance, dtype=np.float64)
            rad = rad.T if rad.shape[0] == 3 and rad.ndim == 2 else rad
            environment[first:last] = rad.reshape(m, n, 3).mean(axis=1)
        hit_np = np.asarray(hit).astype(np.int64)
        valid_np = np.asarray(valid).astype(bool)
        escape[first:last] = np.asarray(escaped).reshape(m, n).mean(axis=1)
        keys = patch.astype(np.int64)[valid_np] * P + hit_np[valid_np]
        uniq, counts = np.unique(keys, return_counts=True)
        rows.append(uniq // P)
        cols.append(uniq % P)
        vals.append(counts / n)
    return FormFactors(
        P, np.concatenate(rows), np.concatenate(cols), np.concatenate(vals).astype(np.float64), escape, environment, n
    )


def _rgb(atlas, values) -> np.ndarray:
    a = np.asarray(atlas.to_numpy(values), dtype=np.float64)
    return a.reshape(atlas.count, 3)


def non_emitting(atlas) -> np.ndarray:
    """The mask of the patches that emit in no channel (a per-patch error's
    patches: an emitter's radiance is its own, not the solution's)."""
    return _emit_nothing(_rgb(atlas, atlas.emission))


def _emit_nothing(emission: np.ndarray) -> np.ndarray:
    """The rows of a (P, 3) emission that are zero (or below) in every channel."""
    return ~(emission > 0).any(axis=1)


def solve_patch_system(
    F: FormFactors,
    rho: np.ndarray,
    emission: np.ndarray,
    *,
    dense_limit: int = 4096,
    tol: float = 1e-10,
    max_iterations: int = 100000,
    bound: bool = True,
) -> tuple[np.ndarray, dict]:
    """Solve ``(I - diag(rho) F) L = emission + rho * F.environment`` per
    channel. ``rho``, ``emission``: (P, 3). Returns ``(L, info)``, with the
    propagated Monte Carlo bound (see the module docstring) in ``info``
    unless ``bound`` is False."""
    P = F.count
    rho = np.asarray(rho, dtype=np.float64)
    emission = np.asarray(emission, dtype=np.float64)
    for name, a in (("rho", rho), ("emission", emission)):
        if a.shape != (P, 3) or not np.isfinite(a).all():
            raise PatchSolveError(f"{name} must be a finite ({P}, 3) array, got shape {a.shape}")
    if (rho < 0).any():
        raise PatchSolveError("rho must be non-negative")
    b = emission + rho * F.environment
    row = F.row_sums()
    q = float(np.max(rho * row[:, None]))
    info = {
        "patches": P,
        "rays_per_patch": F.rays_per_patch,
        "contraction": q,
        "escape_mean": float(F.escape.mean()),
        "nonzeros": int(F.values.size),
        "binomial_stderr_max": F.binomial_stderr_max(),
    }
    if P <= dense_limit:
        Fd = F.dense()
        L = np.empty((P, 3))
        for c in range(3):
            A = np.eye(P) - rho[:, c, None] * Fd
            try:
                L[:, c] = np.linalg.solve(A, b[:, c])
            except np.linalg.LinAlgError as e:
                raise PatchSolveError(
                    f"the patch system is singular in channel {c} (contraction {q}: albedo 1 in a closed scene?)"
                ) from e
        info.update(method="dense", iterations=0)
        solve = lambda rhs: np.stack(
            [np.linalg.solve(np.eye(P) - rho[:, c, None] * Fd, rhs[:, c]) for c in range(3)], axis=1
        )
    else:
        if q >= 1.0:
            raise PatchSolveError(
                f"Jacobi iteration needs max_i rho_i sum_j F_ij < 1, got {q} (use dense_limit >= {P} for a dense solve)"
            )

        def solve(rhs):
            x = rhs.copy()
            for it in range(1, max_iterations + 1):
                x_new = rhs + rho * F.matvec(x)
                diff = float(np.max(np.abs(x_new - x)))
                x = x_new
                if q / (1.0 - q) * diff <= tol * max(float(np.max(np.abs(x))), 1e-300):
                    return x, it
            raise PatchSolveError(
                f"Jacobi iteration did not converge in max_iterations={max_iterations} (contraction {q})"
            )

        L, iterations = solve(b)
        info.update(method="jacobi", iterations=iterations)
        solve_only = solve
        solve = lambda rhs: solve_only(rhs)[0]
    if not np.isfinite(L).all():
        raise PatchSolveError("the patch solution is not finite")
    residual = b - (L - rho * F.matvec(L))
    info["residual_max"] = float(np.max(np.abs(residual)))
    if bound:
        # Monte Carlo bound: the per-patch spread of what the rays see.
        var = F.spread(L)
        info["stderr_bound"] = np.abs(solve(rho * np.sqrt(var / F.rays_per_patch)))
    return L, info


def _relative_errors(info: dict, L: np.ndarray, areas: np.ndarray, emission: np.ndarray) -> None:
    """The area-weighted relative figures of ``info``'s per-patch errors
    (module docstring): over every patch, and the estimate over the patches
    that emit in no channel (:func:`non_emitting`), as a per-patch error
    without the lamps counts (a bright lamp's radiance would otherwise fill
    the denominator)."""
    den = float(areas @ np.abs(L).sum(axis=1))
    for k, name in (("stderr_bound", "relative_error_bound"), ("error_estimate", "relative_error_estimate")):
        info[name] = float(areas @ info[k].sum(axis=1)) / den if den > 0 else 0.0
    lit = _emit_nothing(emission)
    den = float(areas[lit] @ np.abs(L[lit]).sum(axis=1))
    errors = info["error_estimate"][lit]
    info["relative_error_estimate_non_emitting"] = float(areas[lit] @ errors.sum(axis=1)) / den if den > 0 else 0.0


def _read_cache(cache_file: Path, key: str) -> tuple[np.ndarray, dict] | None:
    """The cached ``(L, info)`` of ``key``, or None when the file is missing,
    of another key, or damaged: the archive's CRC-32 per array catches
    damaged bytes, and a damaged or truncated file is named in a warning
    and solved again."""
    import zipfile

    from .output import warn

    if not cache_file.is_file():
        return None
    try:
        with np.load(cache_file, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            info = json.loads(str(z["info"]))
            for k in _ARRAYS:
                info[k] = z[k].copy()
            info["cached"] = True
            return z["L"].copy(), info
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        warn(f"cached patch solution {cache_file} cannot be read ({e}); solving again")
        return None


def converged_patch_solution(
    scene,
    atlas,
    rays_per_patch: int = 256,
    seed: int = 0,
    *,
    cache_dir: Path | str | None = None,
    scene_file: Path | str | None = None,
    params=None,
    dense_limit: int = 4096,
    tol: float = 1e-10,
    max_iterations: int = 100000,
) -> tuple[np.ndarray, dict]:
    """``(L (P x 3 float64), info)``: the patch solution of ``atlas`` (see the
    module docstring). With ``cache_dir`` (and ``scene_file``, the XML the
    scene was loaded from, and its ``params``) the result is cached as .npz
    keyed by the scene file's hash, the atlas's patch data and the settings;
    a cached file is used only when the key matches."""
    import mitsuba as mi

    from .references import params_text, scene_hash

    if int(atlas.count) == 0:
        raise PatchSolveError("atlas has no patches (no shape reflects or emits)")
    _check_rays(rays_per_patch)
    rho = _rgb(atlas, atlas.rho)
    emission = _rgb(atlas, atlas.emission)
    areas = np.asarray(atlas.area64, dtype=np.float64)
    cache_file = None
    if cache_dir is not None:
        if scene_file is None:
            raise PatchSolveError("cache_dir needs scene_file (the XML the scene was loaded from)")
        h = hashlib.sha256()
        h.update(scene_hash(scene_file).encode())
        h.update(params_text(params).encode())
        h.update(
            json.dumps(
                [int(rays_per_patch), int(seed), int(dense_limit), float(tol), mi.variant(), mi.__version__]
            ).encode()
        )
        for a in (rho, emission, areas):
            h.update(np.ascontiguousarray(a).tobytes())
        key = h.hexdigest()
        cache_file = Path(cache_dir) / f"{Path(scene_file).stem}_patch_solution_{key[:16]}.npz"
        cached = _read_cache(cache_file, key)
        if cached is not None:
            _relative_errors(cached[1], cached[0], areas, emission)  # (a file written before a figure was added)
            return cached

    t0 = time.perf_counter()
    replicas = [form_factors(scene, atlas, rays_per_patch, (int(seed), r)) for r in range(2)]
    t1 = time.perf_counter()
    settings = dict(dense_limit=dense_limit, tol=tol, max_iterations=max_iterations)
    L, info = solve_patch_system(FormFactors.pooled(*replicas), rho, emission, **settings)
    La, Lb = (solve_patch_system(F, rho, emission, bound=False, **settings)[0] for F in replicas)
    info["form_factor_seconds"] = t1 - t0
    info["solve_seconds"] = time.perf_counter() - t1
    info["seed"] = int(seed)
    # The pooled solution's error is about half the replicas' difference
    # (two independent estimates of equal variance).
    info["error_estimate"] = np.abs(La - Lb) / 2.0
    _relative_errors(info, L, areas, emission)
    info["cached"] = False
    if cache_file is not None:
        meta = {k: v for k, v in info.items() if k not in _ARRAYS}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                np.savez(
                    f,
                    L=L,
                    areas=areas,
                    key=np.array(key),
                    info=np.array(json.dumps(meta)),
                    **{k: info[k] for k in _ARRAYS},
                )

        atomic_write(cache_file, write)
    return L, info
