"""The studies' and benchmarks' toolkit: the one integrator builder
(si_mitsuba/study/scaffold.py) and synchronised timing
(si_mitsuba/study/timing.py)."""

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401
from si_mitsuba.errors import ParameterError
from si_mitsuba.study import timing
from si_mitsuba.study.scaffold import integrator_dict, load_integrator, sampler
from si_mitsuba.transport.settings import PAPER, IntegratorSettings


@pytest.mark.parametrize(
    "changes",
    [{}, {"lines": 16, "patches": 256, "display": "patch"}, {"strategy": "shooting", "bound": 0.5, **PAPER}],
)
def test_the_plugin_parses_back_the_settings(changes):
    integ = load_integrator(sampler=sampler("pcg32", 3), **changes)
    assert integ.settings == IntegratorSettings(**changes)


def test_only_what_differs_from_the_defaults_is_written():
    base = IntegratorSettings(lines=16)
    assert integrator_dict(base, display="nee", patches=256) == {
        "type": "stochastic_iteration",
        "lines": 16,
        "patches": 256,
    }
    assert integrator_dict(sampler={"type": "independent"})["sampler"] == {"type": "independent"}
    assert mi.load_dict(integrator_dict(base)).settings == base


def test_a_bad_setting_is_refused_before_any_scene():
    with pytest.raises(ParameterError, match="lines"):
        integrator_dict(lines=0)
    with pytest.raises(ParameterError, match="unknown setting"):
        integrator_dict(line=16)


def test_timed_returns_the_value_and_its_seconds():
    value, seconds = timing.timed(lambda: mi.Float(1.0) + 1.0)
    assert float(value[0]) == 2.0 and seconds >= 0.0
    assert timing.seconds(lambda: None, reps=3) >= 0.0
    assert timing.best(lambda: None, repeat=2, warm=True) >= 0.0


def test_interleaved_alternates_the_callables():
    calls = []
    fns = {k: (lambda k=k: calls.append(k)) for k in "ab"}
    times = timing.interleaved(fns, rounds=3, reps=2)
    assert calls == ["a", "b"] + ["a", "a", "b", "b"] * 3  # a warm-up each, then round by round
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3}
    assert set(timing.interleaved(fns, rounds=1, warm=False, reduce=np.median)) == {"a", "b"}
