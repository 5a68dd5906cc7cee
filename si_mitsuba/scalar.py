r"""The scalar model of stochastic iteration (paper, section III).

The "transport equation" ``L = Le + a L`` (``0 <= a < 1``) has the exact
solution ``Le / (1 - a)``. Stochastic iteration replaces the multiplication
by ``a`` with a random factor ``a*_m`` that is 1 with probability ``a`` and 0
otherwise: one step draws ``r_m`` from the studied stream and sets
``a*_m = 1`` if ``r_m < a`` else 0, then

    L_m = Le + a*_m L_{m-1},   L_0 = Le,

and the estimate after ``M`` steps is the mean of ``L_1 .. L_M``. The model
measures how close a uniform sequence comes to the infinite-uniformity the
method needs: a run of ``k`` consecutive values below ``a`` is a k-tuple
event, and near ``a = 1`` long runs (high-order uniformity) dominate.

What is computed, and how
-------------------------
* Every iterate is ``L_m = Le * k_m`` with the integer run length
  ``k_m = k_{m-1} + 1`` if ``r_m < a`` else 1 (``k_0 = 1``). The model sums
  the integers ``k_m`` exactly in a ``UInt64`` per trial and forms the mean
  once, at a checkpoint, as ``Le * S_M / M`` rounded correctly to float64.
  There is no running float mean that could stagnate.
  ``S_M <= sum_{m=1}^{M} (m + 1) = M (M + 3) / 2``, which fits in 64 bits
  for every ``M <= MAX_ITERATIONS = 6_074_000_998``; longer runs are refused
  (ValueError naming ``iterations``), never wrapped.
* The test ``r_m < a`` compares the generator's double-precision value
  (``generators.md``: ``rand() / 32767.0``, ``x / 2^48``, ...) with ``a`` in
  Float64, so a run matches an independent double-precision implementation
  step for step.
* Trials run side by side as lanes of one compiled Dr.Jit kernel: a symbolic
  loop over the steps between two checkpoints, with the generators' lane
  object (:func:`si_mitsuba.generators.lanes`) in the loop state. Trial ``t``
  uses the stream seeded ``seed + t``. Host-buffered generators (mt19937,
  truerandom) are refilled between chunks of at most their ``capacity``.
* The deterministic sequences (halton, hammersley, pi_powers) have one
  stream: ``trials`` must be 1, and the run is one lane of the same loop.
  Hammersley repeats after ``m`` values; pi_powers ends at its maximal
  length (:func:`sequence_length`; asking for more is a GeneratorError
  raised before anything runs).
* The memory of a run (the lanes' state and blocks, the per-trial sums at
  every checkpoint) is estimated from ``trials`` and the checkpoints and
  checked before anything is allocated
  (:func:`si_mitsuba.checks.check_allocation`: a ResourceError naming
  ``trials`` or ``checkpoints``).

What it leaves out
------------------
Only the one-dimensional model of the paper: no spatial transport, no
adaptive densities. ``seconds`` are wall-clock times of the whole lane
batch (all trials together); the first segment includes tracing and, on a
cold kernel cache, the JIT compilation.

Usage::

    import si_mitsuba.scalar as scalar
    res = scalar.run("mt19937", 0.99, 10**6, trials=100, seed=1)
    res.checkpoints          # steps M at which estimates were recorded
    res.estimate             # numpy (len(checkpoints), trials)
    res.error()              # relative |estimate - exact| / exact
    scalar.ideal_moments(0.99, res.checkpoints)   # what an ideal generator gives
"""

from __future__ import annotations

import math
import numbers
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from . import generators as G
from .checks import check_allocation, check_float, check_int

#: The longest run whose integer sums cannot overflow a UInt64:
#: the largest M with M (M + 3) / 2 <= 2^64 - 1.
MAX_ITERATIONS = 6_074_000_998

# Steps per compiled loop launch: keeps the UInt32 step counter far from wrapping.
_MAX_CHUNK = 1 << 30
_HOST_BLOCK = 1 << 20  # values per numpy block in ideal_moments


