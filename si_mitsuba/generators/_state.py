"""The shared pieces of every ``state`` getter and setter, in the manner of
numpy's ``BitGenerator.state``: a state is a dict whose values are JSON-able
scalars, lists and dicts, or numpy arrays at its top level only (a state
file stores those as npz entries), so a state nested in another is flattened
into it under a dotted prefix (:func:`nest`, :func:`unnest`).

A setter first compares what makes a state foreign (the generator, its
parameters, the number of lanes) with :func:`check_match`, naming what
differs, and only then restores the position.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import GeneratorError, check_int


def nest(prefix: str, inner: dict) -> dict:
    """``inner``'s entries under ``prefix.``, for flattening into an outer state."""
    return {f"{prefix}.{k}": v for k, v in inner.items()}


def unnest(prefix: str, state: dict) -> dict:
    """The entries of ``state`` under ``prefix.``, without the prefix."""
    head = prefix + "."
    return {k[len(head) :]: v for k, v in state.items() if k.startswith(head)}


def plain(value):
    """``value`` as JSON-able Python: numpy scalars to int/float, tuples to lists."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def check_match(own: dict, given, keys, who: str) -> None:
    """Refuse ``given`` unless it holds ``keys`` with the values of ``own``
    (dicts compared entry by entry, so the message names the parameter)."""
    if not isinstance(given, dict):
        raise GeneratorError(f"{who}: a state is a dict (from the state getter), got {type(given).__name__}")
    for key in keys:
        if key not in given:
            raise GeneratorError(f"{who}: the state has no {key!r} entry: it is not a state of this {who}")
        mine, theirs = plain(own[key]), plain(given[key])
        if isinstance(mine, dict) and isinstance(theirs, dict):
            for k in sorted(set(mine) | set(theirs)):
                if mine.get(k) != theirs.get(k):
                    raise GeneratorError(
                        f"{who}: the state is of {key} {k}={theirs.get(k)!r}, but this one "
                        f"has {k}={mine.get(k)!r}: a state of another {who} is refused"
                    )
        elif mine != theirs:
            raise GeneratorError(
                f"{who}: the state is of {key} {theirs!r}, but this one has {key} {mine!r}: "
                f"a state of another {who} is refused"
            )


def array(given: dict, key: str, like: np.ndarray, who: str) -> np.ndarray:
    """Entry ``key`` of ``given`` as a fresh array of the shape and dtype of ``like``."""
    if key not in given:
        raise GeneratorError(f"{who}: the state has no {key!r} entry")
    a = np.asarray(given[key])
    if a.shape != like.shape:
        raise GeneratorError(f"{who}: state entry {key!r} has shape {a.shape}, expected {like.shape}")
    return a.astype(like.dtype, copy=True)


def integer(given: dict, key: str, who: str, lo: int = 0) -> int:
    """Entry ``key`` of ``given``, an integer at least ``lo``."""
    if key not in given:
        raise GeneratorError(f"{who}: the state has no {key!r} entry")
    return check_int(plain(given[key]), f"{who}: state entry {key!r}", lo)
