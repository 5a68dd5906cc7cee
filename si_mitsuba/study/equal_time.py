"""Equal-time comparisons of integrator settings on one scene: the settings
run INTERLEAVED in slices of wall time, so the load of a shared machine
hits them alike, and each is measured when its own step time passes each
checkpoint (the benchmark ``benchmarks/bench_pace.py`` and the study
``experiments/pace.py``).

Only the steps count: each is timed between ``dr.sync_thread()`` calls;
building the integrator, its JIT warm-up and the error evaluation do not.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from ..checks import check_float
from .timing import timed


def warm_integrator(props: dict, scene, prepare: Callable | None = None):
    """The integrator of ``props``, prepared for ``scene`` (then
    ``prepare(integrator)``, e.g. to swap its operator), stepped twice
    (the JIT compilation) and reset, so that its timed steps start from
    ``L_0`` with the transport sampler reseeded."""
    import drjit as dr
    import mitsuba as mi

    integ = mi.load_dict(props)
    integ.prepare(scene)
    if prepare is not None:
        prepare(integ)
    integ.step(scene, 2)
    integ.reset()
    dr.sync_thread()
    return integ


def run_interleaved(
    scene,
    integrators: Sequence,
    seconds: float,
    checkpoints: Sequence[float],
    measure: Callable,
    slice_seconds: float = 0.25,
) -> list[dict]:
    """Step each of ``integrators`` in turn, ``slice_seconds`` of step time
    each, until each has ``seconds``; ``measure(integrator)`` when its step
    time first passes each of ``checkpoints`` (seconds, increasing, at most
    ``seconds``). One dict per integrator: ``seconds`` (its step time),
    ``steps``, ``values`` (the measures), ``at_steps`` (the step count of
    each)."""

    seconds = check_float(seconds, "run_interleaved: seconds", 0.0, None, lo_open=True)
    slice_seconds = check_float(slice_seconds, "run_interleaved: slice_seconds", 0.0, None, lo_open=True)
    marks = [check_float(c, "run_interleaved: checkpoint", 0.0, seconds) for c in checkpoints]
    runs = [{"seconds": 0.0, "steps": 0, "values": [], "at_steps": []} for _ in integrators]
    while any(r["seconds"] < seconds for r in runs):
        for integ, r in zip(integrators, runs):
            stop = min(r["seconds"] + slice_seconds, seconds)
            while r["seconds"] < stop:
                r["seconds"] += timed(lambda integ=integ: integ.step(scene, 1))[1]
                r["steps"] += 1
                while len(r["values"]) < len(marks) and r["seconds"] >= marks[len(r["values"])]:
                    r["values"].append(measure(integ))
                    r["at_steps"].append(r["steps"])
    return runs
