"""The integrator's settings (si_mitsuba.transport.settings): parsed and
validated once, the same from XML and from Python keywords, fixed after
the first step, and sizes refused before anything is allocated (issue 11's
integrator cases)."""

from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.checks import MEMORY_LIMIT_ENV
from si_mitsuba.errors import ParameterError, ResourceError
from si_mitsuba.plugins.stochastic_iteration import StochasticIterationIntegrator
from si_mitsuba.transport.iteration.stochastic import StochasticIteration
from si_mitsuba.transport.settings import BYTES_PER_PATCH, FIELDS, IntegratorSettings

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _plates():
    return mi.load_file(str(SCENES / "two_plates.xml"))


def _xml(params: str):
    return mi.load_string(f'<integrator version="3.0.0" type="stochastic_iteration">{params}</integrator>')


# ------------------------------------------------------------ one object, one list of fields
def test_defaults_and_one_list_of_fields():
    s = IntegratorSettings()
    assert FIELDS == (
        "strategy",
        "shooting_probability",
        "bound",
        "lines",
        "patches",
        "offset",
        "directions",
        "line_budget",
        "media_directions",
        "media_resolution",
        "media_phase_bins",
        "start",
        "burn_in",
        "display",
        "diffuse_approximation",
        "render_steps",
        "adjoint_steps",
        "control",
        "emitter_shot",
    )
    assert s.as_dict() == {
        "strategy": "directions",
        "shooting_probability": 0.5,
        "bound": 0.01,
        "lines": None,
        "patches": None,
        "offset": "jitter",
        "directions": None,
        "line_budget": None,
        "media_directions": 128,
        "media_resolution": None,
        "media_phase_bins": 4,
        "start": "ambient",
        "burn_in": "auto",
        "display": "nee",
        "diffuse_approximation": False,
        "render_steps": None,
        "adjoint_steps": None,
        "control": "auto",
        "emitter_shot": "auto",
    }
    # unset (None): the plain defaults, or an optimisation's pace (test_optimisation_pace.py)
    plain = s.resolved()
    assert (plain.patches, plain.line_budget, plain.render_steps, plain.adjoint_steps) == (16384, 6 * 256**2, 1, 16)
    assert s.leaves_unset and not plain.leaves_unset
    integ = mi.load_dict({"type": "stochastic_iteration", "lines": 64, "gather": True})
    assert integ.settings == IntegratorSettings(lines=64, gather=True) == IntegratorSettings(lines=64, display="gather")
    assert str(integ) == f"StochasticIterationIntegrator[{integ.settings.describe()}, iterations=0]"
    assert list(mi.traverse(integ).keys()) == list(FIELDS)
    assert all(getattr(integ, f) == getattr(integ.settings, f) for f in FIELDS)


def test_settings_are_frozen_and_replace_validates():
    s = IntegratorSettings(lines=64)
    with pytest.raises(AttributeError):
        s.lines = 16
    assert s.replace(lines=16).lines == 16 and s.lines == 64
    with pytest.raises(ParameterError, match="parameter 'lines' must be an integer >= 1, got 0"):
        s.replace(lines=0)
    with pytest.raises(ParameterError, match="unknown setting"):
        s.replace(line=16)


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"lines": 2.0}, "parameter 'lines' must be an integer, got 2.0"),
        ({"lines": True}, "parameter 'lines' must be an integer, got True"),
        ({"media_resolution": 0}, "parameter 'media_resolution' must be an integer >= 1"),
        ({"bound": float("nan")}, "parameter 'bound' must be a finite number"),
        ({"strategy": "photon"}, "parameter 'strategy' must be one of 'directions', 'shooting', 'combined'"),
        ({"gather": 1}, "parameter 'gather' must be a boolean"),
        ({"display": "path"}, "parameter 'display' must be one of 'nee', 'patch', 'gather'"),
        ({"display": "nee", "gather": True}, "parameter 'gather' .* is an alias of display='gather'"),
    ],
)
def test_keywords_are_validated_as_xml_is(kw, match):
    with pytest.raises(ParameterError, match=match):
        IntegratorSettings(**kw)