@dataclass
class ScalarResult:
    """The outcome of :func:`run`: estimates of every trial at every checkpoint."""

    generator: str
    params: dict
    a: float
    Le: float
    iterations: int
    trials: int
    seed: int
    checkpoints: np.ndarray  # int64 (C,): the step counts M that were recorded
    sums: np.ndarray  # uint64 (C, trials): exact S_M = sum of run lengths k_1..k_M
    estimate: np.ndarray  # float64 (C, trials): Le * S_M / M (correctly rounded), the mean of L_1..L_M
    exact: float  # Le / (1 - a)
    seconds: np.ndarray  # float64 (C,): wall time from the start of the run to each checkpoint
    error_kind: str = field(init=False)  # "relative", or "absolute" where exact == 0 (Le == 0)

    def __post_init__(self):
        self.error_kind = "absolute" if self.exact == 0.0 else "relative"

    def error(self) -> np.ndarray:
        """``|estimate - exact| / |exact|`` (C, trials); where the exact solution
        is 0 (``Le = 0``) a relative error is undefined and the absolute error
        ``|estimate - exact|`` is returned instead (see ``error_kind``)."""
        diff = np.abs(self.estimate - self.exact)
        if self.exact == 0.0:
            return diff
        return diff / abs(self.exact)


# ------------------------------------------------------------ argument checks


