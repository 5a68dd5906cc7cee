"""The pieces every curve study shares: its frozen scale, its checkpoints,
its seeds, its samplers and integrators, its colours, its series and its
bias-or-variance rule.

Every study and benchmark builds its ``stochastic_iteration`` integrator
with :func:`integrator_dict` (or :func:`load_integrator`) from
:class:`~si_mitsuba.transport.settings.IntegratorSettings`, so a setting is
validated before the scene is loaded and named once.

A study's scale is a frozen dataclass deriving from :class:`Scale`; the
quick and the paper's scale are two instances of it, and the whole scale is
part of every piece's signature (:func:`runner.signature`), so results of
one scale are never taken for another's. :meth:`Scale.of` turns a mapping
(a test's tiny scale) into the study's class, naming a missing or unknown
entry.

Checkpoints are log-spaced and anchored at the decades: the step counts
``round(10^(k / per_decade))`` up to ``steps``, with 1 and ``steps``. Runs of
different lengths (a generator whose stream is shorter) therefore share
their checkpoints, and medians over seeds and generators are taken at the
same step counts. (:func:`si_mitsuba.scalar.default_checkpoints` spreads a
fixed count over each run instead: the scalar model's own grid.)

The verdict rule: the final error of a run is a *bias* when it exceeds
:data:`BIAS_FACTOR` times what the run's own batch-means estimate and the
reference's error explain together, ``sqrt(self^2 + reference^2)``; else
it is *variance*.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import StudyError

BIAS_FACTOR = 3.0
"""A final error more than this many times what the run's own batch means
and the reference's error explain is called a bias."""

BATCHES = 16
"""Batch count of the curves' batch-means self-estimate."""

COLORS = {
    "rand": "tab:red",
    "drand48": "tab:orange",
    "halton": "tab:purple",
    "hammersley": "tab:brown",
    "pi_powers": "tab:pink",
    "mt19937": "tab:green",
    "mother": "tab:olive",
    "pcg32": "tab:blue",
    "truerandom": "tab:cyan",
}
"""One colour per generator, the same in every study's figures."""


# ------------------------------------------------------------ scales


