"""The transport operator of a strategy: ``directions``, ``shooting`` or
``combined`` (DESIGN.md section 5), built with its parameters checked."""

from __future__ import annotations

import math

from .combined import Combined
from .directions import DEFAULT_DIRECTIONS, RandomDirections
from .shooting import DEFAULT_BOUND, Shooting

STRATEGIES = ("directions", "shooting", "combined")


def make_operator(strategy: str, scene, atlas, *, lines: int = 256, directions: int = DEFAULT_DIRECTIONS,
                  offset: str = "jitter", shooting_probability: float = 0.5, bound: float = DEFAULT_BOUND):
    """The operator ``op(L, sampler) -> T* L`` of ``strategy``.

    ``lines``, ``directions``, ``offset``: the random-directions operator's
    (used by ``directions`` and ``combined``); ``shooting_probability``: the
    chance that a ``combined`` step shoots (in [0, 1]); ``bound``: the
    shooting operator's G clamp. Bad values raise ``ValueError`` naming the
    parameter.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
    try:
        p = float(shooting_probability)
    except (TypeError, ValueError):
        raise ValueError(f"shooting_probability must be a number in [0, 1], got {shooting_probability!r}") from None
    if not (math.isfinite(p) and 0.0 <= p <= 1.0):
        raise ValueError(f"shooting_probability must be in [0, 1], got {shooting_probability!r}")
    if strategy == "directions":
        return RandomDirections(scene, atlas, lines, directions, offset)
    if strategy == "shooting":
        return Shooting(scene, atlas, bound)
    return Combined(RandomDirections(scene, atlas, lines, directions, offset), Shooting(scene, atlas, bound), p)
