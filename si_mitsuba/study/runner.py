"""Running a study in resumable pieces, with progress (issue 4, part 3).

A study is a set of *pieces* (one curve: a generator, a seed, a setting),
each computed by a function and written as its own JSON file when done
(atomically, :func:`output.write_json`). :func:`run_pieces` shows a tqdm
bar over the pieces and computes only those whose file is missing, so a
study interrupted anywhere resumes from what it had written.

A long single piece checkpoints itself: :func:`iteration_curve` (the step
loop every stochastic-iteration curve uses) saves the integrator's state
(:mod:`si_mitsuba.study.state`) and its own partial record every
``checkpoint_seconds``; run again after an interruption it loads the
checkpoint and continues, bit-for-bit where Dr.Jit's parallel scatter is
(one thread), statistically the same otherwise.

Usage::

    def piece(key, checkpoint):           # checkpoint: a Path for state files
        ...
        return {"errors": [...]}          # JSON-able

    results = run_pieces(out / "curves", {"rand_s1": piece, ...}, desc="Fig. 5")
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from . import cluster
from .metrics import BatchMeans, MetricError
from .output import read_json, write_json
from .state import StateError, load_state, save_state


class RunnerError(ValueError):
    """A bad piece key or argument of the runner."""


def _check_key(key: str) -> str:
    if not isinstance(key, str) or not key or any(not (c.isalnum() or c in "-_.=") for c in key):
        raise RunnerError(f"piece key {key!r} must be a non-empty string of letters, digits and -_.= "
                          "(it names the piece's file)")
    return key


def piece_file(folder: Path | str, key: str) -> Path:
    return Path(folder) / f"{_check_key(key)}.json"


def run_pieces(folder: Path | str, pieces: dict[str, Callable[[str, Path], dict]], desc: str = "pieces",
               progress: bool = True) -> dict[str, dict]:
    """Compute each piece ``pieces[key](key, checkpoint_path)`` whose file
    ``folder/key.json`` does not exist yet, write its result there, and
    return every piece's result (read back from the files that were there).
    ``checkpoint_path`` (``folder/key.state.npz``) is for the piece's own
    checkpoints; it is removed when the piece is done. Inside
    :func:`cluster.using_cluster` the missing pieces are computed as tasks
    of that Dask cluster, and their results written here as they arrive."""
    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    results = {}
    client = cluster.active_client()
    todo = {}
    with tqdm(total=len(pieces), desc=desc, unit="curve", disable=not progress, leave=False) as bar:
        for key, compute in pieces.items():
            path = piece_file(folder, key)
            if path.is_file():
                results[key] = read_json(path)
                results[key]["reused"] = True
            elif client is not None:
                todo[key] = compute            # computed below, on the cluster
                continue
            else:
                ckpt = folder / f"{key}.state.npz"
                result = compute(key, ckpt)
                write_json(path, result)
                if ckpt.exists():
                    ckpt.unlink()
                result["reused"] = False
                results[key] = result
            bar.update(1)
        if todo:                               # written here, by the client, as each arrives
            for key, result in cluster.compute_pieces(client, todo, {k: folder / f"{k}.state.npz" for k in todo}):
                write_json(piece_file(folder, key), result)
                ckpt = folder / f"{key}.state.npz"
                if ckpt.exists():
                    ckpt.unlink()
                result["reused"] = False
                results[key] = result
                bar.update(1)
    return {key: results[key] for key in pieces}


def _iterate_numpy(integrator) -> np.ndarray:
    """The latest iterate L_m as numpy (P, 3) float64."""
    cur = getattr(integrator, "_iteration").current
    return np.stack([np.asarray(cur[k], dtype=np.float64) for k in range(3)], axis=1)


def iteration_curve(integrator, scene, steps: int, at, measure: Callable, *, checkpoint: Path | None = None,
                    checkpoint_seconds: float = 60.0, batches: int = 32, progress: bool = False,
                    desc: str = "steps") -> dict:
    """Take ``steps`` steps of ``integrator`` on ``scene`` and record, at each
    step count in ``at``, ``measure(integrator, batch_means) -> dict``
    (``batch_means``: :class:`BatchMeans` of the kept iterates, so that the
    run can estimate its own error). The first step (atlas build and JIT
    compilation) is timed apart; ``seconds[k]`` is the step time summed
    over steps 2 .. at[k] (each step synchronised), the time axis of the
    study's error-against-time plots.

    Returns ``{"at", "seconds", "first_step_seconds", "records"}``; resumes
    from ``checkpoint`` when that file is there (and writes it every
    ``checkpoint_seconds``)."""
    import drjit as dr
    from tqdm import tqdm

    steps = int(steps)
    at = sorted({int(a) for a in at if 1 <= int(a) <= steps})
    if steps < 1 or not at:
        raise RunnerError(f"iteration_curve: steps must be >= 1 and at must hold step counts in 1..{steps}, "
                          f"got steps={steps}, at={at}")
    burn_in = int(getattr(integrator, "burn_in", 0))
    bm = BatchMeans(batches)
    rec = {"at": [], "seconds": [], "records": [], "first_step_seconds": None, "step_seconds": 0.0}
    if checkpoint is not None and Path(checkpoint).is_file():
        try:
            info = load_state(integrator, scene, checkpoint)
            rec = info["extra"]["json"]
            bm = BatchMeans.from_state({k[3:]: info["extra"][k] for k in info["extra"] if k.startswith("bm_")})
        except (StateError, MetricError, KeyError):
            integrator.reset()        # an unusable checkpoint: start again
    done = integrator.iterations
    last_save = time.perf_counter()
    with tqdm(total=steps, initial=done, desc=desc, unit="step", disable=not progress, leave=False) as bar:
        while done < steps:
            t0 = time.perf_counter()
            integrator.step(scene, 1)
            dr.sync_thread()
            dt = time.perf_counter() - t0
            done += 1
            if done == 1:
                rec["first_step_seconds"] = dt
            else:
                rec["step_seconds"] += dt
            if done > burn_in:
                bm.add(_iterate_numpy(integrator))
            if done in at:
                rec["at"].append(done)
                rec["seconds"].append(rec["step_seconds"])
                rec["records"].append(measure(integrator, bm))
            bar.update(1)
            if checkpoint is not None and done < steps and time.perf_counter() - last_save > checkpoint_seconds:
                state = bm.state()
                save_state(integrator, scene, checkpoint,
                           extra={"json": rec, **{f"bm_{k}": v for k, v in state.items()}})
                last_save = time.perf_counter()
    return rec


def error_at_time(t_query: float, times, errors) -> float:
    """An error curve (``errors`` against ``times``) interpolated log-log at
    ``t_query``; nan outside the curve's time range (no extrapolation). The
    studies compare methods at equal time with it."""
    t, e = np.asarray(times, float), np.asarray(errors, float)
    keep = (t > 0) & (e > 0)
    t, e = t[keep], e[keep]
    order = np.argsort(t)
    t, e = t[order], e[order]
    if t.size == 0 or t_query < t[0] or t_query > t[-1]:
        return float("nan")
    return float(np.exp(np.interp(np.log(t_query), np.log(t), np.log(e))))