# ------------------------------------------------------------ issue 11 (a): booleans
def test_gather_is_an_alias_of_display():
    # The old boolean: true is the cosine gather, false the plain patch display (what it meant then).
    assert _xml('<boolean name="gather" value="true"/>').settings.display == "gather"
    assert _xml('<string name="gather" value="false"/>').settings.display == "patch"
    assert _xml('<string name="display" value="patch"/><boolean name="gather" value="false"/>').display == "patch"
    with pytest.raises(RuntimeError, match="parameter 'gather' must be a boolean"):
        _xml('<string name="gather" value="yes"/>')
    assert IntegratorSettings(display="patch").replace(gather=True).display == "gather"
    assert IntegratorSettings(gather=True).replace(lines=16).display == "gather"
    assert IntegratorSettings().display == "nee"


@pytest.mark.parametrize("name", ["diffuse_approximation"])
def test_a_boolean_string_false_is_false(name):
    # bool("false") is True: the string "false" used to turn the option on.
    assert getattr(_xml(f'<string name="{name}" value="false"/>'), name) is False
    assert getattr(_xml(f'<string name="{name}" value="true"/>').settings, name) is True
    assert getattr(_xml(f'<boolean name="{name}" value="false"/>').settings, name) is False
    for bad in ("yes", "False", "0", ""):
        with pytest.raises(RuntimeError, match=f"parameter '{name}' must be a boolean"):
            _xml(f'<string name="{name}" value="{bad}"/>')
    with pytest.raises(RuntimeError, match=f"parameter '{name}' must be a boolean"):
        _xml(f'<integer name="{name}" value="1"/>')


# ------------------------------------------------------------ issue 11 (b): fixed after the first step
def test_settings_change_before_the_first_step_and_are_refused_after():
    integ = mi.load_dict(
        {"type": "stochastic_iteration", "patches": 256, "lines": 32, "sampler": {"type": "independent"}}
    )
    integ.lines = 24  # before the first step: validated, and it takes effect
    assert integ.settings.lines == 24 and "lines=24" in str(integ)
    with pytest.raises(ParameterError, match="parameter 'lines' must be an integer >= 1"):
        integ.lines = 0
    scene = _plates()
    integ.step(scene, 1)
    assert integ.operator.lines == 24
    with pytest.raises(
        ParameterError, match="setting 'lines' cannot change after the first step .*make a new integrator with lines=16"
    ):
        integ.lines = 16
    with pytest.raises(ParameterError, match="setting 'display' cannot change"):
        integ.settings = integ.settings.replace(gather=True)
    with pytest.raises(Exception, match="Read-Only"):
        mi.traverse(integ)["lines"] = 16
    integ.lines = 24  # no change: nothing to refuse
    integ.reset()
    with pytest.raises(ParameterError, match="cannot change after the first step"):
        integ.burn_in = 3
    assert integ.lines == 24 and "lines=24" in str(integ) and integ.operator.lines == 24


# ------------------------------------------------------------ issue 11 (c): step counts
@pytest.mark.parametrize("count", [-1, 2.5, True, "2", None])
def test_step_count_must_be_an_integer_at_least_zero(count):
    integ = mi.load_dict({"type": "stochastic_iteration"})
    with pytest.raises(ParameterError, match="step count must be an integer"):
        integ.step(_plates(), count)
    assert integ.scene is None and integ.iterations == 0  # refused before anything was built
    with pytest.raises(ParameterError, match="count must be an integer"):
        StochasticIteration(mi.Color3f(1.0)).step(None, None, count)


def test_step_counts_zero_and_numpy_integers():
    scene = _plates()
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 16})
    integ.step(scene, 0)
    assert integ.iterations == 0 and integ.scene is scene
    integ.step(scene, np.int64(2))
    assert integ.iterations == 2