class Scale:
    """Base of the studies' frozen scale dataclasses
    (``@dataclass(frozen=True) class CornellScale(Scale): ...``)."""

    @classmethod
    def of(cls, value: Scale | Mapping[str, Any]):
        """``value`` as this class: an instance as it is, a mapping by its
        entries (a missing or unknown entry raises :class:`StudyError`
        naming it)."""
        if isinstance(value, cls):
            return value
        if not isinstance(value, Mapping):
            raise StudyError(
                f"{cls.__name__}: a scale must be a {cls.__name__} or a mapping, got {type(value).__name__}"
            )
        fields = {f.name: f for f in dataclasses.fields(cls)}
        required = [
            n
            for n, f in fields.items()
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        ]
        missing = [n for n in required if n not in value]
        unknown = sorted(set(value) - set(fields))
        if missing:
            raise StudyError(f"{cls.__name__}: missing {', '.join(missing)}")
        if unknown:
            raise StudyError(f"{cls.__name__}: unknown entries {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})

    def replace(self, **changes):
        """A copy with ``changes``."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """The fields as a dict (JSON-able for JSON-able fields)."""
        return dataclasses.asdict(self)


# ------------------------------------------------------------ checkpoints and seeds


def checkpoints(steps: int, per_decade: int | None = 4, extra: Iterable[int] = ()) -> list[int]:
    """Sorted step counts in ``1 .. steps``: 1, ``steps``, every
    ``round(10^(k / per_decade))`` up to ``steps`` (none when ``per_decade``
    is None) and the counts of ``extra`` that fall in range."""
    steps = int(steps)
    if steps < 1:
        raise StudyError(f"checkpoints: steps must be >= 1, got {steps}")
    at = {1, steps, *(int(a) for a in extra)}
    if per_decade is not None:
        k = 0
        while 10 ** (k / per_decade) <= steps:
            at.add(int(round(10 ** (k / per_decade))))
            k += 1
    return sorted(a for a in at if 1 <= a <= steps)


def seeded(generator: str) -> bool:
    """Whether ``generator`` takes a seed (asks the generators registry:
    the deterministic sequences have one stream)."""
    from .. import generators as G

    return not G.is_deterministic(generator)


def seeds(generator: str, count: int) -> list[int]:
    """The seeds a study runs ``generator`` with: 1 .. ``count`` for a
    seeded generator, the one stream (0) for a deterministic sequence."""
    return list(range(1, 1 + int(count))) if seeded(generator) else [0]


def sampler(generator: str, seed: int, **params) -> dict:
    """A Mitsuba sampler dict of ``generator``: with ``seed`` when it is
    seeded, and ``params`` (e.g. hammersley's ``m``)."""
    d = {"type": generator}
    if seeded(generator):
        d["seed"] = int(seed)
    d.update(params)
    return d


def integrator_dict(settings=None, *, sampler: dict | None = None, **changes) -> dict:
    """The Mitsuba dict of the ``stochastic_iteration`` integrator of
    ``settings`` (an :class:`~si_mitsuba.transport.settings.IntegratorSettings`,
    the defaults when ``None``) with ``changes`` (validated:
    :meth:`~si_mitsuba.transport.settings.IntegratorSettings.replace`) and
    the transport ``sampler`` (a dict, e.g. of :func:`sampler`). Only the
    values other than the defaults are written, so the plugin parses back
    the same settings."""
    from ..transport.settings import PLUGIN, IntegratorSettings

    defaults = IntegratorSettings().as_dict()
    settings = (IntegratorSettings() if settings is None else settings).replace(**changes)
    props = {"type": PLUGIN, **{k: v for k, v in settings.as_dict().items() if v != defaults[k]}}
    if sampler is not None:
        props["sampler"] = dict(sampler)
    return props


def load_integrator(settings=None, *, sampler: dict | None = None, **changes):
    """The integrator of :func:`integrator_dict`, loaded."""
    import mitsuba as mi

    return mi.load_dict(integrator_dict(settings, sampler=sampler, **changes))


# ------------------------------------------------------------ series and verdicts


def series(runs: Sequence[dict], field: str) -> tuple[np.ndarray, np.ndarray]:
    """``(at, matrix runs x checkpoints)`` of the records' ``field`` across
    ``runs`` (pieces of :func:`runner.iteration_curve`); None -> nan."""
    at = runs[0]["at"]
    m = np.array([[np.nan if r[field] is None else r[field] for r in run["records"]] for run in runs], float)
    return np.asarray(at), m


def final_values(runs: Sequence[dict], field: str) -> np.ndarray:
    """Each run's last record's ``field`` (None -> nan)."""
    return np.array([np.nan if r["records"][-1][field] is None else r["records"][-1][field] for r in runs], float)


def bias_or_variance(error: float, self_error: float, reference_error: float) -> tuple[float, str]:
    """``(error / explained, verdict)`` of the verdict rule (module
    docstring): ``explained = sqrt(self_error^2 + reference_error^2)``."""
    explained = math.sqrt(float(self_error) ** 2 + float(reference_error) ** 2)
    ratio = float(error) / explained if explained > 0 else float("inf")
    return ratio, ("bias" if ratio > BIAS_FACTOR else "variance")


def seed_mean_error(runs: Sequence[dict], solution: np.ndarray, areas: np.ndarray) -> float:
    """The patch error of the mean radiance over the runs (seeds): a
    variance shrinks like 1/sqrt(seeds), a bias does not. nan for one run."""
    from .metrics import patch_relative_l1

    if len(runs) < 2:
        return float("nan")
    mean_L = np.mean([np.asarray(r["radiance"], float) for r in runs], axis=0)
    return patch_relative_l1(mean_L, solution, areas)
