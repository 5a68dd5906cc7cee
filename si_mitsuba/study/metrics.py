"""Error metrics of the studies (docs/design.md section 6).

* :func:`relative_l1` — images: ``sum |I - R| / sum |R|`` over pixels and
  channels, in float64; ``mask=`` (H x W, boolean) restricts it to a region.
* :func:`relative_rmse` — images: ``sqrt(sum (I - R)^2 / sum R^2)``, the same
  way (the root-mean-square error relative to the reference's).
* :func:`patch_relative_l1` — patch radiance: the same, area-weighted,
  ``sum_i A_i sum_c |L_ic - R_ic| / sum_i A_i sum_c |R_ic|``.
* :func:`stays_below` — a run's error curve: the first step from which the
  error is below a threshold to the run's end (strictly below: an error equal
  to the threshold is not below it), or its first touch.
* :func:`batch_means_stderr` and :class:`BatchMeans` — the standard error of
  a running mean estimated from the run itself (batch means), so a study can
  show the error its run estimates without a reference beside the true one.

A reference whose denominator is zero (a black image, no area) makes the
relative error meaningless: :class:`ZeroReferenceError` is raised, saying so,
unless ``absolute_if_zero=True``, which returns the absolute error
(``sum |I - R|``, area-weighted for patches) instead.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import StudyError

# E|X| = sqrt(2/pi) sigma for a centred normal X: turns standard errors into
# an expected L1 error.
_MEAN_ABS_NORMAL = math.sqrt(2.0 / math.pi)


class MetricError(StudyError):
    """Bad input to a metric (names the argument and why)."""


class ZeroReferenceError(MetricError):
    """The reference's sum is zero: a relative error is undefined."""


