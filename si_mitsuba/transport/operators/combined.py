"""The combined strategy: each step applies either the random-directions
operator or the shooting operator (docs/design.md section 5), a
:class:`~si_mitsuba.transport.operators.protocol.TransportOperator`.

The rule: a step takes one value ``u`` from the transport's sampler
(``next_1d``) and shoots when ``u < shooting_probability``, else casts its
line bundles; the chosen operator then takes its own values (so a step
takes ``1 + 4`` or ``1 + directions.values_per_step`` values;
``values_per_step`` is the larger). Both operators have the same
conditional mean given the iterate, ``E[T* L | L] = rho F L`` (plus the
same environment term: the directions' lines gather it where they leave the
scene, a shooting step by one cosine ray per patch), so every mixture has it
too and the mean of the iterates converges to the same solution. A random
choice rather than a fixed alternation: the choice then belongs to the
studied sequence like every other random decision of a step, and
``shooting_probability`` can be any number in [0, 1], not only a ratio of
small integers. The cost: reading ``u`` on the host is one small
synchronisation per step.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ...checks import check_float


class Combined:
    """Shooting with probability ``shooting_probability``, else random
    directions (the protocol:
    :class:`~si_mitsuba.transport.operators.protocol.TransportOperator`; the two
    operators share one atlas and state). ``shots`` counts the shooting
    steps taken, ``steps`` all steps."""

    def __init__(self, directions, shooting, shooting_probability: float = 0.5):
        self.shooting_probability = check_float(shooting_probability, "parameter shooting_probability", 0.0, 1.0)
        self.directions, self.shooting = directions, shooting
        self.steps = self.shots = 0

    pairs = False

    @property
    def bundles(self):
        """The random-directions half's bundles (the protocol's ``bundles``)."""
        return self.directions

    @property
    def values_per_step(self) -> int:
        """The most values a step takes: the choice and the larger operator's."""
        return 1 + max(self.directions.values_per_step, self.shooting.values_per_step)

    def emission(self) -> mi.Color3f:
        return self.directions.emission()

    def choose(self, sampler: mi.Sampler):
        """Take the step's first value and return the operator it picks."""
        u = mi.Float(sampler.next_1d())
        dr.eval(u)
        shoot = float(dr.slice(u, 0)) < self.shooting_probability
        self.steps += 1
        self.shots += int(shoot)
        return self.shooting if shoot else self.directions

    def draw(self, sampler: mi.Sampler):
        return self.choose(sampler).draw(sampler)

    def apply(self, L: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
        return self.choose(sampler).apply(L, sampler)
