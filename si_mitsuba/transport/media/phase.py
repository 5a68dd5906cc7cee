"""Directional state of the volume elements: the phase function on direction
bins (docs/design.md section 5; used by :mod:`si_mitsuba.transport.media.volume`
and :mod:`si_mitsuba.transport.operators.media`).

**Isotropic** scattering needs one value per voxel: ``PhaseKernel`` then
has ``count = 1`` bin, every direction falls in bin 0 and the kernel is
``1 / (4 pi)``; none of the cube-map code below runs.

**Henyey-Greenstein** (``hg`` with asymmetry ``g``) makes the light a voxel
scatters depend on the direction it leaves in, so every voxel keeps ``K =
6 n^2`` values: the radiance it scatters into each bin of a cube map with
``n x n`` bins per face (``media_phase_bins = n``, default 4: 96 bins of
about 22 degrees). The scattered radiance is piecewise constant over the
bins. Light arriving along ``w`` is charged to the bin ``k(w)`` holding
``w``, and scatters into bin ``j`` by the bin-averaged phase function

    Q[k, j] = 1 / (Omega_k Omega_j) int_{bin k} int_{bin j} p(w . w') dw' dw

(``Omega``: the bins' exact solid angles). ``Q`` is computed once by a
midpoint rule on ``s x s`` sub-bins (``s`` so that a sub-bin is at most a
quarter of a bin and half the lobe width ``1 - |g|``), then made exactly
symmetric and energy-conserving, ``sum_j Q[k, j] Omega_j = 1`` for every
``k``, by a symmetric Sinkhorn scaling: a medium of albedo 1 then loses no
light to the discretisation, and in expectation over the random rotation of
the line directions a uniform radiance field stays uniform. For ``g = 0``
it is exactly ``1 / (4 pi)``.

The operator needs, per step, the collided light of every voxel per bin of
incidence (``C[v, k]``) and contracts it with ``Q``::

    S[v, j] = albedo_v 4 pi sum_k C[v, k] Q[k, j] / depth_v

(``depth_v``: the lines' optical depth in the voxel, as for isotropic
scattering, where this is ``albedo_v sum_k C[v, k] / depth_v``). The
contraction costs ``V K^2`` multiply-adds per step and the state ``V K``
values per channel: memory grows as ``n^2`` and time, where the
contraction dominates, as ``n^4``; the volume elements refuse a grid whose
state does not fit, with the size.

``tests/test_media_phase.py`` checks the kernel's energy conservation and
its asymmetry over the bin centres against ``g``; ``benchmarks/bench_media.py
--only phase`` measures the cost of the bins against isotropic scattering
(there the ``V K`` work, gathers of the bins and the iterate, has outweighed
the ``V K^2`` contraction).

Noise: a bin's light changes only in the steps where a line direction
falls in or near it, so a sharp lobe wants more line directions per step
(``2 D``) than bins: with too few, the bins of a sharp lobe stay noisy and
their mean low. The paper's D = 128 gives 256 directions for 96 bins.

What it leaves out: phase functions other than isotropic and
Henyey-Greenstein (Rayleigh, SGGX, tabulated, blends: refused by name), a
phase function that varies in space, and resolution finer than a bin (a lobe
narrower than a bin, ``g`` near 1, is smeared over it; only the first shot
of delta emitters is shown in the exact view direction, by
``MediaTransport.scattered_towards``).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int
from ...errors import MediaError

DEFAULT_PHASE_BINS = 4

# The kernel's quadrature: at most this many sub-bins along a cube face's
# edge (6 x 48^2 = 13824 sub-directions, about 2e8 pairs: seconds), and
# about this many pair values per block (128 MiB of float64).
_MAX_FINE_EDGE = 48
_BLOCK_PAIRS = 1 << 24


def _face_solid_angle(x0, x1, y0, y1):
    """Solid angle of the cube-face rectangle [x0, x1] x [y0, y1] at distance
    1 from the centre (the standard cube-map texel formula)."""

    def A(x, y):
        return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))

    return A(x1, y1) - A(x0, y1) - A(x1, y0) + A(x0, y0)


def _cube_directions(n: int):
    """Centres (unit, ``(6 n^2, 3)``) and solid angles of the ``n x n`` bins
    of every cube face, in the order of :meth:`CubeBins.index`."""
    edges = np.linspace(-1.0, 1.0, n + 1)
    mid = 0.5 * (edges[:-1] + edges[1:])
    a, b = np.meshgrid(mid, mid, indexing="ij")  # a: slow, b: fast
    a0, b0 = np.meshgrid(edges[:-1], edges[:-1], indexing="ij")
    a1, b1 = np.meshgrid(edges[1:], edges[1:], indexing="ij")
    omega = _face_solid_angle(a0, a1, b0, b1).ravel()
    dirs = []
    for face in range(6):
        axis, sign = face // 2, (1.0 if face % 2 == 0 else -1.0)
        u, v = [(axis + 1) % 3, (axis + 2) % 3]
        d = np.zeros((n * n, 3))
        d[:, axis] = sign
        d[:, u] = a.ravel()
        d[:, v] = b.ravel()
        dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    return np.concatenate(dirs), np.tile(omega, 6)


class CubeBins:
    """The ``K = 6 n^2`` direction bins of a cube map: ``centres`` (numpy
    ``(K, 3)``), ``solid_angle`` (numpy ``(K,)``, summing to ``4 pi``) and
    ``index(w)``. Face ``2 a + (w_a < 0)`` for the major axis ``a``; on it
    the coordinates ``w_{a+1} / |w_a|`` (slow) and ``w_{a+2} / |w_a|``."""

    def __init__(self, n: int):
        self.n = int(n)
        self.count = 6 * self.n * self.n
        self.centres, self.solid_angle = _cube_directions(self.n)

    def _face(self, w: mi.Vector3f):
        """``(face, a, b)``: the cube face of ``w`` and its coordinates on
        it in units of bins, in [0, n]."""
        ax, ay, az = dr.abs(w.x), dr.abs(w.y), dr.abs(w.z)
        axis = dr.select((ax >= ay) & (ax >= az), 0, dr.select(ay >= az, 1, 2))
        major = dr.select(axis == 0, w.x, dr.select(axis == 1, w.y, w.z))
        u = dr.select(axis == 0, w.y, dr.select(axis == 1, w.z, w.x))
        v = dr.select(axis == 0, w.z, dr.select(axis == 1, w.x, w.y))
        scale = dr.rcp(dr.maximum(dr.abs(major), 1e-30)) * (0.5 * self.n)
        face = 2 * axis + dr.select(major < 0, 1, 0)
        return face, dr.fma(u, scale, 0.5 * self.n), dr.fma(v, scale, 0.5 * self.n)

    def index(self, w: mi.Vector3f) -> mi.UInt32:
        n = self.n
        face, a, b = self._face(w)
        cell = lambda c: dr.clip(mi.Int32(dr.floor(c)), 0, n - 1)
        return mi.UInt32((face * n + cell(a)) * n + cell(b))

    def corners(self, w: mi.Vector3f):
        """Bilinear interpolation between the centres of the four bins of
        ``w``'s face around it: ``[(bin, weight)] * 4``, the weights summing
        to 1 (clamped at the face's edges: there the nearest centres of the
        same face). With one bin per face: that bin, weight 1."""
        n = self.n
        face, a, b = self._face(w)
        if n == 1:
            return [(mi.UInt32(face), mi.Float(1.0))]
        out = []
        ia, ib = [dr.clip(mi.Int32(dr.floor(c - 0.5)), 0, n - 2) for c in (a, b)]
        fa, fb = [dr.clip(c - 0.5 - mi.Float(i), 0.0, 1.0) for c, i in ((a, ia), (b, ib))]
        for da, wa in ((0, 1.0 - fa), (1, fa)):
            for db, wb in ((0, 1.0 - fb), (1, fb)):
                out.append((mi.UInt32((face * n + ia + da) * n + ib + db), wa * wb))
        return out

    def index_numpy(self, w: np.ndarray) -> np.ndarray:
        """:meth:`index` for numpy directions ``(M, 3)`` (in float32, as the
        transport sees them)."""
        w = np.asarray(w, dtype=np.float32).reshape(-1, 3)
        return np.asarray(self.index(mi.Vector3f(w.T)), dtype=np.int64)

    def subdivide(self, s: int):
        """``s x s`` sub-bins of every bin, grouped by bin (bin ``k`` owns
        rows ``k s^2 .. (k + 1) s^2 - 1``): unit centres ``(K s^2, 3)`` and
        solid angles ``(K s^2,)``."""
        fine = CubeBins(self.n * s)
        order = np.argsort(self.index_numpy(fine.centres), kind="stable")
        return fine.centres[order], fine.solid_angle[order]


def hg(g: float, cos_theta):
    """The Henyey-Greenstein phase function of the angle between the
    directions of travel before and after scattering (Mitsuba's ``hg``:
    ``g > 0`` scatters forward); it integrates to 1 over the sphere. numpy
    or Dr.Jit arrays."""
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) / (4.0 * math.pi) * denom**-1.5


class PhaseKernel:
    """The phase function of a medium on direction bins (module docstring):
    ``count`` bins (1 for isotropic), ``index(w)``, ``matrix`` (numpy ``(K,
    K)``, ``Q``), ``rows(w)`` (the bin averages for exact incident
    directions) and ``contract(collided, depth, albedo)``."""

    def __init__(self, g: float = 0.0, bins: int = DEFAULT_PHASE_BINS, isotropic: bool = True):
        self.g = float(g)
        self.isotropic = bool(isotropic)
        if self.isotropic:
            self.bins, self.count = None, 1
            self.matrix = np.full((1, 1), 1.0 / (4.0 * math.pi))
            self.solid_angle = np.array([4.0 * math.pi])
            self._matrix = None
            return
        self.bins = CubeBins(bins)
        self.count = self.bins.count
        self.solid_angle = self.bins.solid_angle
        bin_width = 0.5 * math.pi / self.bins.n
        # Sub-bins of at most a quarter bin and half the lobe width, within
        # the quadrature's budget (a narrower lobe still conserves energy:
        # every row is normalised; its shape within a sub-bin is lost).
        wanted = int(math.ceil(bin_width / (0.5 * (1.0 - abs(self.g)))))
        self.sub = max(4, min(wanted, _MAX_FINE_EDGE // self.bins.n))
        self._fine = self.bins.subdivide(self.sub)
        self.matrix = self._kernel()
        self._matrix = mi.Float(self.matrix.ravel().astype(np.float32))
        dr.make_opaque(self._matrix)

    def __repr__(self):
        if self.isotropic:
            return "PhaseKernel[isotropic]"
        return f"PhaseKernel[hg g={self.g:g}, {self.count} bins ({self.bins.n}x{self.bins.n} per cube face)]"

    # ------------------------------------------------------------ build
    def _averages(self, w: np.ndarray) -> np.ndarray:
        """``(M, K)``: for each unit ``w`` (travel direction of the incident
        light), the mean of ``p`` over every bin, normalised so that
        ``sum_j row_j Omega_j = 1`` exactly."""
        dirs, omega = self._fine
        K, s2 = self.count, self.sub**2
        out = np.zeros((len(w), K))
        rows = max(1, _BLOCK_PAIRS // len(dirs))
        for start in range(0, len(w), rows):
            chunk = w[start : start + rows]
            p = hg(self.g, np.clip(chunk @ dirs.T, -1.0, 1.0)) * omega  # energy per sub-bin
            p /= p.sum(axis=1, keepdims=True)
            out[start : start + len(chunk)] = p.reshape(len(chunk), K, s2).sum(axis=2) / self.solid_angle
        return out

    def _kernel(self) -> np.ndarray:
        dirs, omega = self._fine
        K, s2 = self.count, self.sub**2
        # Energy into each bin from every sub-bin of incidence, summed per
        # bin of incidence (whole bins per block).
        coupling = np.zeros((K, K))
        per_block = max(1, _BLOCK_PAIRS // len(dirs) // s2)
        for first in range(0, K, per_block):
            last = min(K, first + per_block)
            block = slice(first * s2, last * s2)
            energy = self._averages(dirs[block]) * self.solid_angle * omega[block, None]
            coupling[first:last] = energy.reshape(last - first, s2, K).sum(axis=1)
        # coupling[k, j] = Omega_k Q[k, j] Omega_j: symmetric in exact
        # arithmetic; make it so, then scale symmetrically until every row
        # sums to Omega_k (energy conservation), a few Sinkhorn sweeps.
        coupling = 0.5 * (coupling + coupling.T)
        d = np.ones(self.count)
        for _ in range(200):
            row = d * (coupling @ d)
            if np.abs(row / self.solid_angle - 1).max() < 1e-13:
                break
            d *= np.sqrt(self.solid_angle / row)
        coupling = d[:, None] * coupling * d[None, :]
        return coupling / np.outer(self.solid_angle, self.solid_angle)

    # ------------------------------------------------------------ use
    def index(self, w: mi.Vector3f) -> mi.UInt32:
        """The bin of each travel direction ``w`` (0 when isotropic)."""
        if self.isotropic:
            return dr.zeros(mi.UInt32, dr.width(w))
        return self.bins.index(w)

    def corners(self, w: mi.Vector3f):
        """``[(bin, weight)]``: the bins (and weights summing to 1) that
        interpolate the state bilinearly in the direction ``w``
        (:meth:`CubeBins.corners`; the one bin 0 when isotropic)."""
        if self.isotropic:
            return [(dr.zeros(mi.UInt32, dr.width(w)), mi.Float(1.0))]
        return self.bins.corners(w)

    def rows(self, w: np.ndarray) -> np.ndarray:
        """``(M, K)``: the light scattered into each bin per unit of light
        arriving along each exact direction ``w`` (``(M, 3)``), i.e. the bin
        averages of ``p``."""
        w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
        if self.isotropic:
            return np.full((len(w), 1), 1.0 / (4.0 * math.pi))
        norm = np.linalg.norm(w, axis=1, keepdims=True)
        return self._averages(w / np.where(norm > 0, norm, 1.0))

    def mean_cosine(self) -> float:
        """``sum_kj Omega_k Q[k, j] Omega_j (c_k . c_j) / 4 pi`` over the bin
        centres ``c``: the discretised kernel's asymmetry (``g`` for an exact
        one)."""
        if self.isotropic:
            return 0.0
        c = self.bins.centres
        w = self.solid_angle
        return float((w[:, None] * self.matrix * w[None, :] * (c @ c.T)).sum() / (4.0 * math.pi))

    def contract(self, collided: mi.Color3f, depth: mi.Float, albedo: mi.Color3f) -> mi.Color3f:
        """The scattered radiance ``S[v, j]`` (``V K`` entries, bin fastest)
        from the collided light per voxel and bin of incidence ``C[v, k]``
        and the optical depth per voxel (module docstring). A voxel no line
        met (``depth = 0``) scatters nothing."""
        met = depth > 0
        if self.isotropic:
            return dr.select(met, albedo * collided / dr.select(met, depth, 1.0), 0.0)
        V, K = dr.width(depth), self.count
        return _contract(self._matrix, collided, depth, albedo, V, K)


@dr.syntax
def _contract(Q, collided, depth, albedo, V, K):
    index = dr.arange(mi.UInt32, V * K)
    v = index // K
    j = index - v * K
    # ------------------------------------------------------------ loop state
    k = mi.UInt32(0)  # bin of incidence
    acc = dr.zeros(mi.Color3f, V * K)  # sum_k C[v, k] Q[k, j]

    while k < K:
        acc += dr.gather(mi.Color3f, collided, v * K + k) * dr.gather(mi.Float, Q, k * K + j)
        k += 1
    d = dr.gather(mi.Float, depth, v)
    met = d > 0
    return dr.select(met, dr.gather(mi.Color3f, albedo, v) * (4.0 * math.pi) * acc / dr.select(met, d, 1.0), 0.0)


def describe_phase(medium, bins: int = DEFAULT_PHASE_BINS) -> tuple[float, bool, int]:
    """``(g, isotropic, K)`` of ``medium``'s phase function (``K`` bins per
    voxel), without building the kernel; a ``MediaError`` naming the medium
    and the phase function when it is neither isotropic nor
    Henyey-Greenstein, or naming ``media_phase_bins`` when that is bad."""
    name = medium.id() or medium.class_name()
    phase = medium.phase_function()
    kind = phase.class_name()
    if kind == "IsotropicPhaseFunction":
        return 0.0, True, 1
    if kind != "HGPhaseFunction":
        raise MediaError(
            f"medium '{name}': phase function {kind} is not supported (isotropic and Henyey-Greenstein are)"
        )
    bins = check_int(bins, "parameter media_phase_bins", 1, error=MediaError)
    g = float(np.asarray(mi.traverse(phase)["g"]).ravel()[0])
    if not -1.0 < g < 1.0:
        raise MediaError(f"medium '{name}': Henyey-Greenstein g = {g:g} is outside (-1, 1)")
    if g == 0.0:
        return 0.0, True, 1
    return g, False, 6 * int(bins) ** 2
