"""Running a study in resumable pieces, with progress.

A study is a set of *pieces* (one curve: a generator, a seed, a setting),
each computed by a function and written as its own JSON file when done
(atomically, :func:`output.write_json`, with a checksum). :func:`run_pieces`
shows a tqdm bar over the pieces and computes only those it cannot reuse, so
a study interrupted anywhere resumes from what it had written.

A piece is reused only when it matches. Each piece has a *signature*
(:func:`signature`): the SHA-256 of the canonical JSON of the study's frozen
scale and the piece's own settings. It is stored in the piece's file under
:data:`SIGNATURE_KEY`; a file whose recorded signature differs (another
scale, another setting: ``--full`` after a quick run into the same folder),
or that is damaged (not JSON, or its checksum fails), is recomputed, with a
warning naming the file.

A long single piece checkpoints itself: :func:`iteration_curve` (the step
loop every stochastic-iteration curve uses) saves the integrator's state
(:mod:`si_mitsuba.study.state`) and its own partial record every
``checkpoint_seconds``; run again after an interruption it loads the
checkpoint and continues, bit-for-bit where Dr.Jit's parallel scatter is
(one thread), statistically the same otherwise. The checkpoint's name holds
the piece's signature, so a checkpoint of other settings is never resumed.

Usage::

    def piece(key, checkpoint):           # checkpoint: a Path for state files
        ...
        return {"errors": [...]}          # JSON-able

    results = run_pieces(out / "curves", {"rand_s1": piece, ...}, desc="Fig. 5",
                         scale=SCALE, settings={"rand_s1": {"generator": "rand", "seed": 1}, ...})
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import StudyError
from . import cluster
from .metrics import BatchMeans, MetricError
from .output import digest, read_json_or_none, warn, write_json
from .state import StateError, load_state, save_state
from .timing import timed

SIGNATURE_KEY = "_signature"
"""The entry of a piece's JSON that records its :func:`signature`."""


class RunnerError(StudyError):
    """A bad piece key or argument of the runner."""


def _check_key(key: str) -> str:
    if not isinstance(key, str) or not key or any(not (c.isalnum() or c in "-_.=") for c in key):
        raise RunnerError(
            f"piece key {key!r} must be a non-empty string of letters, digits and -_.= (it names the piece's file)"
        )
    return key


def piece_file(folder: Path | str, key: str) -> Path:
    return Path(folder) / f"{_check_key(key)}.json"


def scale_dict(scale: Any) -> Any:
    """A study's scale as plain JSON data: a dataclass (the studies' frozen
    scales) as its fields, a mapping as a dict, ``None`` as ``None``."""
    if scale is None:
        return None
    if dataclasses.is_dataclass(scale) and not isinstance(scale, type):
        return dataclasses.asdict(scale)
    if isinstance(scale, Mapping):
        return dict(scale)
    raise RunnerError(f"scale must be a dataclass, a mapping or None, got {type(scale).__name__}")


def signature(scale: Any = None, settings: Any = None) -> str:
    """The signature of a piece: SHA-256 of the canonical JSON (sorted keys)
    of ``{"scale": scale_dict(scale), "settings": settings}``. Stable across
    processes and Python versions: it depends on the values only."""
    return digest({"scale": scale_dict(scale), "settings": settings})


def _checkpoint(folder: Path, key: str, sig: str) -> Path:
    return folder / f"{key}.{sig[:12]}.state.npz"


def _stale_checkpoints(folder: Path, key: str, keep: Path) -> list[Path]:
    pattern = re.compile(re.escape(key) + r"(\.[0-9a-f]{12})?\.state\.npz")
    return [p for p in folder.glob(f"{key}*.state.npz") if pattern.fullmatch(p.name) and p != keep]


def run_pieces(
    folder: Path | str,
    pieces: dict[str, Callable[[str, Path], dict]],
    desc: str = "pieces",
    progress: bool = True,
    *,
    scale: Any = None,
    settings: Mapping[str, Any] | None = None,
) -> dict[str, dict]:
    """Compute each piece ``pieces[key](key, checkpoint_path)`` that has no
    usable file ``folder/key.json``, write its result there with its
    signature (``signature(scale, settings[key])``), and return every
    piece's result, ``result["reused"]`` telling which were read back.

    A file is used only when it reads back whole (JSON, checksum) and its
    recorded signature equals the piece's; otherwise the piece is computed
    again, with a warning naming the file. ``checkpoint_path``
    (``folder/key.<signature>.state.npz``) is for the piece's own
    checkpoints; it is removed when the piece is done, and checkpoints of
    the same key with another signature are removed before it starts.
    Inside :func:`cluster.using_cluster` the pieces to compute run as tasks
    of that Dask cluster; their results are written here, by this process,
    as they arrive."""
    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    settings = dict(settings or {})
    unknown = sorted(set(settings) - set(pieces))
    if unknown:
        raise RunnerError(f"settings given for pieces that do not exist: {', '.join(unknown)}")
    results, todo, checkpoints, signatures = {}, {}, {}, {}
    with tqdm(total=len(pieces), desc=desc, unit="curve", disable=not progress, leave=False) as bar:
        for key, compute in pieces.items():
            path = piece_file(folder, key)
            sig = signature(scale, settings.get(key))
            data = read_json_or_none(path)
            if isinstance(data, dict) and data.get(SIGNATURE_KEY) == sig:
                data["reused"] = True
                results[key] = data
                bar.update(1)
                continue
            if data is not None:
                warn(
                    f"{path} was written for other settings (signature "
                    f"{str(data.get(SIGNATURE_KEY, 'none'))[:12]}, this run's {sig[:12]}); recomputing it"
                )
            ckpt = _checkpoint(folder, key, sig)
            for stale in _stale_checkpoints(folder, key, ckpt):
                stale.unlink()
            todo[key], checkpoints[key], signatures[key] = compute, ckpt, sig
        client = cluster.active_client()
        if client is not None and todo:
            computed = cluster.compute_pieces(client, todo, checkpoints)
        else:
            computed = ((key, compute(key, checkpoints[key])) for key, compute in todo.items())
        for key, result in computed:
            results[key] = _finish(folder, key, result, signatures[key], checkpoints[key])
            bar.update(1)
    return {key: results[key] for key in pieces}


