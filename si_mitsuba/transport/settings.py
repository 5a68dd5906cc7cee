"""The settings of the ``stochastic_iteration`` integrator: one frozen,
validated object (docs/design.md section 5).

:class:`IntegratorSettings` holds the plugin's XML parameters in their
canonical Python types. It is validated once, when it is made, with the
package's shared checks (:mod:`si_mitsuba.checks`), whether it is parsed
from Mitsuba's properties (:meth:`IntegratorSettings.from_properties`, what
the plugin does) or built from keywords (``IntegratorSettings(lines=64)``,
what tests and studies do). It cannot change afterwards; :meth:`replace`
makes a new, validated one. The integrator's ``to_string``, its
``traverse`` and the study's state files all derive from :data:`FIELDS`.

The sizes a user sets are checked against the memory they would take
before anything is allocated (:func:`si_mitsuba.checks.check_allocation`):
a step's line bundles and the patch budget when the settings are made,
the scene's triangles (each gets at least one patch) when the integrator is
prepared for a scene (:meth:`IntegratorSettings.check_scene`).
"""

from __future__ import annotations

import dataclasses
import math

import mitsuba as mi

from ..checks import check_allocation, check_bool, check_choice, check_entries, check_float, check_int
from ..errors import ParameterError
from .display.displays import DISPLAY_NAMES, display_named
from .gradients.pace import OptimisationPace
from .iteration.start import STARTS
from .media.phase import DEFAULT_PHASE_BINS
from .operators.build import CONTROLS, DEFAULT_PATCHES, STRATEGIES
from .operators.directions import DEFAULT_DIRECTIONS, DEFAULT_LINE_BUDGET, LINES_MAX, OFFSETS
from .operators.media import DEFAULT_MEDIA_DIRECTIONS
from .operators.shooting import DEFAULT_BOUND

PLUGIN = "stochastic_iteration"

# Strategies that cast line bundles each step (``shooting`` casts none).
_BUNDLE_STRATEGIES = ("directions", "combined")

BYTES_PER_LINE = 16
"""Estimated bytes of one line's state in a step (the walk's outputs per lane:
patch index, side flag, mask and what Dr.Jit keeps of the origin when it
evaluates them). An upper estimate: the walk is one fused kernel."""

BYTES_PER_PATCH = 600
"""Estimated bytes per patch: the atlas's tables (area, reflectance,
emission, shape, element and code), their numpy twins during the build, the
first shot's shadow rays, and the iteration's state (iterate, float64 sum,
emission, gain, display mean, per-step flux)."""


def _name(field: str) -> str:
    return f"{PLUGIN}: parameter {field!r}"


