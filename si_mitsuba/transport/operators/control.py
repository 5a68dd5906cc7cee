"""A control variate for the random-directions operator (docs/design.md
section 5.4.1), a :class:`~si_mitsuba.transport.operators.protocol.TransportOperator`
around :class:`~si_mitsuba.transport.operators.directions.RandomDirections`.

The control. A step's lines estimate, besides ``X = T*_m L``, the transport
of the unit radiance: ``z_i = (T*_m 1)_i / rho_i``, the step's share of patch
``i``'s hemisphere that sees a patch (:meth:`RandomDirections.apply_unit`:
the fourth float of the packet the walk already carries, no access of its
own). Its expectation is known up to the escape fraction ``e_i``, the
cosine-weighted fraction of the hemisphere that sees no patch:
``E[z_i] = 1 - e_i``. With ``ehat_m`` an unbiased estimate of ``e`` drawn
independently of the step's lines,

    U_i = z_i - (1 - ehat_i),     E[U_i | L] = 0,

and every step ``S = X - h U`` with a weight ``h`` per patch and channel that
is fixed before the step's lines are drawn has ``E[S | L] = T L``: the step
stays unbiased whatever ``h``.

The weight. ``Var(S_i) = Var(X_i) - 2 h Cov(X_i, U_i) + h^2 Var(U_i)`` is least
at ``h* = Cov(X_i, U_i) / Var(U_i)`` (per channel), where it is ``Var(X_i) (1 -
corr^2)``: never above the plain step's. Two modes:

* ``mean``: ``h = rho c``, ``c`` the area-weighted mean of ``L`` per channel
  (a device reduction): ``S = T*(L - c) + rho (1 - ehat) c``, the constant
  control radiance ``c``. (Patches of reflectance 1 in a channel take no correction there, ``h =
  0``: they may form a lossless enclosure, where zero-mean noise never
  decays.) Exact where ``L`` is uniform: in a closed furnace
  of uniform radiance ``X = rho c z`` and ``S = rho c`` to rounding. Where
  ``L`` is far from uniform (an open scene of one bright and one dark
  plate) ``h`` is far from ``h*`` and the step can be noisier than the plain
  one.
* ``optimal`` (the default, ``control = "auto"``): ``h = beta rho c``, one
  weight ``beta`` per channel that minimises the area-weighted variance of
  the step over the patches, ``sum_i A_i Var(S_i)``:

      beta = sum_i A_i Cov(X_i, V_i) / sum_i A_i Var(V_i),   V = rho c U,

  (``V`` the ``mean`` mode's correction: ``beta = 1`` is ``mean``, ``beta =
  0`` the plain step), the moments per patch from float64 running sums over
  the *previous* steps (sample moments, centred per patch), then pooled by
  area; before :data:`MIN_LEARNED` steps ``beta`` is its prior, 1 where
  the survey below finds the scene closed and 0 elsewhere (``ehat``'s noise,
  one ray a patch, can outweigh the gain of a step whose many directions
  already estimate ``z`` well: the first steps stay plain there). ``beta`` depends only
  on earlier steps, so ``E[beta V_m | past] = beta E[V_m | past] = 0`` and
  the step stays exactly unbiased; as the sums grow ``beta`` tends to the
  best weight of this family, whose variance is not above the plain step's
  (``beta = 0``) nor the ``mean`` mode's (``beta = 1``). One weight pooled
  over all patches, not one per patch: a small patch's lines meet it in few
  steps, and a per-patch slope from those few is a ratio of noisy moments
  with a heavy tail. The centring keeps the uniform closed furnace exact:
  there ``X - Xbar = V - Vbar`` per patch, so ``beta = 1`` to rounding. The
  sums are the operator's own state: a new operator (a change of
  materials) or :meth:`ControlVariate.restart` (a reset) starts them anew.

The decision. At :data:`DECIDE_AT` learned steps (one host read in the
run) the control weighs what it removes against what it costs: ``R``, the
share of the plain step's area-weighted variance that the fitted weight
removes (``sum_k cov_k^2 / var(V)_k`` over ``sum_k var(X)_k``, from the same
sums), buys ``1 / (1 - R)`` times the steps' worth of variance, and a step
with the control costs about ``1 + rays / lines + FIXED_COST`` plain ones
(its escape rays against the step's lines, its fixed kernels). Where the
first is the smaller, the control switches itself off for good: the steps
are the plain operator's, without escape rays; elsewhere the weight of
the decision stays for good and the sums stop (decisions from earlier
steps: still unbiased). ``var(X)`` over the steps includes the drift of the
iterate, so ``R`` errs low: towards off.

The escape estimate. ``ehat`` never uses the transport's sampler: a survey
at construction casts :data:`SURVEY_RAYS` cosine rays from every patch (a
PCG32 of the fixed :data:`SURVEY_SEED`) and splits the patches into *open*
ones (a survey ray escaped) and *closed* ones (none did). Each step then
casts ``rays`` cosine rays from every open patch, and from a window of
``w = ceil(SPOT_SHARE n_closed)`` consecutive closed patches (cyclically,
at a uniform random start) with the weight ``n_closed / w``: each closed
patch is in the window with probability ``w / n_closed`` exactly, so
``E[ehat_i] = e_i`` for every patch, the survey's classification
notwithstanding (a closed patch that does see an opening is still
estimated without bias, with more noise). The step's rays come from the
PCG32 of :data:`SEED` on the stream of the step's number: independent of the
step's lines, and of when they are cast (those of :data:`ESCAPE_BLOCK` steps
are cast together, :meth:`ControlVariate.escape_rays`). In a closed scene every ray meets a patch, ``ehat = e = 0``
exactly, and a step casts only the window's rays.

The tangent and the gradients' chain (:meth:`follower`) take the ``mean``
mode on their own escape stream where the scene is closed (linear in what
it transports, which the tangent iteration needs, and without the primal's
sums), the plain operator elsewhere.
"""