def _finish(folder: Path, key: str, result, sig: str, ckpt: Path) -> dict:
    """Write a computed piece with its signature (atomically, by this
    process) and remove its checkpoint."""
    if not isinstance(result, dict):
        raise RunnerError(f"piece {key!r} returned {type(result).__name__}, not a dict")
    result[SIGNATURE_KEY] = sig
    write_json(piece_file(folder, key), result)
    if ckpt.exists():
        ckpt.unlink()
    result["reused"] = False
    return result


def _iterate_numpy(integrator) -> np.ndarray:
    """The latest iterate L_m as numpy (P, 3) float64."""
    return integrator.iteration.current_numpy()


def iteration_curve(
    integrator,
    scene,
    steps: int,
    at,
    measure: Callable,
    *,
    checkpoint: Path | None = None,
    checkpoint_seconds: float = 60.0,
    batches: int = 32,
    progress: bool = False,
    desc: str = "steps",
) -> dict:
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
    from tqdm import tqdm

    steps = int(steps)
    at = sorted({int(a) for a in at if 1 <= int(a) <= steps})
    if steps < 1 or not at:
        raise RunnerError(
            f"iteration_curve: steps must be >= 1 and at must hold step counts in 1..{steps}, "
            f"got steps={steps}, at={at}"
        )
    # burn_in "auto": the batch means start again when the rule restarts the mean
    burn_in = getattr(integrator, "burn_in", 0)
    burn_in = burn_in if isinstance(burn_in, int) else 0
    restarted = None
    bm = BatchMeans(batches)
    rec = {"at": [], "seconds": [], "records": [], "first_step_seconds": None, "step_seconds": 0.0}
    if checkpoint is not None and Path(checkpoint).is_file():
        try:
            info = load_state(integrator, scene, checkpoint)
            rec = info["extra"]["json"]
            bm = BatchMeans.from_state({k[3:]: info["extra"][k] for k in info["extra"] if k.startswith("bm_")})
        except (StateError, MetricError, KeyError):
            integrator.reset()  # an unusable checkpoint: start again
    done = integrator.iterations
    last_save = time.perf_counter()
    with tqdm(total=steps, initial=done, desc=desc, unit="step", disable=not progress, leave=False) as bar:
        while done < steps:
            _, dt = timed(lambda: integrator.step(scene, 1))
            done += 1
            if done == 1:
                rec["first_step_seconds"] = dt
            else:
                rec["step_seconds"] += dt
            point = integrator.iteration.burn_point
            if restarted is None:
                restarted = point
            if point != restarted:
                bm, restarted = BatchMeans(batches), point
            if done > burn_in:
                bm.add(_iterate_numpy(integrator))
            if done in at:
                rec["at"].append(done)
                rec["seconds"].append(rec["step_seconds"])
                rec["records"].append(measure(integrator, bm))
            bar.update(1)
            if checkpoint is not None and done < steps and time.perf_counter() - last_save > checkpoint_seconds:
                state = bm.state()
                save_state(
                    integrator, scene, checkpoint, extra={"json": rec, **{f"bm_{k}": v for k, v in state.items()}}
                )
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


def error_at_time_text(t_query: float, times, errors, name: str = "path") -> str:
    """:func:`error_at_time` as report text: the error (4 decimals), or,
    outside the curve's time range, what is true instead ("path's curve
    ends at 4.1 s", "... starts at 0.31 s", "path has no curve")."""
    value = error_at_time(t_query, times, errors)
    if np.isfinite(value):
        return f"{value:.4f}"
    t, e = np.asarray(times, float), np.asarray(errors, float)
    t = t[(t > 0) & (e > 0)]
    if t.size == 0:
        return f"{name} has no curve"
    if t_query > t.max():
        return f"{name}'s curve ends at {t.max():.2g} s"
    return f"{name}'s curve starts at {t.min():.2g} s"