@dataclasses.dataclass(frozen=True)
class IntegratorSettings:
    """The ``stochastic_iteration`` integrator's parameters, validated (see
    the plugin's parameter table for their meaning and defaults).

    ``IntegratorSettings(**keywords)`` validates as the XML parser does:
    an integer is an ``int`` (not a float or a bool), a boolean is a
    ``bool`` or the string ``"true"`` / ``"false"`` exactly, a choice is one
    of its strings. Raises :class:`~si_mitsuba.errors.ParameterError`
    naming the parameter, or :class:`~si_mitsuba.errors.ResourceError` when
    a step or the patch budget would not fit in memory."""

    strategy: str = "directions"
    shooting_probability: float = 0.5
    bound: float = DEFAULT_BOUND
    lines: int | None = None
    patches: int | None = None
    offset: str = "jitter"
    directions: int | None = None
    line_budget: int | None = None
    media_directions: int = DEFAULT_MEDIA_DIRECTIONS
    media_resolution: int | None = None
    media_phase_bins: int = DEFAULT_PHASE_BINS
    start: str = "ambient"
    burn_in: int | str = "auto"
    display: str | None = None
    diffuse_approximation: bool = False
    render_steps: int | None = None
    adjoint_steps: int | None = None
    control: str = "auto"
    emitter_shot: bool | str = "auto"
    gather: dataclasses.InitVar[bool | str | None] = None

    def __post_init__(self, gather):
        values = {
            "strategy": check_choice(self.strategy, _name("strategy"), STRATEGIES),
            "shooting_probability": check_float(self.shooting_probability, _name("shooting_probability"), 0.0, 1.0),
            "bound": check_float(self.bound, _name("bound"), 0.0, None, lo_open=True),
            "lines": None if self.lines is None else check_int(self.lines, _name("lines"), 1),
            "patches": _maybe_int(self.patches, "patches", 1),
            "offset": check_choice(self.offset, _name("offset"), OFFSETS),
            "directions": None if self.directions is None else check_int(self.directions, _name("directions"), 1),
            "line_budget": _maybe_int(self.line_budget, "line_budget", 1),
            "media_directions": check_int(self.media_directions, _name("media_directions"), 1),
            "media_resolution": (
                None
                if self.media_resolution is None
                else check_int(self.media_resolution, _name("media_resolution"), 1)
            ),
            "media_phase_bins": check_int(self.media_phase_bins, _name("media_phase_bins"), 1),
            "start": check_choice(self.start, _name("start"), STARTS),
            "burn_in": check_burn_in(self.burn_in, _name("burn_in")),
            "display": check_display(self.display, gather),
            "diffuse_approximation": check_bool(self.diffuse_approximation, _name("diffuse_approximation")),
            "render_steps": _maybe_int(self.render_steps, "render_steps", 0),
            "adjoint_steps": _maybe_int(self.adjoint_steps, "adjoint_steps", 1),
            "control": check_choice(self.control, _name("control"), CONTROLS),
            "emitter_shot": check_emitter_shot(self.emitter_shot, _name("emitter_shot")),
        }
        if values["emitter_shot"] is True and (
            values["strategy"] != "directions" or values["control"] not in ("none", "auto")
        ):
            raise ParameterError(
                f"{_name('emitter_shot')} (the first shot of area lights) needs strategy 'directions' and control "
                f"'none' or 'auto', got strategy {values['strategy']!r}, control {values['control']!r}"
            )
        if values["emitter_shot"] is True and display_named(values["display"]).needs_direct:
            raise ParameterError(
                f"{_name('emitter_shot')} (the first shot of area lights) does not carry the direct part apart that "
                f"display {values['display']!r} reads; use display 'nee'"
            )
        if values["control"] not in ("none", "auto") and values["strategy"] != "directions":
            raise ParameterError(
                f"{_name('control')} {values['control']!r} needs strategy 'directions' (the control variate is "
                f"the random-directions operator's), got strategy {values['strategy']!r}"
            )
        if display_named(values["display"]).needs_direct and values["strategy"] != "directions":
            raise ParameterError(
                f"{_name('display')} {values['display']!r} needs strategy 'directions' (its lines carry the "
                f"direct part of the solution apart), got strategy {values['strategy']!r}"
            )
        for key, value in values.items():
            object.__setattr__(self, key, value)
        self.check_sizes()

    # ------------------------------------------------------------ construction
    @classmethod
    def from_properties(cls, props) -> IntegratorSettings:
        """The settings of Mitsuba ``Properties`` (the parameters present;
        the others keep their defaults). Each parameter read is marked as
        queried, so the caller can refuse the unknown ones."""
        given = {}
        if "gather" in props:  # the old boolean: an alias of display (check_display)
            given["gather"] = props["gather"]
        for field in FIELDS:
            if field in props:
                given[field] = props[field]
        return cls(**given)

    @classmethod
    def parse(cls, props):
        """``(settings, sampler)`` of the plugin's ``Properties``: the
        settings (:meth:`from_properties`) and the one nested ``<sampler>``
        (None without one); an unknown parameter or any other nested object
        is refused by name."""
        settings = cls.from_properties(props)
        # The nested sampler arrives under a generated name (e.g. _arg_0).
        objects = [k for k in props.unqueried() if props.type(k) == mi.Properties.Type.Object]
        unknown = [k for k in props.unqueried() if k not in objects]
        if unknown:
            raise ParameterError(
                f"{PLUGIN}: unknown parameter(s) {', '.join(map(repr, unknown))} (see the plugin's parameter table)"
            )
        samplers = [props[k] for k in objects if isinstance(props[k], mi.Sampler)]
        if len(samplers) != len(objects) or len(samplers) > 1:
            raise ParameterError(f"{PLUGIN}: the only nested object allowed is one <sampler> (the transport's)")
        return settings, (samplers[0] if samplers else None)

    def replace(self, **changes) -> IntegratorSettings:
        """New settings with ``changes``, validated; this object is unchanged."""
        unknown = sorted(set(changes) - set(FIELDS) - {"gather"})
        if unknown:
            raise ParameterError(
                f"{PLUGIN}: unknown setting(s) {', '.join(map(repr, unknown))} (valid: {', '.join(FIELDS)})"
            )
        if "gather" in changes and "display" not in changes:
            changes["display"] = None  # the alias decides, not this object's display
        return dataclasses.replace(self, **changes)

    def resolved(self, pace: OptimisationPace | None = None) -> IntegratorSettings:
        """These settings with the values left unset (None) that a solve
        needs filled: without ``pace`` the plain defaults (``patches``
        16384, ``line_budget`` 6 x 256^2, ``render_steps`` 1,
        ``adjoint_steps`` 16); with an optimisation's ``pace``
        (:class:`~si_mitsuba.transport.gradients.pace.OptimisationPace`)
        its ``patches`` and ``line_budget``, while ``render_steps`` and
        ``adjoint_steps`` stay None (the solve picks them per render:
        :meth:`~si_mitsuba.transport.solve.Solve.render_steps`). A value the
        user set is kept. ``lines`` and ``directions`` stay the pace rule's
        (None) either way."""
        fill = {}
        if self.patches is None:
            fill["patches"] = DEFAULT_PATCHES if pace is None else pace.patches
        if self.line_budget is None:
            fill["line_budget"] = DEFAULT_LINE_BUDGET if pace is None else pace.line_budget
        if pace is None and self.render_steps is None:
            fill["render_steps"] = DEFAULT_RENDER_STEPS
        if pace is None and self.adjoint_steps is None:
            fill["adjoint_steps"] = DEFAULT_ADJOINT_STEPS
        return self.replace(**fill) if fill else self

    @property
    def leaves_unset(self) -> bool:
        """Whether a value the optimisation pace would pick is unset
        (``patches``, ``line_budget``, ``render_steps``, ``adjoint_steps``)."""
        return None in (self.patches, self.line_budget, self.render_steps, self.adjoint_steps)

    # ------------------------------------------------------------ views
    def as_dict(self) -> dict:
        """``{name: value}`` in :data:`FIELDS` order; JSON-able."""
        return {field: getattr(self, field) for field in FIELDS}

    def describe(self) -> str:
        """``name=value, ...`` in :data:`FIELDS` order (the integrator's ``to_string``)."""
        return ", ".join(f"{field}={getattr(self, field)}" for field in FIELDS)

    @property
    def paper(self) -> bool:
        """Whether the iteration is the paper's: ``L_0 = Le``, a plain mean
        from the first step and the plain operator (``start = "emission"``,
        ``burn_in = 0``, ``control = "none"``)."""
        return self.start == "emission" and self.burn_in == 0 and self.control == "none"

    @property
    def reads_direct(self) -> bool:
        """Whether the display reads the direct part of the solution apart (``smooth``)."""
        return display_named(self.display).needs_direct

    @property
    def casts_bundles(self) -> bool:
        """Whether a step casts line bundles (``directions``, ``combined``)."""
        return self.strategy in _BUNDLE_STRATEGIES

    @property
    def lines_per_step(self) -> int:
        """The most lines one surface step casts (0 for ``shooting``):
        ``lines^2 x directions`` where both are known before the scene
        (``directions`` unset with ``lines`` set is ``DEFAULT_DIRECTIONS``);
        where the pace rule picks ``lines``
        (:func:`~si_mitsuba.transport.operators.directions.pace`), the most it can:
        ``lines`` up to ``LINES_MAX``, and ``directions`` unset fills at most
        ``line_budget + lines^2 / 2`` lines (a rounding), one bundle at least."""
        if not self.casts_bundles:
            return 0
        if self.lines is not None:
            return self.lines * self.lines * (DEFAULT_DIRECTIONS if self.directions is None else self.directions)
        n2 = LINES_MAX * LINES_MAX
        if self.directions is not None:
            return n2 * self.directions
        budget = DEFAULT_LINE_BUDGET if self.line_budget is None else self.line_budget
        return max(n2, budget + n2 // 2)

    # ------------------------------------------------------------ size guards
    def step_bytes(self) -> float:
        """Estimated bytes of one step's line state (of the most lines a step casts)."""
        return _float(self.lines_per_step) * BYTES_PER_LINE if self.casts_bundles else 0.0

    @staticmethod
    def patch_bytes(patches: int) -> float:
        """Estimated bytes of an atlas and iteration of ``patches`` patches."""
        return _float(patches) * BYTES_PER_PATCH

    def check_sizes(self, triangles: int = 0) -> None:
        """Refuse settings whose step or atlas would not fit (raises
        :class:`~si_mitsuba.errors.ResourceError` naming the parameter);
        ``triangles``: the scene's mesh triangles, each of which gets a
        patch of its own (0 when no scene is known yet)."""
        if self.casts_bundles:
            lines = f"parameter 'lines' ({self.lines}) or 'directions' ({self.directions})"
            ruled = self.lines is None
            if ruled and self.directions is None:
                lines += f" or 'line_budget' ({self.line_budget})"
            n = "N" if ruled else self.lines
            d = self.directions or ("D" if ruled else DEFAULT_DIRECTIONS)
            step = f"{PLUGIN}: a step's {n}^2 x {d} lines" + (f" (at most {self.lines_per_step})" if ruled else "")
            check_allocation(self.step_bytes(), step, lines)
            check_entries(self.lines_per_step, step, lines)
        patches = DEFAULT_PATCHES if self.patches is None else self.patches  # the most the rules give
        count = patches + int(triangles)
        what = (
            f"{PLUGIN}: the patch atlas of {patches} patches"
            if not triangles
            else f"{PLUGIN}: the patch atlas of {patches} patches and {int(triangles)} triangles (each gets a patch)"
        )
        check_allocation(self.patch_bytes(count), what, f"parameter 'patches' ({self.patches})")
        check_entries(count, what, f"parameter 'patches' ({self.patches})")

    def check_scene(self, scene) -> None:
        """:meth:`check_sizes` with ``scene``'s triangles, before the atlas is built."""
        self.check_sizes(scene_triangles(scene))


FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(IntegratorSettings))
"""The settings' names, in order: the one list that ``to_string``,
``traverse`` and the state files derive from."""


