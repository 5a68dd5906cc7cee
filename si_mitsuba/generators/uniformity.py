"""How k-uniform a generator's 1D stream is: do consecutive k-tuples fill
``[0,1]^k`` evenly?

The paper's point (section II): stochastic iteration feeds consecutive
values to consecutive steps, so the k-th order term of the iteration needs
the stream's consecutive k-tuples to be uniform in ``[0,1]^k``. Halton and
Hammersley are only 1-uniform: their consecutive values are far apart
(Halton) or increasing (Hammersley), so pairs ``(x_i, x_{i+1})`` leave the
diagonal of the square empty.

Diagnostics, each on the 1D stream ``x_1, x_2, ...``:

* :func:`chi_square_tuples`: non-overlapping k-tuples
  ``(x_{kt+1}, .., x_{kt+k})`` counted on a grid of ``b**k`` cells; under
  uniformity the statistic is chi-square with ``b**k - 1`` degrees of
  freedom (expectation ``b**k - 1``). Reported: the ratio to that
  expectation and the p-value (upper tail; tiny means "not uniform").
* :func:`diagonal_fraction`: the fraction of overlapping pairs with
  ``|x_{i+1} - x_i| < delta``; for uniform pairs it is ``2 delta - delta**2``.
* :func:`distinct_fraction`: the share of ``2**16`` equal bins that are hit
  at all by ``n`` values, against ``1 - exp(-n / 2**16)`` expected: this
  shows ``rand``'s coarse lattice (only 32768 values, ``k/32767``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import GeneratorError, check_int


# ------------------------------------------------------------ chi-square tail
def chi2_sf(x: float, dof: int) -> float:
    """``P(X >= x)`` for ``X ~ chi-square(dof)``: the regularized upper
    incomplete gamma function ``Q(dof/2, x/2)`` (series below ``a + 1``,
    Lentz's continued fraction above), accurate to ~1e-14."""
    dof = check_int(dof, "dof", 1)
    if x <= 0:
        return 1.0
    a, z = dof / 2.0, x / 2.0
    log_pre = a * math.log(z) - z - math.lgamma(a)
    if z < a + 1.0:
        term = total = 1.0 / a
        k = a
        for _ in range(100000):
            k += 1.0
            term *= z / k
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return max(0.0, 1.0 - total * math.exp(log_pre))
    tiny = 1e-300
    b = z + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 100000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        step = d * c
        h *= step
        if abs(step - 1.0) < 1e-16:
            break
    return math.exp(log_pre) * h


# ------------------------------------------------------------ diagnostics
@dataclass
class ChiSquare:
    k: int  # tuple dimension
    bins: int  # cells per axis (b); b**k cells
    tuples: int  # number of k-tuples counted
    statistic: float
    dof: int
    ratio: float  # statistic / dof (about 1 for a uniform stream)
    p_value: float  # upper tail


def bins_for(tuples: int, k: int, per_cell: float = 20.0, max_bins: int = 64) -> int:
    """Cells per axis so that each of the ``b**k`` cells expects about
    ``per_cell`` tuples (at least 2, at most ``max_bins``)."""
    return int(max(2, min(max_bins, math.floor((tuples / per_cell) ** (1.0 / k)))))


def chi_square_tuples(values: np.ndarray, k: int, bins: int | None = None) -> ChiSquare:
    """Chi-square of the non-overlapping k-tuples of ``values`` on ``bins**k`` cells."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    k = check_int(k, "k", 1)
    tuples = len(x) // k
    if tuples < 2:
        raise GeneratorError(f"values: {len(x)} values give fewer than 2 tuples of k = {k}")
    b = bins_for(tuples, k) if bins is None else check_int(bins, "bins", 2)
    cells = b**k
    t = x[: tuples * k].reshape(tuples, k)
    coords = np.minimum((t * b).astype(np.int64), b - 1)  # a value of exactly 1 goes to the last cell
    flat = np.zeros(tuples, dtype=np.int64)
    for d in range(k):
        flat = flat * b + coords[:, d]
    counts = np.bincount(flat, minlength=cells).astype(np.float64)
    expected = tuples / cells
    stat = float(np.sum((counts - expected) ** 2) / expected)
    dof = cells - 1
    return ChiSquare(k, b, tuples, stat, dof, stat / dof, chi2_sf(stat, dof))


def diagonal_fraction(values: np.ndarray, delta: float = 0.01) -> tuple[float, float]:
    """``(measured, expected)`` fraction of overlapping pairs ``(x_i, x_{i+1})``
    closer than ``delta`` to the diagonal (``|x_{i+1} - x_i| < delta``)."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(x) < 2:
        raise GeneratorError("values: need at least 2 values for pairs")
    if not 0.0 < delta < 1.0:
        raise GeneratorError(f"delta must lie in (0, 1), got {delta}")
    near = np.abs(np.diff(x)) < delta
    return float(near.mean()), 2.0 * delta - delta * delta


def distinct_fraction(values: np.ndarray, bins: int = 1 << 16) -> tuple[float, float]:
    """``(measured, expected)`` share of ``bins`` equal bins hit by the values."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    bins = check_int(bins, "bins", 2)
    hit = np.unique(np.minimum((x * bins).astype(np.int64), bins - 1)).size / bins
    return float(hit), float(-np.expm1(-len(x) / bins))


def stream_values(name: str, n: int, seed: int = 1, **params) -> np.ndarray:
    """The first ``n`` values of generator ``name`` (``pi_powers``: at most its MAX)."""
    from . import create
    from .powers_of_pi import MAX_LENGTH

    if name == "pi_powers":
        n = min(n, MAX_LENGTH)
    return create(name, seed, **params).uniform(n)


def diagnose(name: str, n: int, ks=(1, 2, 3, 4), seed: int = 1, **params) -> dict:
    """Every diagnostic for the first ``n`` values of ``name``, as a dict."""
    x = stream_values(name, n, seed, **params)
    chi = [chi_square_tuples(x, k) for k in ks]
    diag, diag_expected = diagonal_fraction(x)
    hit, hit_expected = distinct_fraction(x)
    return {
        "name": name,
        "n": len(x),
        "chi_square": [c.__dict__ for c in chi],
        "diagonal": {"delta": 0.01, "measured": diag, "expected": diag_expected},
        "bins_hit": {"bins": 1 << 16, "measured": hit, "expected": hit_expected},
    }
