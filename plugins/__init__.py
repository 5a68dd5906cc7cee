"""Mitsuba plugins of si-mitsuba, registered on import.

Installed as ``si_mitsuba.plugins`` (see pyproject.toml), so ``import
si_mitsuba`` registers them all: ``samplers`` (one sampler per generator of
``si_mitsuba.generators.names()``) and ``stochastic_iteration`` (the
integrator). Each module registers its plugins on its last line.
"""

from . import (
    samplers,  # noqa: F401
    stochastic_iteration,  # noqa: F401
)
