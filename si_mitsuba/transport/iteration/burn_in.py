"""``burn_in = "auto"``: the run decides, from its own iterates, whether to
restart the mean once the start-up transient is over (docs/design.md
section 5.8).

What it watches: one scalar per step, ``s_m``, the weighted mean (patch
areas) of the iterate ``L_m`` over its entries and colour channels; one
reduction per step, read back on the host only at the checks.

The model: the deviation of ``s_m`` from its stationary value ``s*`` is an
AR(1) process, ``s_m = c + phi s_{m-1} + eta_m``. The start-up transient is
its deterministic part, ``E[s_m - s*] = phi^(m-1) (s_1 - s*)``, so a least
squares fit of ``(c, phi)`` on the whole series, transient included, gives
``s* = c / (1 - phi)``, the memory ``tau = 1 / (1 - phi)`` (in a closed
scene about ``1 / (1 - rho)``), the stationary variance ``sigma_s^2 =
sigma_eta^2 / (1 - phi^2)`` and the long-run variance of a mean of ``N``
steps, ``sigma_eta^2 / ((1 - phi)^2 N)``.

The rule, at the checks ``n = 64, 128, 256, ...`` (doubling), until it has
decided:

0. keep everything when the series is constant to rounding (its range
   within :data:`ROUNDING` of its magnitude): decided for good;
1. wait while the fit is not stationary (``phi`` outside ``(-1, 1)``, e.g. a
   ramp from a start far below the answer) or the transient has not had
   time to die within the first half (``n / 2 < 4 tau``);
2. keep everything (no restart, decided for good) when the first iterate is
   within the stationary spread of the answer, ``|s_1 - s*| <= 4 sqrt(sigma_s^2
   + var(s*))``: a run started at its answer never restarts;
3. otherwise compare the predicted mean squared error of the mean of all
   ``n`` iterates (its start-up bias ``(s_1 - s*) (1 - phi^n) / ((1 - phi) n)``
   squared, plus its variance) with that of the mean of the second half
   alone (bias ``(s_1 - s*) phi^h (1 - phi^(n-h)) / ((1 - phi) (n - h))``,
   ``h = n / 2``, and twice the variance): restart the mean at ``h`` when the
   second half's is lower, else keep everything; decided for good either way.

The restart is retroactive: the iteration keeps a float64 copy of the sum
at every power-of-two step from 32 on, so a restart at ``h`` subtracts the
copy taken at ``h`` and keeps the iterates ``h+1 .. n``. It restarts at
most once, and after the decision it computes nothing more.
"""

from __future__ import annotations

import math

import numpy as np

FIRST_CHECK = 64
"""The first check (steps); then every doubling."""

FIRST_SNAPSHOT = FIRST_CHECK // 2
"""The first copy of the sum (the restart point of the first check)."""

DECAYS = 4.0
"""The first half must span this many memories ``tau`` (the transient has
fallen to ``exp(-4)``, under 2 %) before the rule decides."""

SIGNIFICANCE = 4.0
"""``|s_1 - s*|`` must exceed this many of its standard deviations under
stationarity for a restart to be considered."""

ROUNDING = 2.0**-16
"""A series whose range is within this share of its magnitude is constant
to the rounding of float32 iterates (a step that maps the iterate to
itself, e.g. the control variate in a closed furnace of uniform radiance
started at its answer): stationary from the first step, never restarted.
The rule's fit on such a series fits rounding, and decided by the order of
a sum's terms."""

WAIT, KEEP, RESTART = "wait", "keep", "restart"


# ------------------------------------------------------------ schedule
def is_snapshot_step(m: int) -> bool:
    """Whether the sum is copied after step ``m`` (32, 64, 128, ...)."""
    return m >= FIRST_SNAPSHOT and (m & (m - 1)) == 0


def is_check_step(m: int) -> bool:
    """Whether the rule decides after step ``m`` (64, 128, 256, ...)."""
    return m >= FIRST_CHECK and (m & (m - 1)) == 0


# ------------------------------------------------------------ the decision
def fit_ar1(s: np.ndarray) -> dict | None:
    """Least squares ``s_m = c + phi s_{m-1} + eta``: ``{"phi", "target"
    (s*), "sigma_eta2"}``, or None when the series is constant."""
    s = np.asarray(s, np.float64)
    x, y = s[:-1], s[1:]
    vx = float(np.var(x))
    if len(s) < 3 or not vx > 0:
        return None
    phi = float(np.mean((x - x.mean()) * (y - y.mean())) / vx)
    c = float(y.mean() - phi * x.mean())
    resid = y - c - phi * x
    target = c / (1.0 - phi) if phi != 1.0 else math.inf
    return {"phi": phi, "target": target, "sigma_eta2": float(np.mean(resid**2))}


def decide(s) -> tuple[str, dict]:
    """The rule on the series ``s_1 .. s_n`` (see the module docstring):
    ``(WAIT | KEEP | RESTART, info)``; a restart is at ``h = n // 2``."""
    s = np.asarray(s, np.float64)
    n, h = len(s), len(s) // 2
    if n < 3 or not np.all(np.isfinite(s)):
        return WAIT, {"n": n}
    if np.ptp(s) <= ROUNDING * float(np.abs(s).max()):  # constant, or constant to rounding: stationary
        return KEEP, {"n": n, "reason": "constant"}
    fit = fit_ar1(s)
    if fit is None:  # constant: stationary from the first step
        return KEEP, {"n": n, "reason": "constant"}
    phi = fit["phi"]
    if not -1.0 < phi < 1.0:
        return WAIT, {"n": n, **fit}
    tau = 1.0 / (1.0 - max(phi, 0.0))
    if h < DECAYS * tau:
        return WAIT, {"n": n, "tau": tau, **fit}
    long_run = fit["sigma_eta2"] / (1.0 - phi) ** 2  # n x the variance of a mean of n steps
    spread = fit["sigma_eta2"] / (1.0 - phi * phi) + long_run / n
    delta = float(s[0] - fit["target"])
    info = {"n": n, "tau": tau, "delta": delta, "spread": math.sqrt(spread), **fit}
    if abs(delta) <= SIGNIFICANCE * math.sqrt(spread):
        return KEEP, info
    bias_all = delta * (1.0 - phi**n) / ((1.0 - phi) * n)
    bias_half = delta * phi**h * (1.0 - phi ** (n - h)) / ((1.0 - phi) * (n - h))
    mse_all = bias_all**2 + long_run / n
    mse_half = bias_half**2 + long_run / (n - h)
    info.update(mse_all=mse_all, mse_half=mse_half)
    return (RESTART if mse_half < mse_all else KEEP), info