DEFAULT_RENDER_STEPS = 1
"""A render's primal steps without gradients (``render_steps`` unset)."""

DEFAULT_ADJOINT_STEPS = 16
"""A derivative pass's steps where no optimisation pace picks them (``adjoint_steps`` unset)."""


PAPER = {"start": "emission", "burn_in": 0, "control": "none", "emitter_shot": False}
"""The settings of the paper's iteration (``L_0 = Le``, every iterate in the
mean, the plain operator: no control variate, no first shot of area lights);
the studies that reproduce the paper's figures pin them."""


def check_display(display, gather=None) -> str:
    """``display``: one of :data:`~si_mitsuba.transport.display.displays.DISPLAY_NAMES`,
    ``nee`` when not given. ``gather``: the old boolean parameter, kept as an
    alias (``true`` is ``display="gather"``, ``false`` the old plain display
    ``display="patch"``); given with a different ``display`` it is refused."""
    if gather is not None:
        alias = "gather" if check_bool(gather, _name("gather")) else "patch"
        if display is not None and check_choice(display, _name("display"), DISPLAY_NAMES) != alias:
            raise ParameterError(
                f"{PLUGIN}: parameter 'gather' ({gather!r}) is an alias of display={alias!r} "
                f"and contradicts display={display!r}: give display alone"
            )
        return alias
    return "nee" if display is None else check_choice(display, _name("display"), DISPLAY_NAMES)


