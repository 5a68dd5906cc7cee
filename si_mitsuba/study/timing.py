"""Synchronised timing for the studies and benchmarks: the LLVM backend's
kernels run asynchronously, so every clock read comes after
``dr.sync_thread()``; and interleaved comparisons, the callables timed in
turn, round after round, so that the load of a shared machine hits them
alike. Every clock is ``time.perf_counter`` unless ``clock`` names another
(``time.thread_time``: the CPU time of the calling thread, which on a
loaded machine counts the work and not the wait for a core; with Dr.Jit's
thread pool emptied, ``dr.set_thread_count(0)``, the kernels run on the
calling thread and count too)."""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Mapping
from typing import Any


def timed(fn: Callable[[], Any], clock: Callable[[], float] = time.perf_counter) -> tuple[Any, float]:
    """``(value, seconds)`` of ``fn()``: the thread synchronised before the
    first clock read, and the value evaluated (``dr.eval``, when not
    ``None``) and the thread synchronised before the second."""
    import drjit as dr

    dr.sync_thread()
    t0 = clock()
    value = _evaluated(fn())
    dr.sync_thread()
    return value, clock() - t0


def seconds(fn: Callable[[], Any], reps: int = 1, clock: Callable[[], float] = time.perf_counter) -> float:
    """Seconds per call of ``reps`` calls of ``fn`` in a row, timed as one (:func:`timed`)."""

    def calls():
        for _ in range(reps):
            _evaluated(fn())

    return timed(calls, clock)[1] / reps


def best(fn: Callable[[], Any], repeat: int, reps: int = 1, warm: bool = False) -> float:
    """The least of ``repeat`` rounds of :func:`seconds` (``reps`` calls), per
    call, after one warm-up call with ``warm`` (the JIT compilation, caches)."""
    if warm:
        timed(fn)
    return min(seconds(fn, reps) for _ in range(repeat))


def interleaved(
    fns: Mapping[Hashable, Callable[[], Any]],
    rounds: int,
    reps: int = 1,
    reduce: Callable | None = None,
    warm: bool = True,
    clock: Callable[[], float] = time.perf_counter,
) -> dict:
    """Time each of ``fns`` in turn, ``rounds`` rounds of :func:`seconds`
    (``reps`` calls) each, after one warm-up call each (``warm``: the JIT
    compilation). ``{key: [seconds per call, one per round]}``, or
    ``{key: reduce(those)}`` (e.g. ``np.median``)."""
    if warm:
        for fn in fns.values():
            timed(fn, clock)
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            times[k].append(seconds(fn, reps, clock))
    return times if reduce is None else {k: float(reduce(v)) for k, v in times.items()}


def _evaluated(value):
    """``value``, evaluated (``dr.eval``) when it is not ``None``."""
    if value is not None:
        import drjit as dr

        dr.eval(value)
    return value


def step_for(integrator, scene, seconds: float, min_steps: int = 1) -> tuple[int, float]:
    """``(steps, wall seconds)``: single steps of ``integrator`` on ``scene``,
    each synchronised, until ``seconds`` have passed and at least
    ``min_steps`` were taken."""
    import drjit as dr

    start = time.perf_counter()
    steps = 0
    while time.perf_counter() - start < seconds or steps < min_steps:
        integrator.step(scene, 1)
        dr.sync_thread()
        steps += 1
    return steps, time.perf_counter() - start