from __future__ import annotations

import math
import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_choice, check_int
from ...errors import ParameterError

MODES = ("mean", "optimal")
"""The weight ``h`` of the control (module docstring)."""

ESCAPE_RAYS = 1
"""Rays per open patch and step of the escape estimate ``ehat_m``."""

SURVEY_RAYS = 64
"""Rays per patch of the survey that tells open patches from closed ones."""

SURVEY_MAX_RAYS = 1 << 21
"""At most this many survey rays in all (fewer per patch in huge atlases, at least one each)."""

SPOT_SHARE = 1.0 / 64.0
"""The share of the closed patches a step casts escape rays from (the window)."""

SEED = 0xC0E7
"""The seed of the step's escape rays' PCG32 (its stream is the step's number)."""

SURVEY_SEED = 0xC0E8
"""The seed of the survey's PCG32."""

UPDATE_EVERY = 8
"""The weight is fitted anew every this many learned steps (it then stays,
still a function of earlier steps only), which spares the fit's reduction
at the other steps."""

SUMS = 5
"""Running sums per patch and channel: X, V, X V, V^2, X^2."""

DECIDE_AT = 64
"""Learned steps at which the control decides, once, whether it pays (:meth:`ControlVariate._decide`)."""

FIXED_COST = 0.25
"""The control's fixed kernels a step (its reductions, the sums' update), as a share of a step, in the decision."""

MIN_LEARNED = 8
"""Steps in the sums before the learned weight is used (before: the prior,
``ControlVariate.prior``)."""

ESCAPE_BLOCK = 64
"""The steps whose escape rays one kernel casts (:meth:`ControlVariate.escape_fractions`):
a step's few rays, traced alone, cost the tracing of their program, not their work."""

ESCAPE_BLOCK_RAYS = 1 << 16
"""At most this many escape rays cast together (fewer steps a block where a step casts many)."""

FOLLOWER_SEED = 0xC0E9
"""The seed of a :meth:`ControlVariate.follower`'s escape rays."""