def _maybe_int(value, field: str, lo: int) -> int | None:
    """None (the rule picks it), or :func:`~si_mitsuba.checks.check_int` of the parameter ``field``."""
    return None if value is None else check_int(value, _name(field), lo)


def check_emitter_shot(value, name: str) -> bool | str:
    """``emitter_shot``: a boolean (as :func:`~si_mitsuba.checks.check_bool`)
    or the string ``"auto"`` exactly: on where it applies
    (:func:`~si_mitsuba.transport.operators.build.resolve_emitter_shot`)."""
    if isinstance(value, str) and value == "auto":
        return value
    if isinstance(value, str) and value not in ("true", "false"):
        raise ParameterError(f"{name} must be a boolean (true or false) or 'auto', got {value!r}")
    return check_bool(value, name)


def check_burn_in(value, name: str) -> int | str:
    """``burn_in``: an integer >= 0 (iterates left out of the mean) or the
    string ``"auto"`` exactly (the run decides: :mod:`~si_mitsuba.transport.iteration.burn_in`)."""
    if isinstance(value, str):
        if value == "auto":
            return value
        raise ParameterError(f"{name} must be an integer >= 0 or 'auto', got {value!r}")
    return check_int(value, name, 0)


def scene_triangles(scene) -> int:
    """The triangles of ``scene``'s meshes."""
    total = 0
    for shape in scene.shapes():
        if shape.is_mesh():
            total += int(shape.face_count())
    return total


def _float(n: int) -> float:
    """``n`` as a float, ``inf`` beyond the float range (a huge size is refused, not an OverflowError)."""
    try:
        return float(n)
    except OverflowError:
        return math.inf
