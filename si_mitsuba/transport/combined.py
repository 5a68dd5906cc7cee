"""The combined strategy: each step applies either the random-directions
operator or the shooting operator (DESIGN.md section 5).

The rule: a step takes one value ``u`` from the transport's sampler
(``next_1d``) and shoots when ``u < shooting_probability``, else casts its
line bundles; the chosen operator then takes its own values (so a step
takes ``1 + 4`` or ``1 + directions.values_per_step`` values). Both
operators have the same conditional mean given the iterate,
``E[T* L | L] = rho F L`` (plus the same environment term: the directions'
lines gather it where they leave the scene, a shooting step by one cosine
ray per patch), so every mixture has it too and the mean of the iterates
converges to the same solution. A random choice rather than a fixed
alternation: the choice then belongs to the studied sequence like every
other random decision of a step, and ``shooting_probability`` can be any
number in [0, 1], not only a ratio of small integers. The cost: reading
``u`` on the host is one small synchronisation per step.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi


class Combined:
    """``op(L, sampler)``: shooting with probability ``shooting_probability``,
    else random directions; ``shots`` counts the shooting steps taken."""

    def __init__(self, directions, shooting, shooting_probability: float = 0.5):
        p = float(shooting_probability)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"shooting_probability must be in [0, 1], got {shooting_probability!r}")
        self.directions, self.shooting, self.shooting_probability = directions, shooting, p
        self.steps = self.shots = 0

    @property
    def values_per_step(self) -> tuple[int, int]:
        """(values of a directions step, values of a shooting step)."""
        return 1 + self.directions.values_per_step, 1 + self.shooting.values_per_step

    def choose(self, sampler: mi.Sampler):
        """Take the step's first value and return the operator it picks."""
        u = mi.Float(sampler.next_1d())
        dr.eval(u)
        shoot = float(dr.slice(u, 0)) < self.shooting_probability
        self.steps += 1
        self.shots += int(shoot)
        return self.shooting if shoot else self.directions

    def draw(self, sampler: mi.Sampler):
        """Take exactly the values one step takes, without transporting
        (what a replay of the sampler's position needs)."""
        return self.choose(sampler).draw(sampler)

    def __call__(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        return self.choose(sampler)(L, sampler)