_SURVEYS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Each atlas's survey (``escaped`` per patch), made once: the operator made
anew on the same patches after a change of materials reuses it (a change of
geometry builds a new atlas)."""


class ControlVariate:
    """``X - h U`` (module docstring) around the random-directions operator
    ``directions`` (its ``inner``; what the wrapper does not define is read
    from it: ``lines``, ``directions``, ``gain``, ``bundle``, ...);
    ``mode``: one of :data:`MODES`; ``rays``: escape rays per open patch and
    step; ``seed``: of the step's escape rays. The protocol's
    ``draw``, ``values_per_step`` and ``emission`` are the inner operator's:
    the transport's sequence is consumed exactly as without the control."""

    pairs = True

    def __init__(
        self, directions, mode: str = "optimal", rays: int = ESCAPE_RAYS, seed: int = SEED, closed_only: bool = False
    ):
        self.inner = directions
        self.closed_only = bool(closed_only)  # (control = auto) off from the start where the survey finds an opening
        self.atlas = directions.atlas
        self.mode = check_choice(mode, "ControlVariate: mode", MODES)
        self.rays = check_int(rays, "ControlVariate: rays per patch and step", 1)
        self.seed = seed
        area = np.asarray(self.atlas.area64, np.float64)
        self._weights = mi.Float((area / area.sum() if area.sum() > 0 else area).astype(np.float32))
        self._zero = dr.zeros(mi.UInt32, int(self.atlas.count))  # the index of _spread
        dr.make_opaque(self._zero)
        # rho where it is below 1, else 0: a patch of reflectance 1 may belong to a lossless enclosure
        # (contraction 1, allowed where it emits nothing), where the control's zero-mean noise would
        # never decay; those patches take no correction (a fixed choice: the step stays unbiased).
        rho = self.atlas.rho
        self._rho = mi.Color3f(*(dr.select(rho[k] < 1.0, rho[k], 0.0) for k in range(3)))
        dr.eval(self._rho)
        self._survey()
        self.restart()

    def restart(self) -> None:
        """Back to step 0: the escape rays' stream from its start, the running sums empty."""
        self.steps = 0
        self.learned = 0  # steps in the running sums (mode optimal)
        count = int(self.atlas.count)
        # Per patch and channel: sums of X, V, X V, V^2 and X^2 over the learned steps.
        self._sums = [dr.zeros(mi.Array3f64, count) for _ in range(SUMS)]
        self._beta = None  # the weight of the latest fit (weight())
        self.off = False  # switched off for good by the decision (DECIDE_AT)
        self.decision = None  # what the decision saw (a diagnostic)
        self.settled = False  # decided: the weight (or off) stays, the sums stop
        self._escape_block = None  # (first step, patch, escaped) of the latest block's escape rays
        if self.closed_only and self.open.size:
            # An open scene: the pooled weight, fitted to the bright patches, adds to the dim ones a
            # noise of the scale of the mean radiance (their means can go below 0), and the decision
            # turned it off on every open scene measured: off before any step.
            self.off = self.settled = True
            self.decision = {"removed_share": None, "cost": None, "off": True, "open_patches": int(self.open.size)}
        dr.eval(self._weights, *self._sums)

    def state(self) -> tuple[dict, np.ndarray]:
        """``({"steps", "learned", "beta"}, sums)``: the step count (the
        escape rays' stream), the latest fitted weight, whether the decision
        switched the control off, and the running sums, numpy ``(5, 3, P)``
        float64 (X, V, X V, V^2, X^2): what :meth:`set_state` restores, so a resumed run
        steps as an unbroken one."""
        sums = np.stack([np.stack([np.asarray(t[k], np.float64) for k in range(3)]) for t in self._sums])
        beta = None if self._beta is None else [float(self._beta[k][0]) for k in range(3)]
        counts = {"steps": int(self.steps), "learned": int(self.learned), "beta": beta, "off": self.off}
        return {**counts, "settled": self.settled}, sums

    def set_state(self, counts: dict, sums: np.ndarray) -> None:
        """Restore a :meth:`state` of a control of the same atlas (raises
        :class:`~si_mitsuba.errors.ParameterError` on another shape)."""
        count = int(self.atlas.count)
        sums = np.asarray(sums, np.float64)
        if sums.shape != (SUMS, 3, count):
            raise ParameterError(
                f"ControlVariate.set_state: sums have shape {sums.shape}, this control needs ({SUMS}, 3, {count})"
            )
        self.steps = check_int(counts["steps"], "ControlVariate.set_state: steps", 0)
        self.learned = check_int(counts["learned"], "ControlVariate.set_state: learned", 0)
        self._sums = [mi.Array3f64(*(mi.Float64(t[k]) for k in range(3))) for t in sums]
        beta = counts.get("beta")
        self._beta = None if beta is None else mi.Color3f(*(float(b) for b in beta))
        self.off = bool(counts.get("off", False))
        self.settled = bool(counts.get("settled", False))
        dr.eval(*self._sums)

    # ------------------------------------------------------------ the survey
    def _survey(self) -> None:
        """Open and closed patches (module docstring) and the fixed index
        arrays of a step's escape rays."""
        count = int(self.atlas.count)
        n = max(1, min(SURVEY_RAYS, SURVEY_MAX_RAYS // max(count, 1)))
        escaped = _SURVEYS.get(self.atlas)
        if escaped is not None and escaped.shape == (count,):
            pass  # this atlas's survey (its geometry is fixed; a change of materials keeps the atlas)
        elif count:
            index = dr.arange(mi.UInt32, count * n)
            rng = mi.PCG32(size=count * n, initstate=mi.UInt64(SURVEY_SEED))
            u_point = mi.Point2f(rng.next_float32(), rng.next_float32())
            _, valid = self.atlas.cosine_landing(
                index // n, u_point, mi.Point2f(rng.next_float32(), rng.next_float32())
            )
            escaped = ~np.asarray(valid).reshape(count, n).all(axis=1)
            _SURVEYS[self.atlas] = escaped
        else:
            escaped = np.zeros(0, bool)
        self.open = np.flatnonzero(escaped).astype(np.uint32)
        # beta before it is learned: 1 where the survey found the scene closed (ehat is 0 there and the
        # mean control exact for a uniform L), else 0 (the plain step: ehat's noise can outweigh the gain).
        self.prior = 0.0 if self.open.size else 1.0
        closed = np.flatnonzero(~escaped).astype(np.uint32)
        self.window = 0 if closed.size == 0 else max(1, math.ceil(SPOT_SHARE * closed.size))
        self._closed = mi.UInt32(closed)
        self._n_closed = int(closed.size)
        # Slot s of a step's rays (rays per slot): open patch s, or the window's entry s - n_open.
        r, n_open = self.rays, int(self.open.size)
        slots = n_open + self.window
        slot = np.repeat(np.arange(slots, dtype=np.uint32), r)
        self._slot_open = mi.Bool(slot < n_open)
        self._open_patch = mi.UInt32(
            self.open[np.minimum(slot, max(n_open - 1, 0))] if n_open else np.zeros(slot.size, np.uint32)
        )
        self._window_pos = mi.UInt32(np.where(slot < n_open, 0, slot - n_open).astype(np.uint32))
        weight = np.where(slot < n_open, 1.0 / r, self._n_closed / max(self.window, 1) / r)
        self._ray_weight = mi.Float(weight.astype(np.float32))
        dr.eval(self._closed, self._slot_open, self._open_patch, self._window_pos, self._ray_weight)

    @property
    def rays_per_step(self) -> int:
        """The escape rays a step casts."""
        return (int(self.open.size) + self.window) * self.rays

    def __getattr__(self, name):
        # What the wrapper does not define is the inner operator's (lines, directions, gain, bundle, flux, ...).
        if name == "inner":  # not yet set: no inner operator to ask
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def bundles(self):
        return self.inner

    @property
    def values_per_step(self) -> int:
        return self.inner.values_per_step

    def emission(self) -> mi.Color3f:
        return self.inner.emission()

    def draw(self, sampler: mi.Sampler):
        self.steps += 1
        return self.inner.draw(sampler)

    def follower(self):
        """The operator for the tangent iteration and the gradients' chain:
        where the survey found the scene closed, the ``mean`` mode (linear in
        what it transports) on its own escape stream; elsewhere the plain
        inner operator (the ``optimal`` weight is not linear, and the
        ``mean`` mode's escape noise can outweigh its gain there: the
        :attr:`prior` rule)."""
        return ControlVariate(self.inner, "mean", self.rays, FOLLOWER_SEED) if self.prior == 1.0 else self.inner

    # ------------------------------------------------------------ the step
    def control(self, L: mi.Color3f) -> mi.Color3f:
        """``c``: the area-weighted mean of ``L`` per channel (one entry)."""
        return mi.Color3f(*_sums(mi.Float, [self._weights * L[k] for k in range(3)]))

    def _pending_control(self, L: mi.Color3f) -> mi.Float:
        """:meth:`control` left pending: the three sums scatter-added into a
        three-entry array and not evaluated, so that the step's first
        kernel over the patches (the walk's packing of ``L``) computes them
        too; :meth:`_spread` reads them."""
        target = dr.zeros(mi.Float, 3)
        for k in range(3):
            dr.scatter_reduce(dr.ReduceOp.Add, target, self._weights * L[k], mi.UInt32(k), mode=dr.ReduceMode.Local)
        return target

    def _spread(self, target: mi.Float) -> mi.Color3f:
        """The entries of :meth:`_pending_control`'s array at every patch (a
        gather by a fixed opaque index: no copy of its own, as a gather by a
        literal index makes)."""
        return mi.Color3f(*(dr.gather(mi.Float, target, self._zero + k) for k in range(3)))

    def escape_fractions(self, step: int) -> mi.Float:
        """``ehat`` per patch from step ``step``'s escape rays: from every open
        patch ``rays`` cosine rays, from the window of closed patches as many
        with the weight ``n_closed / w`` (module docstring); PCG32 of the
        seed on the stream ``step``, independent of the transport. The rays
        of :meth:`escape_block_steps` consecutive steps are cast together
        (:meth:`escape_rays`) and kept; a step adds its own."""
        count, total = int(self.atlas.count), self.rays_per_step
        escapes = dr.zeros(mi.Float, count)
        if total == 0:
            return escapes
        steps = self.escape_block_steps
        first = step - step % steps
        if self._escape_block is None or self._escape_block[0] != first:
            self._escape_block = (first, *self.escape_rays(first, steps))
        _, patches, escaped = self._escape_block
        # The step's rays within the block, at an opaque offset (one kernel for every step).
        lane = dr.opaque(mi.UInt32, (step - first) * total) + dr.arange(mi.UInt32, total)
        patch, out = dr.gather(mi.UInt32, patches, lane), dr.gather(mi.Bool, escaped, lane)
        # Atomic adds (Direct): a few rays into an array of every patch, where the default (a copy of
        # the array per thread, then their sum) would clear and add whole arrays. Deterministic: a
        # patch's rays all carry its one weight, and adding equal values gives one sum in any order.
        dr.scatter_reduce(dr.ReduceOp.Add, escapes, self._ray_weight, patch, out, mode=dr.ReduceMode.Direct)
        return escapes

    @property
    def escape_block_steps(self) -> int:
        """How many steps' escape rays one kernel casts: :data:`ESCAPE_BLOCK`,
        fewer where their rays would exceed :data:`ESCAPE_BLOCK_RAYS` (at
        least one)."""
        return max(1, min(ESCAPE_BLOCK, ESCAPE_BLOCK_RAYS // max(self.rays_per_step, 1)))

    def escape_rays(self, first: int, steps: int):
        """``(patch, escaped)`` of the escape rays of the ``steps`` steps from
        ``first`` on, step after step (``T = rays_per_step`` lanes each): the
        patch each ray leaves and whether it met no patch. Step ``m``'s rays
        take the PCG32 streams of ``mi.PCG32(size=T, initstate=seed,
        initseq=m T + arange(T))`` (lane ``i``: state ``seed + i``, sequence
        ``m T + 2 i``), the window's start that of ``mi.PCG32(size=1,
        initstate=seed ^ 0x5EED, initseq=m)``: the same rays however many
        steps are cast together."""
        atlas, total = self.atlas, self.rays_per_step
        lanes = total * steps
        lane = dr.arange(mi.UInt32, lanes)
        which, index = lane // total, lane % total
        # The first step's number as an opaque value: a literal would compile a kernel of its own every block.
        stream = dr.opaque(mi.UInt64, first) + mi.UInt64(which)
        n_closed = max(self._n_closed, 1)
        # (seeded explicitly: the constructor adds the lane's number, here the block's, to both words)
        start_rng = mi.PCG32(lanes)
        start_rng.seed(mi.UInt64(self.seed ^ 0x5EED), stream)
        start = dr.minimum(mi.UInt32(start_rng.next_float32() * n_closed), n_closed - 1)
        rng = mi.PCG32(lanes)
        rng.seed(mi.UInt64(self.seed) + mi.UInt64(index), stream * total + mi.UInt64(index) * 2)
        slot_open = dr.gather(mi.Bool, self._slot_open, index)
        patch = dr.gather(mi.UInt32, self._open_patch, index)
        if self._n_closed:
            window = (start + dr.gather(mi.UInt32, self._window_pos, index)) % n_closed
            patch = dr.select(slot_open, patch, dr.gather(mi.UInt32, self._closed, window, ~slot_open))
        u_point = mi.Point2f(rng.next_float32(), rng.next_float32())
        _, valid = atlas.cosine_landing(patch, u_point, mi.Point2f(rng.next_float32(), rng.next_float32()))
        escaped = ~valid
        dr.eval(patch, escaped)
        return patch, escaped

    def stay_fractions(self, step: int) -> mi.Float:
        """``1 - ehat`` per patch (:meth:`escape_fractions`)."""
        return 1.0 - self.escape_fractions(step)

    def weight(self) -> mi.Color3f:
        """``beta`` per channel (one entry): the area-pooled ratio of the
        per-patch centred moments ``cov(X, V) / var(V)`` over the steps
        learned so far (module docstring); :attr:`prior` before
        :data:`MIN_LEARNED` steps, 0 where ``V`` has not varied."""
        n = self.learned
        if self.mode != "optimal":
            return mi.Color3f(1.0)
        if n < MIN_LEARNED:
            return mi.Color3f(self.prior)
        if self.settled:  # the weight of the decision, for good
            return self._beta
        if self._beta is None or n % UPDATE_EVERY == 0:
            self._beta, gain = self._fit(n)
            dr.eval(self._beta, gain)
            if n == DECIDE_AT:
                self._decide(gain)
        return self._beta

    def _decide(self, gain: mi.Float64) -> None:
        """At :data:`DECIDE_AT` learned steps (one host read in the run):
        switch the control off for good where the share ``R`` of the step's
        variance its weight removes does not pay for its cost, ``1 / (1 -
        R) < 1 + rays / lines + FIXED_COST`` (escape rays against the step's
        lines, plus its fixed kernels); the step is then the plain one (a
        decision from earlier steps: still unbiased)."""
        R = min(max(float(gain[0]), 0.0), 1.0 - 1e-12)
        cost = 1.0 + self.rays_per_step / max(self.inner.lines_per_step, 1) + FIXED_COST
        self.off = 1.0 / (1.0 - R) < cost
        self.settled = True
        self.decision = {"removed_share": R, "cost": cost, "off": self.off}

    def _fit(self, n: int) -> mi.Color3f:
        """``(beta, R)`` from the sums of ``n`` steps (:meth:`weight`), one
        kernel: ``R = sum_k cov_k^2 / var(V)_k / sum_k var(X)_k``, the share of
        the plain step's area-weighted variance the weight removes."""
        inv_n = dr.opaque(mi.Float64, 1.0 / n)
        sx, sv, sxv, svv, sxx = self._sums
        mean_x = sx * inv_n
        mean_v = sv * inv_n
        cov = sxv * inv_n - sx * inv_n * mean_v
        var = svv * inv_n - mean_v * mean_v
        area = mi.Float64(self._weights)
        var_x = dr.maximum(sxx * inv_n - mean_x * mean_x, 0.0)
        totals = _sums(
            mi.Float64,
            [area * cov[k] for k in range(3)]
            + [area * dr.maximum(var[k], 0.0) for k in range(3)]
            + [area * var_x[k] for k in range(3)],
        )
        num, den, plain = (mi.Array3f64(*totals[3 * j : 3 * j + 3]) for j in range(3))
        ok = den > 0
        beta = dr.select(ok, num / dr.select(ok, den, 1.0), 0.0)
        removed = dr.select(ok, num * beta, 0.0)
        total = plain[0] + plain[1] + plain[2]
        gain = dr.select(total > 0, (removed[0] + removed[1] + removed[2]) / dr.select(total > 0, total, 1.0), 0.0)
        return mi.Color3f(beta), gain

    def _learn(self, X: mi.Color3f, V: mi.Color3f) -> None:
        """The step's terms added to the running sums, scheduled (computed in
        the kernel that evaluates the step's result)."""
        if self.mode != "optimal" or self.settled:
            return
        x64, v64 = mi.Array3f64(X), mi.Array3f64(V)
        adds = (x64, v64, x64 * v64, v64 * v64, x64 * x64)
        self._sums = [total + add for total, add in zip(self._sums, adds)]
        self.learned += 1
        dr.schedule(*self._sums)

    def _controlled(self, X: mi.Color3f, z: mi.Float, c: mi.Float, step: int) -> mi.Color3f:
        V = self._rho * self._spread(c) * (z - self.stay_fractions(step))
        out = X - self.weight() * V  # the weight of the earlier steps only
        self._learn(X, V)
        return out

    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        if self.atlas.count == 0 or self.off:
            self.steps += 1
            return self.inner.apply(L, sampler)
        step = self.steps
        drawn = self.inner.draw(sampler)
        c = self._pending_control(L)  # (computed in the walk's packing of L, after the draw's kernels)
        X, z = self.inner.transport_unit(L, drawn)
        self.steps = step + 1
        return self._controlled(X, z, c, step)

    def apply_pair(self, L: mi.Color3f, direct: mi.Color3f, sampler: mi.Sampler):
        """``(T* L, T* direct)`` along one step's lines, the control on ``L`` only."""
        if self.atlas.count == 0 or self.off:
            self.steps += 1
            return self.inner.apply_pair(L, direct, sampler)
        step = self.steps
        drawn = self.inner.draw(sampler)
        c = self._pending_control(L)
        X, transported, z = self.inner.transport_unit(L, drawn, direct)
        self.steps = step + 1
        return self._controlled(X, z, c, step), transported


def _sums(kind, values: list):
    """The sums of the arrays ``values`` (of one width), as entries of type
    ``kind`` (one each): one kernel for all of them (scatter-adds into one
    small array, reduced within each SIMD packet first), where a
    ``dr.sum`` each would launch two."""
    target = dr.zeros(kind, len(values))
    for k, v in enumerate(values):
        dr.scatter_reduce(dr.ReduceOp.Add, target, v, mi.UInt32(k), mode=dr.ReduceMode.Local)
    dr.eval(target)
    return [dr.gather(kind, target, mi.UInt32(k)) for k in range(len(values))]