def _finite(name, a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if not np.isfinite(a).all():
        raise MetricError(f"{name} has {int(np.count_nonzero(~np.isfinite(a)))} non-finite values (NaN or Inf)")
    return a


def _pair(image, reference, mask) -> tuple[np.ndarray, np.ndarray]:
    """The image's and the reference's values (float64) at the pixels of
    ``mask`` (an H x W boolean array; None: every pixel), checked."""
    i = _finite("image", image)
    r = _finite("reference", reference)
    if i.shape != r.shape:
        raise MetricError(f"image shape {i.shape} differs from reference shape {r.shape}")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != i.shape[:2]:
            raise MetricError(
                f"mask must be a boolean array of the image's shape {i.shape[:2]}, got {mask.dtype} {mask.shape}"
            )
        i, r = i[mask], r[mask]
    if i.size == 0:
        raise MetricError("image is empty" if mask is None else "mask selects no pixel")
    return i, r


def relative_l1(image, reference, absolute_if_zero: bool = False, mask=None) -> float:
    """``sum |image - reference| / sum |reference|`` over all pixels and
    channels (float64), or over the pixels of ``mask`` (H x W, boolean).
    Shapes must match."""
    i, r = _pair(image, reference, mask)
    num = float(np.abs(i - r).sum())
    den = float(np.abs(r).sum())
    if den == 0.0:
        if absolute_if_zero:
            return num
        raise ZeroReferenceError(
            "relative_l1: the reference image is zero "
            "everywhere (sum |R| = 0); pass "
            "absolute_if_zero=True for the absolute error"
        )
    return num / den


def relative_rmse(image, reference, mask=None) -> float:
    """``sqrt(sum (image - reference)^2 / sum reference^2)`` over all pixels
    and channels (float64), or over the pixels of ``mask`` (H x W,
    boolean): the root-mean-square error relative to the reference's own
    root mean square. A zero reference is a :class:`ZeroReferenceError`."""
    i, r = _pair(image, reference, mask)
    den = float(np.square(r).sum())
    if den == 0.0:
        raise ZeroReferenceError("relative_rmse: the reference is zero everywhere it is measured (sum R^2 = 0)")
    return float(np.sqrt(np.square(i - r).sum() / den))


def _areas(areas, count: int) -> np.ndarray:
    a = _finite("areas", areas)
    if a.ndim != 1 or a.shape[0] != count:
        raise MetricError(f"areas must have shape ({count},), got {a.shape}")
    if (a < 0).any():
        raise MetricError("areas must be non-negative")
    return a


def _patch_values(name, values) -> np.ndarray:
    v = _finite(name, values)
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2 or v.shape[0] == 0:
        raise MetricError(f"{name} must have shape (P,) or (P, C), got {v.shape}")
    return v


def patch_relative_l1(radiance, reference, areas, absolute_if_zero: bool = False) -> float:
    """Area-weighted relative L1 error of patch radiance:
    ``sum_i A_i sum_c |L_ic - R_ic| / sum_i A_i sum_c |R_ic|`` for
    ``radiance`` and ``reference`` of shape (P, 3) (or (P,)) and ``areas``
    (P,)."""
    l = _patch_values("radiance", radiance)
    r = _patch_values("reference", reference)
    if l.shape != r.shape:
        raise MetricError(f"radiance shape {l.shape} differs from reference shape {r.shape}")
    a = _areas(areas, l.shape[0])
    num = float(a @ np.abs(l - r).sum(axis=1))
    den = float(a @ np.abs(r).sum(axis=1))
    if den == 0.0:
        if absolute_if_zero:
            return num
        raise ZeroReferenceError(
            "patch_relative_l1: the area-weighted "
            "reference is zero (sum A |R| = 0); pass "
            "absolute_if_zero=True for the absolute error"
        )
    return num / den


def area_weighted_luminance(radiance, areas) -> float:
    """``sum_i A_i lum(L_i) / sum_i A_i`` (Rec. 709 luminance of (P, 3) RGB,
    or the value itself for (P,)): one number per iterate for
    :func:`batch_means_stderr`."""
    l = _patch_values("radiance", radiance)
    a = _areas(areas, l.shape[0])
    total = float(a.sum())
    if total == 0.0:
        raise ZeroReferenceError("area_weighted_luminance: total area is zero")
    if l.shape[1] == 3:
        lum = l @ np.array([0.212671, 0.715160, 0.072169])
    elif l.shape[1] == 1:
        lum = l[:, 0]
    else:
        raise MetricError(f"radiance must have 1 or 3 channels, got {l.shape[1]}")
    return float(a @ lum) / total


# ------------------------------------------------------------ error curves


def stays_below(errors, threshold: float, stay: bool = True) -> int | None:
    """The index of the first of ``errors`` (a run's error after each step,
    in order) from which every error to the end is below ``threshold``
    (strictly: ``error < threshold``), or, without ``stay``, the index of the
    first error below it (a noisy curve may leave it again); None when there
    is none. A NaN error is not below any threshold."""
    e = _finite_or_nan("errors", errors)
    below = e < float(threshold)
    if stay:
        above = np.flatnonzero(~below)
        start = 0 if above.size == 0 else int(above[-1]) + 1
        return start if start < below.size else None
    hit = np.flatnonzero(below)
    return int(hit[0]) if hit.size else None


def _finite_or_nan(name, a) -> np.ndarray:
    """``a`` as a 1-D float64 array (NaN allowed: a step without an error), checked."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 1:
        raise MetricError(f"{name} must be one error per step (1-D), got shape {a.shape}")
    if np.isinf(a).any():
        raise MetricError(f"{name} has {int(np.count_nonzero(np.isinf(a)))} infinite values")
    return a


# ------------------------------------------------------------ batch means


def _check_batches(batches) -> int:
    if isinstance(batches, bool) or not isinstance(batches, (int, np.integer)) or batches < 2:
        raise MetricError(f"batches must be an integer >= 2, got {batches!r}")
    return int(batches)


def batch_means_stderr(samples, batches: int = 32) -> np.ndarray:
    """Standard error of the mean of ``samples`` (shape (M,) or (M, ...),
    iterates along the first axis), estimated by ``batches`` batch means:
    the last ``batches * (M // batches)`` samples are cut into equal
    consecutive batches and ``std(batch means, ddof=1) / sqrt(batches)`` is
    returned (per trailing element). The ``M mod batches`` earliest samples
    are left out (the start-up is the least representative part).

    Valid when a batch is much longer than the sequence's correlation
    length; the estimate itself has a relative spread of about
    ``1 / sqrt(2 (batches - 1))`` (13 % for 32 batches)."""
    b = _check_batches(batches)
    x = _finite("samples", samples)
    if x.ndim == 0 or x.shape[0] < 2 * b:
        raise MetricError(
            f"samples needs at least 2 * batches = {2 * b} iterates along its first axis, got shape {x.shape}"
        )
    m = x.shape[0] // b
    used = x[x.shape[0] - b * m :]
    means = used.reshape((b, m) + x.shape[1:]).mean(axis=1)
    return means.std(axis=0, ddof=1) / math.sqrt(b)


def expected_relative_l1(mean, stderr, areas=None) -> float:
    """The relative L1 error a run predicts for its own mean from per-element
    standard errors: ``sqrt(2/pi) sum A |se| / sum A |mean|`` (the expected
    |error| of a normal estimate; ``areas`` weight patches, None for
    images)."""
    mu = _finite("mean", mean)
    se = _finite("stderr", stderr)
    if mu.shape != se.shape:
        raise MetricError(f"stderr shape {se.shape} differs from mean shape {mu.shape}")
    if areas is None:
        num, den = float(np.abs(se).sum()), float(np.abs(mu).sum())
    else:
        mu2, se2 = _patch_values("mean", mu), _patch_values("stderr", se)
        a = _areas(areas, mu2.shape[0])
        num, den = float(a @ np.abs(se2).sum(axis=1)), float(a @ np.abs(mu2).sum(axis=1))
    if den == 0.0:
        raise ZeroReferenceError("expected_relative_l1: the mean is zero")
    return _MEAN_ABS_NORMAL * num / den


class BatchMeans:
    """Streaming batch means of a sequence of arrays (per-patch iterates),
    in float64, with memory bounded by ``2 * batches`` array sums.

    ``add(x)`` appends one iterate. Batches start with one iterate each; when
    ``2 * batches`` batches are full, neighbours are merged (the batch length
    doubles), so at any time there are between ``batches`` and
    ``2 * batches`` complete batches of equal length. :meth:`stderr`
    estimates the standard error of the mean of the iterates in complete
    batches (the iterates of a partly filled last batch are left out).

    Usage::

        bm = BatchMeans(batches=32)
        for m in range(steps):
            integrator.step(scene)
            bm.add(integrator_iterate)        # (P, 3)
        se = bm.stderr()                      # (P, 3)
    """

    def __init__(self, batches: int = 32):
        self.batches = _check_batches(batches)
        self.length = 1  # iterates per complete batch
        self.count = 0  # iterates added
        self._sums = []  # sums of complete batches (float64)
        self._partial = None  # sum of the batch being filled
        self._partial_count = 0
        self._shape = None

    def add(self, x) -> None:
        x = _finite("x", x)
        if self._shape is None:
            self._shape = x.shape
        elif x.shape != self._shape:
            raise MetricError(f"x has shape {x.shape}, earlier iterates {self._shape}")
        self._partial = x.copy() if self._partial is None else self._partial + x
        self._partial_count += 1
        self.count += 1
        if self._partial_count == self.length:
            self._sums.append(self._partial)
            self._partial, self._partial_count = None, 0
            if len(self._sums) == 2 * self.batches:
                self._sums = [self._sums[k] + self._sums[k + 1] for k in range(0, len(self._sums), 2)]
                self.length *= 2

    @property
    def complete(self) -> int:
        """Number of complete batches."""
        return len(self._sums)

    def mean(self) -> np.ndarray:
        """Mean of the iterates in complete batches."""
        if not self._sums:
            raise MetricError("BatchMeans.mean: no complete batch yet")
        return np.sum(self._sums, axis=0) / (len(self._sums) * self.length)

    def stderr(self) -> np.ndarray:
        """Batch-means standard error of :meth:`mean` (needs ``batches``
        complete batches: at least ``batches`` iterates)."""
        if len(self._sums) < self.batches:
            raise MetricError(
                f"BatchMeans.stderr: {len(self._sums)} complete batches, needs {self.batches} (add more iterates)"
            )
        means = np.asarray(self._sums) / self.length
        return means.std(axis=0, ddof=1) / math.sqrt(len(self._sums))

    def state(self) -> dict:
        """The accumulator as plain arrays (to save with a study's state)."""
        return {
            "batches": self.batches,
            "length": self.length,
            "count": self.count,
            "sums": np.asarray(self._sums) if self._sums else np.zeros((0,) + (self._shape or ())),
            "partial": self._partial if self._partial is not None else np.zeros(self._shape or ()),
            "partial_count": self._partial_count,
        }

    @classmethod
    def from_state(cls, state: dict) -> BatchMeans:
        """Inverse of :meth:`state`."""
        bm = cls(int(state["batches"]))
        bm.length, bm.count = int(state["length"]), int(state["count"])
        sums = np.asarray(state["sums"], dtype=np.float64)
        bm._sums = [s.copy() for s in sums]
        bm._partial_count = int(state["partial_count"])
        partial = np.asarray(state["partial"], dtype=np.float64)
        bm._partial = partial.copy() if bm._partial_count else None
        if bm._sums:
            bm._shape = bm._sums[0].shape
        elif bm._partial is not None:
            bm._shape = bm._partial.shape
        if bm.count != len(bm._sums) * bm.length + bm._partial_count:
            raise MetricError("BatchMeans.from_state: inconsistent state (count)")
        return bm
