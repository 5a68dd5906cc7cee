"""The Cornell box study's integrators (experiments/cornell_box.py): each
setting steps with every generator, the powers of pi included, whose one
lane reads a step's values as one block of its stream."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from experiments import cornell_box as cb
from si_mitsuba.transport.operators.emitter_shot import EmitterShot


@pytest.mark.parametrize("setting", sorted(cb.SETTINGS))
def test_the_powers_of_pi_block_holds_a_steps_values_in_every_setting(setting):
    # the defaults' first shot of area lights takes one value a step more than the lines
    # (its seed): a block sized for the lines alone made the sampler refuse the step
    scene = mi.load_file("scenes/cornell_box.xml")
    integ = cb.make_integrator("pi_powers", 0, setting, cb.scale(False).replace(patches=256, lines=16))
    integ.step(scene, 2)
    assert isinstance(integ.solve.operator, EmitterShot) == (setting == "defaults")
    radiance = integ.patch_radiance()
    assert np.isfinite(radiance).all() and radiance.mean() > 0