# ------------------------------------------------------------ issue 11 (d): sizes refused up front
@pytest.mark.parametrize(
    "kw,match",
    [
        ({"lines": 100000}, r"a step's 100000\^2 x 6 lines would need about .* lower parameter 'lines' \(100000\)"),
        (
            {"directions": 10**6},
            r"a step's N\^2 x 1000000 lines \(at most 1048576000000\) would need about .* "
            r"lower parameter 'lines' \(None\) or 'directions' \(1000000\)",
        ),
        ({"lines": 2**40}, r"lower parameter 'lines' \(1099511627776\)"),
        ({"lines": 10**400}, "an unbounded amount"),
        ({"patches": 10**9}, r"patch atlas of 1000000000 patches would need about .* lower parameter 'patches'"),
    ],
)
def test_huge_sizes_are_refused_before_allocating(kw, match):
    with pytest.raises(ResourceError, match=match):
        IntegratorSettings(**kw)
    with pytest.raises(RuntimeError, match=list(kw)[0]):
        mi.load_dict({"type": "stochastic_iteration", **kw})


def test_the_pace_rule_s_step_is_bounded_before_the_scene():
    # lines and directions from the rule: at most LINES_MAX^2 lines a bundle, the budget plus half a bundle.
    assert IntegratorSettings().lines_per_step == max(1024**2, 6 * 256**2 + 1024**2 // 2)
    assert IntegratorSettings(lines=64).lines_per_step == 6 * 64**2  # pinned lines: 6 directions
    assert IntegratorSettings(directions=3).lines_per_step == 3 * 1024**2
    assert IntegratorSettings(lines=64, directions=3).lines_per_step == 3 * 64**2
    with pytest.raises(ResourceError, match="parameter 'lines' .* or 'line_budget' \\(10000000000000\\)"):
        IntegratorSettings(line_budget=10**13)
    with pytest.raises(ParameterError, match="parameter 'line_budget' must be an integer >= 1, got 0"):
        IntegratorSettings(line_budget=0)


def test_shooting_casts_no_lines():
    assert IntegratorSettings(strategy="shooting", lines=100000).step_bytes() == 0


def test_a_step_beyond_drjits_array_limit_is_refused(monkeypatch):
    # 20000^2 x 16 = 6.4e9 lines: more entries than a Dr.Jit array holds, whatever the memory.
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "1000G")
    with pytest.raises(ResourceError, match="entries, more than Dr.Jit's limit .* lower parameter 'lines'"):
        IntegratorSettings(lines=20000, directions=16)


def test_the_scene_s_triangles_are_counted_when_preparing(monkeypatch):
    # A cube mesh: 12 triangles, each with a patch of its own, on a budget of 1.
    scene = mi.load_dict(
        {"type": "scene", "box": {"type": "cube"}, "lamp": {"type": "sphere", "emitter": {"type": "area"}}}
    )
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 1, "lines": 1, "directions": 1})
    monkeypatch.setenv(MEMORY_LIMIT_ENV, str(5 * BYTES_PER_PATCH))
    IntegratorSettings(patches=1, lines=1, directions=1)  # the budget alone fits
    with pytest.raises(ResourceError, match="1 patches and 12 triangles .* lower parameter 'patches'"):
        integ.prepare(scene)
    assert integ.scene is None and integ.atlas is None


# ------------------------------------------------------------ public accessors
def test_prepare_and_the_iteration_state():
    scene = _plates()
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 64, "lines": 16})
    assert integ.scene is None and integ.iteration is None and integ.operator is None
    integ.prepare(scene)
    it = integ.iteration
    assert integ.scene is scene and integ.iterations == 0 and integ.operator is not None
    integ.prepare(scene)
    assert integ.iteration is it  # built for it already
    integ.step(scene, 3)
    state = it.state()
    assert state["iterations"] == 3 and state["current"].shape == (3, it.size) and state["current"].dtype == np.float32
    assert state["total"].dtype == np.float64
    np.testing.assert_array_equal(it.current_numpy(), state["current"].T.astype(np.float64))
    mean = it.mean32()
    it.set_state({**state, "total": 2 * state["total"]})
    assert it.mean32() is not mean  # the display cache was cleared
    np.testing.assert_allclose(integ.patch_radiance(), 2 * (state["total"].T / 3), rtol=1e-12)
    with pytest.raises(ParameterError, match=r"shape \(3, 5\), this iteration needs \(3, "):
        it.set_state({**state, "current": np.zeros((3, 5), np.float32)})
    with pytest.raises(ParameterError, match="lacks total"):
        it.set_state({"iterations": 1, "current": state["current"]})
    assert isinstance(integ, StochasticIterationIntegrator)