def _check_int(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    """An integer argument of :func:`run` in ``[lo, hi]`` (the package's check)."""
    return check_int(value, f"scalar.run: `{name}`", lo, None if hi is None else hi + 1)


def _check_real(name: str, value: Any) -> float:
    """A finite real argument of :func:`run` (the package's check)."""
    return check_float(value, f"scalar.run: `{name}`")


def _check_contraction(a: Any) -> float:
    if isinstance(a, bool) or not isinstance(a, numbers.Real) or math.isnan(float(a)):
        raise ValueError(f"scalar.run: `a` must be a real number in [0, 1), got {a!r}")
    a = float(a)
    if a >= 1.0:
        raise ValueError(
            f"scalar.run: `a` = {a} is not a contraction (need 0 <= a < 1): "
            "for a >= 1 the iteration L = Le + a L diverges and has no finite solution"
        )
    if a < 0.0:
        raise ValueError(
            f"scalar.run: `a` = {a} is a probability in the model (a* = 1 with probability a): need 0 <= a < 1"
        )
    return a


def _check_generator(generator: Any) -> str:
    names = G.names()
    if not isinstance(generator, str) or generator not in names:
        raise G.GeneratorError(f"scalar.run: unknown `generator` {generator!r}; valid names: {', '.join(names)}")
    return generator


def default_checkpoints(iterations: int, per_decade: int = 10) -> np.ndarray:
    """Log-spaced step counts 1 .. ``iterations`` (about ``per_decade`` per
    factor of 10, no duplicates), always ending with ``iterations``."""
    iterations = _check_int("iterations", iterations, 1, MAX_ITERATIONS)
    count = max(2, int(math.ceil(per_decade * math.log10(iterations))) + 1)
    c = np.unique(np.round(np.logspace(0.0, math.log10(iterations), count)).astype(np.int64))
    c = c[(c >= 1) & (c <= iterations)]
    if c[-1] != iterations:
        c = np.append(c, iterations)
    return c


def _check_checkpoints(checkpoints: Any, iterations: int) -> np.ndarray:
    if checkpoints is None:
        return default_checkpoints(iterations)
    try:
        seq = list(checkpoints)
    except TypeError:
        raise ValueError(f"scalar.run: `checkpoints` must be a sequence of step counts, got {checkpoints!r}") from None
    if not seq:
        raise ValueError("scalar.run: `checkpoints` is empty")
    for c in seq:
        if isinstance(c, bool) or not isinstance(c, numbers.Integral):
            raise ValueError(f"scalar.run: `checkpoints` must hold integers, got {c!r}")
    c = np.array([int(x) for x in seq], dtype=np.int64)
    if c[0] < 1:
        raise ValueError(f"scalar.run: `checkpoints` must be >= 1, got {int(c[0])}")
    if np.any(np.diff(c) <= 0):
        raise ValueError(f"scalar.run: `checkpoints` must be strictly increasing, got {c.tolist()}")
    if c[-1] > iterations:
        raise ValueError(
            f"scalar.run: `checkpoints` go beyond `iterations` = {iterations} (last checkpoint {int(c[-1])})"
        )
    if c[-1] != iterations:
        c = np.append(c, iterations)  # the final estimate is always recorded
    return c


# ------------------------------------------------------------ the compiled step loop


@dr.syntax
def _steps_lanes(lanes, k: mi.UInt64, S: mi.UInt64, count: mi.UInt32, a: mi.Float64):
    """``count`` steps of every lane, drawing from the generators' lane object."""
    # ------------------------------------------------------------ loop state
    k = mi.UInt64(k)  # run length k_m of each trial: L_m = Le * k_m
    S = mi.UInt64(S)  # exact sum k_1 + ... + k_m of each trial
    i = dr.zeros(mi.UInt32, dr.width(k))  # steps taken in this launch

    while i < count:
        r = lanes.next_float64()  # the trial's next value, double precision
        # a*_m = 1 continues the run (L_m = Le + L_{m-1}), a*_m = 0 restarts it at Le
        k = dr.select(r < a, k + 1, mi.UInt64(1))
        S += k
        i += 1
    return k, S


def _mean(sums: np.ndarray, M: int, Le: float) -> np.ndarray:
    """The mean of ``L_1..L_M`` of each trial, ``Le * S / M``, correctly rounded
    to float64 (so it equals a double-precision reference sum wherever that
    sum is exact)."""
    power_of_two = Le == 0.0 or math.frexp(Le)[0] in (0.5, -0.5)
    if power_of_two and (sums.size == 0 or int(sums.max()) < 2**53):
        # exact operands, one correct rounding in the division, exact scaling by 2^e
        return Le * (sums.astype(np.float64) / float(M))
    le = Fraction(Le)
    return np.array([float(le * int(s) / M) for s in sums.tolist()], dtype=np.float64)


# ------------------------------------------------------------ the public entry point


def run(
    generator: str,
    a: float,
    iterations: int,
    *,
    trials: int = 1,
    seed: int = 1,
    Le: float = 1.0,
    checkpoints: Sequence[int] | None = None,
    progress: bool = False,
    params: dict | None = None,
) -> ScalarResult:
    """Solve ``L = Le + a L`` by stochastic iteration with the named generator.

    Parameters
    ----------
    generator: a name of :func:`si_mitsuba.generators.names`.
    a: the contraction, ``0 <= a < 1`` (``a >= 1`` diverges: refused).
    iterations: steps M of each trial, 1 .. :data:`MAX_ITERATIONS`.
    trials: independent trials; trial ``t`` uses the stream seeded ``seed + t``.
        The deterministic sequences (halton, hammersley, pi_powers) have one
        stream, so for them ``trials`` must be 1.
    seed: integer seed of trial 0 (ignored by the deterministic sequences).
    Le: the emission (any finite real; ``Le = 0`` gives the exact solution 0).
    checkpoints: strictly increasing step counts in 1 .. iterations at which the
        estimates are recorded (default :func:`default_checkpoints`); the
        final step ``iterations`` is always recorded.
    progress: print one line per checkpoint to stderr.
    params: extra keyword parameters of the generator (``{"m": 1000}`` for
        hammersley, ``{"path": ...}`` for truerandom, ...).
    """
    # ------------------------------------------------------------ check the arguments
    name = _check_generator(generator)
    a = _check_contraction(a)
    iterations = _check_int("iterations", iterations, 1, MAX_ITERATIONS)
    trials = _check_int("trials", trials, 1)
    seed = _check_int("seed", seed, 0)
    Le = _check_real("Le", Le)
    if not math.isfinite(abs(Le) / (1.0 - a)) or not math.isfinite(abs(Le) * ((iterations + 3) / 2)):
        raise ValueError(
            f"scalar.run: `Le` = {Le} is too large: the solution Le/(1-a) or an iterate "
            f"Le*k_m (k_m <= iterations + 1) would overflow float64"
        )
    cps = _check_checkpoints(checkpoints, iterations)
    params = dict(params or {})
    deterministic = G.is_deterministic(name)
    if deterministic and trials != 1:
        raise G.GeneratorError(
            f"scalar.run: `trials` = {trials}, but {name} is a deterministic "
            "sequence with a single stream (its seed is ignored): use trials=1"
        )

    # ------------------------------------------------------------ set up the streams
    limit = sequence_length(name)
    if limit is not None and iterations > limit:
        raise G.GeneratorError(
            f"scalar.run: `iterations` = {iterations} exceeds the length of the {name} sequence ({limit} values)"
        )
    # the lanes, and per trial k, S (device), the sums and estimates at every checkpoint (host)
    nbytes = G.lanes_nbytes(name, trials, params.get("block")) + trials * (16 + 16 * len(cps) + 16)
    check_allocation(
        nbytes,
        f"scalar.run of {name} with {trials} trials and {len(cps)} checkpoints",
        "trials (or the number of checkpoints)",
    )
    if seed + trials <= 2**64:
        seeds = np.arange(trials, dtype=np.uint64) + np.uint64(seed)
    else:  # past uint64: the seed check refuses it in its own words
        seeds = [seed + t for t in range(trials)]
    try:
        lanes = G.lanes(name, seeds, **params)
    except G.GeneratorError as e:
        if trials > 1 and "seed" in str(e):
            raise G.GeneratorError(
                f"scalar.run: `seed` = {seed} with `trials` = {trials} uses the "
                f"seeds {seed} .. {seed + trials - 1}: {e}"
            ) from e
        raise
    width = lanes.width

    a_opaque = dr.opaque(mi.Float64, a)
    k = dr.full(mi.UInt64, 1, width)  # k_0 = 1: L_0 = Le
    S = dr.zeros(mi.UInt64, width)
    dr.eval(k, S)

    sums = np.zeros((len(cps), trials), dtype=np.uint64)
    seconds = np.zeros(len(cps), dtype=np.float64)
    done = 0
    t0 = time.perf_counter()

    # ------------------------------------------------------------ step from checkpoint to checkpoint
    for j, target in enumerate(cps.tolist()):
        while done < target:
            capacity = lanes.capacity  # math.inf for in-register generators
            if capacity < 1:
                lanes.refill()  # host-buffered: load each lane's next block
                capacity = lanes.capacity
                if capacity < 1:
                    raise G.GeneratorError(
                        f"scalar.run: the {name} stream ended after {done} values (`iterations` = {iterations})"
                    )
            chunk = int(min(target - done, _MAX_CHUNK, capacity))
            k, S = _steps_lanes(lanes, k, S, dr.opaque(mi.UInt32, chunk), a_opaque)
            dr.eval(k, S, lanes)  # the generator state too: keep the lazy graph flat
            done += chunk
        sums[j] = S.numpy().astype(np.uint64)
        seconds[j] = time.perf_counter() - t0
        if progress:
            print(f"scalar {name} a={a}: {target}/{iterations} steps, {seconds[j]:.2f} s", file=sys.stderr, flush=True)

    estimate = np.stack([_mean(sums[j], int(M), Le) for j, M in enumerate(cps.tolist())])
    return ScalarResult(
        generator=name,
        params=params,
        a=a,
        Le=Le,
        iterations=iterations,
        trials=trials,
        seed=seed,
        checkpoints=cps,
        sums=sums,
        estimate=estimate,
        exact=Le / (1.0 - a),
        seconds=seconds,
    )


def sequence_length(generator: str) -> int | None:
    """How many values the one stream of a finite sequence offers, or ``None``
    where the stream does not end for the model's purposes: pi_powers has
    ``PI_POWERS_MAX`` (the price of exact integer arithmetic), halton the
    uint32 indices 1 .. 2^32 - 1; hammersley repeats after ``m`` values and
    the seeded generators cycle (periods far beyond ``MAX_ITERATIONS``,
    except rand's 2^32, which a run of 6e9 steps would pass once)."""
    name = _check_generator(generator)
    if name == "pi_powers":
        return int(G.PI_POWERS_MAX)
    if name == "halton":
        from .generators.radical_inverse import MAX_INDEX

        return int(MAX_INDEX)
    return None


# ------------------------------------------------------------ the ideal generator
# exact moments of the estimate for i.i.d. uniform r


def ideal_moments(a: float, checkpoints: Sequence[int], Le: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Exact mean and variance of the estimate ``Lbar_M`` at each ``M`` in
    ``checkpoints`` when ``r_m`` are i.i.d. uniform (an ideal generator).

    With ``k_0 = 1`` the run length has ``E k_m = (1 - a^(m+1)) / (1 - a)`` and
    ``E k_m^2 = a^m + A (1 - a^m) / (1 - a) - B m a^m`` (``A = (1+a)/(1-a)``,
    ``B = 2a/(1-a)``); for ``n > m`` no restart happens in ``(m, n]`` with
    probability ``a^(n-m)``, and a restart makes ``k_n`` independent of ``k_m``,
    so ``Cov(k_m, k_n) = a^(n-m) Var k_m``. Summing gives
    ``Var S_M = (1 + B) sum_m V_m - B sum_m a^(M-m) V_m``. The startup bias is
    ``E Lbar_M / exact - 1 = -a^2 (1 - a^M) / (M (1 - a))``. Cost O(max M).
    """
    a = _check_contraction(a)
    cps = np.asarray(_check_checkpoints(checkpoints, int(np.max(checkpoints))), dtype=np.int64)
    om = 1.0 - a  # exact in float64 for a >= 0.5 (Sterbenz)
    A = (1.0 + a) / om
    B = 2.0 * a / om
    log_a = math.log1p(-om) if a > 0.0 else -math.inf
    cumV = 0.0  # sum_{m<=M} V_m
    geoV = 0.0  # sum_{m<=M} a^(M-m) V_m
    done = 0
    mean = np.empty(len(cps))
    var = np.empty(len(cps))
    for j, M in enumerate(cps.tolist()):
        # V_m for m in (done, M], accumulated in blocks to bound memory
        for lo in range(done + 1, M + 1, _HOST_BLOCK):
            hi = min(M, lo + _HOST_BLOCK - 1)
            m = np.arange(lo, hi + 1, dtype=np.float64)
            # a^m and 1 - a^m through exp/expm1 of m log a: no cancellation near a = 1
            am = np.exp(m * log_a)
            mu = -np.expm1((m + 1.0) * log_a) / om
            s2 = am - A * np.expm1(m * log_a) / om - B * m * am
            V = np.maximum(s2 - mu * mu, 0.0)
            cumV += float(np.sum(V))
            geoV = geoV * a ** (hi - lo + 1) + float(np.sum(V * np.power(a, hi - m)))
        done = M
        S_mean = (M + a * a * math.expm1(M * log_a) / om) / om if a > 0.0 else float(M)
        mean[j] = Le * S_mean / M
        var[j] = Le * Le * max((1.0 + B) * cumV - B * geoV, 0.0) / (M * M)
    return mean, var


def ideal_error_quantiles(a: float, checkpoints: Sequence[int], q: Sequence[float] = (0.1, 0.5, 0.9)) -> np.ndarray:
    """Quantiles of the relative error ``|Lbar_M - exact| / exact`` of an ideal
    generator, in the normal approximation ``Lbar_M ~ N(mean, var)`` with the
    exact mean and variance of :func:`ideal_moments` (accurate once M is many
    times the mean run length 1/(1-a)). Shape (len(q), len(checkpoints))."""
    mean, var = ideal_moments(a, checkpoints, 1.0)
    exact = 1.0 / (1.0 - a)
    b = (mean - exact) / exact
    s = np.sqrt(var) / exact
    out = np.empty((len(q), len(b)))
    for j, (bj, sj) in enumerate(zip(b.tolist(), s.tolist())):
        for i, qi in enumerate(q):
            out[i, j] = _abs_normal_quantile(bj, sj, qi)
    return out


def _abs_normal_quantile(b: float, s: float, q: float) -> float:
    """x with P(|N(b, s^2)| <= x) = q, by bisection."""
    if s <= 0.0:
        return abs(b)

    def cdf(x):
        return 0.5 * (math.erf((x - b) / (s * math.sqrt(2))) - math.erf((-x - b) / (s * math.sqrt(2))))

    lo, hi = 0.0, abs(b) + 10.0 * s
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
