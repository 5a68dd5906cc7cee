"""The solve: everything stochastic iteration keeps for one scene, and its
life cycle (docs/design.md section 5.11).

A :class:`Solve` is built for one scene from the integrator's settings and
its transport sampler. It holds the scene through a
:class:`~si_mitsuba.transport.lines.SceneLink` (only during calls for a scene
that holds its integrator, so that no reference cycle keeps the scene
alive), the patch atlas, a medium's volume elements, the operator, the
iteration, the display, the change watch and, once a derivative pass asked
for them, the gradients. It offers what the plugin delegates to it: follow
the scene's changes, step, reset, a new iteration from a given start, the
radiance a display reads, and the pace.

Every public method that touches the scene takes it and runs inside
:meth:`bound`; the plugin calls nothing else.
"""

from __future__ import annotations

import weakref
from contextlib import contextmanager

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import ParameterError, TransportError
from .atlas.build import layers_unchanged, refresh_materials
from .delta import GLOSSY, MIXED
from .display.displays import Display, MediaView, display_named
from .gradients.pace import SURFACE_STEPS, OptimisationPace
from .iteration.start import coarse_start, emission_scale, rescaled_start, start_radiance
from .iteration.stochastic import StochasticIteration
from .lines import SceneLink, view_key
from .live import DELTA, EMISSION, GEOMETRY, MEDIA, SceneWatch
from .media.volume import scene_media
from .operators.build import make_transport, operator_for
from .operators.control import ControlVariate


class Solve:
    """The stochastic-iteration solve of ``scene`` (module docstring) for
    ``settings`` (``IntegratorSettings``, checked) with the transport
    ``sampler``; ``owned``: the scene holds the integrator this solve
    belongs to (the link then holds the scene only during calls)."""

    def __init__(self, settings, sampler: mi.Sampler, scene: mi.Scene, owned: bool = False):
        # What the user asked (None: a rule picks it), the optimisation pace where the scene has a parameter
        # with gradients enabled (design 5.13), and the settings resolved by it or by the plain defaults.
        self.requested, self.sampler = settings, sampler
        self.optimisation = OptimisationPace.of(scene) if settings.leaves_unset else None
        self.settings = settings.resolved(self.optimisation)
        self.gradients = None  # made by the first derivative pass (gradients_for())
        # Whether the iteration began at a warm start (a change of materials), and whether a
        # reset without the scene left the start setting's L_0 to the next call (reset()).
        self._warm = self._start_pending = False
        # The last change's carry (carried_scale): the old and new primal iterations (weak references) and the scale.
        self._carried = None
        # The sensors rendered since the last render that stepped: the views of one round share its step;
        # the primal steps the round's first view took (the optimisation pace's adjoint steps follow them).
        self._round, self._round_steps = None, 1
        self.rounds = 0  # the rounds begun so far (a round's derivative passes share what is computed once a round)
        # The coarse start of a scene with a medium, with the operator it belongs to (_media_start).
        self._coarse = None
        self.settings.check_scene(scene)  # the atlas's size, before building it
        # The display the settings name, looked up once (a scene with a medium is shown by the media view).
        self.named_display = display_named(settings.display)
        if not self.named_display.media and scene_media(scene)[0] is not None:
            raise ParameterError(
                f"stochastic_iteration: parameter 'display' ({settings.display!r}) needs the direct part of the "
                "surface transport, which the media operator does not keep apart; use display 'nee' in a "
                "scene with a medium"
            )
        self.link = SceneLink(scene)
        self._build(scene)
        if owned:
            self.link.release()

    def _build(self, scene: mi.Scene) -> None:
        """The atlas, the volume, the operator, the iteration and the watch,
        as for a new scene (the transport sampler reseeded)."""
        transport = make_transport(scene, self.settings, link=self.link)
        self.atlas, self.volume, self.operator = transport.atlas, transport.volume, transport.operator
        self.display: Display = self.named_display if self.volume is None else MediaView(self.operator)
        if self.atlas.delta is not None and not self.display.delta:
            raise ParameterError(
                f"stochastic_iteration: parameter 'display' ({self.settings.display!r}) cannot show the "
                f"{'delta or glossy' if self.atlas.delta.glossy else 'delta'} surfaces {self.atlas.delta.names()} "
                "(its direct light misses what they reflect or transmit); "
                "use display 'nee'"
            )
        if self.atlas.delta is not None and self.atlas.delta.glossy and not self.display.glossy:
            raise ParameterError(
                f"stochastic_iteration: parameter 'display' ({self.settings.display!r}) cannot show the glossy "
                f"surfaces {self.atlas.delta.names(kinds=(GLOSSY, MIXED))} (it reads the patches at the first "
                "hit, which keep no light by direction); use display 'nee', which samples camera paths through them"
            )
        self.iteration = self._new_iteration(scene)
        self._warm = self._start_pending = False
        self.sampler.seed(0, 1)
        self.watch = SceneWatch(self.link)
        self.gradients = None  # (its iterates belonged to the old atlas)

    # ------------------------------------------------------------ the scene
    def is_for(self, scene: mi.Scene) -> bool:
        """Whether this solve belongs to ``scene``."""
        return self.link.is_for(scene)

    @contextmanager
    def bound(self, scene: mi.Scene):
        """The scene held for one call (:class:`~si_mitsuba.transport.lines.SceneLink`)."""
        with self.link.bound(scene):
            yield self

    def follow_changes(self, scene: mi.Scene) -> None:
        """Live parameters (``si_mitsuba.transport.live``): a change of
        reflectance or emission re-evaluates them on the same patches and
        restarts the mean from the current iterate (a warm start); any other
        change (geometry, a medium, a layer that was left out as black)
        rebuilds the transport as for a new scene."""
        changes = self.watch.changes()
        if changes:
            self._end_round()  # new parameters: the next render steps, whatever its sensor
            if self._begin_optimisation(scene):
                return
        if not changes:
            if self._start_pending:
                self.iteration, self._warm, self._start_pending = self._new_iteration(scene), False, False
            return
        if self.volume is not None or changes & {GEOMETRY, MEDIA} or not layers_unchanged(scene, self.atlas):
            self._build(scene)
            return
        before = self.materials()
        refresh_materials(
            scene, self.atlas, first_shot=True, delta_changed=DELTA in changes, changed=self.watch.changed_objects()
        )
        self.operator = operator_for(scene, self.atlas, self.settings)
        # A warm start from the current iterate carried to the new materials, unless a reset asked for the
        # start setting's; where the change only scaled the light's sources, the mean goes on, scaled.
        self._warm, self._start_pending = not self._start_pending, False
        # The change's scaling of the emission, found once: the warm start's and the carry's.
        scale = emission_scale(before[1], self.operator.emission()) if self._warm else None
        previous = self.iteration
        start = self.warm_start(previous.current, before, 1.0 if scale is None else scale) if self._warm else None
        self.iteration = self._new_iteration(scene, start)
        self._carried = None
        if scale is not None and self._carries(scene, changes, before):
            self.iteration.carry(previous, scale)
            self._carried = (weakref.ref(previous), weakref.ref(self.iteration), scale)
        self.watch.mark()

    def carried_scale(self, old: StochasticIteration) -> mi.Color3f | None:
        """``s`` where the primal iteration now goes on with ``old``'s steps
        scaled by ``s`` (the last change only scaled the light's sources:
        :meth:`_carries`), else None: what the gradient chain, in step
        with ``old``, carries its own mean by."""
        if self._carried is None or self._carried[0]() is not old or self._carried[1]() is not self.iteration:
            return None
        return self._carried[2]

    def _carries(self, scene, changes, before: tuple) -> bool:
        """Whether a change whose emission is the old one scaled (by ``s``
        per channel, area or delta emitters) scaled every source of the
        scene's light and left the reflectance as it was (no environment's
        light, which is no patch's emission; no medium; an iteration without
        a direct part). Then the fixed point is ``s`` times the old one
        (linearity) and the mean goes on scaled
        (:meth:`~si_mitsuba.transport.iteration.stochastic.StochasticIteration.carry`)
        instead of restarting: a lamp's radiance under optimisation keeps
        all its steps."""
        if changes - {EMISSION, DELTA} or scene.environment() is not None or self.volume is not None:
            return False
        if len(self.iteration.accumulators) > 1:
            return False
        return bool(np.array_equal(np.asarray(before[0]), np.asarray(self.atlas.rho)))

    def materials(self) -> tuple:
        """``(rho, emission)`` of the patches now (the atlas's ``rho`` and the
        operator's emission): what an iterate is of, for :meth:`warm_start`."""
        return self.atlas.rho, self.operator.emission()

    def warm_start(self, current: mi.Color3f, before: tuple, scale=None) -> mi.Color3f:
        """``current``, an iterate of the patches' materials ``before``
        (:meth:`materials`), carried to the materials now
        (:func:`~si_mitsuba.transport.iteration.start.rescaled_start`, with
        the change's emission ``scale`` where the caller found it)."""
        return rescaled_start(current, *before, *self.materials(), scale)

    def _begin_optimisation(self, scene) -> bool:
        """Where a parameter has got gradients since the build (and the user
        left a value of the optimisation pace unset), resolve the settings by
        the pace; rebuild the transport when its patches or lines change
        (returns True then). Once an optimisation's, a solve stays one."""
        if self.optimisation is not None or not self.requested.leaves_unset:
            return False
        pace = OptimisationPace.of(scene)
        if pace is None:
            return False
        settings = self.requested.resolved(pace)
        rebuild = (settings.patches, settings.line_budget) != (self.settings.patches, self.settings.line_budget)
        self.optimisation, self.settings = pace, settings
        if rebuild:
            self.settings.check_scene(scene)
            self._build(scene)
        return rebuild

    # ------------------------------------------------------------ the iteration
    def render_steps(self, view, spp: int = 0) -> int:
        """The steps a render through ``view`` at ``spp`` samples per pixel
        (0: its sampler's) takes first: the ``render_steps`` setting (unset:
        1, or in an optimisation the pace's for the render's film and
        ``spp``: :class:`~si_mitsuba.transport.gradients.pace.OptimisationPace`,
        whatever the number of views),
        except for a view not yet rendered in the current round, which
        shares that round's steps. A round begins with the first render
        after a change of the parameters, a reset, or a render of a view the
        round has already shown: so a loop over ``mi.render(scene, params,
        sensor=k)`` for K views of one optimiser iteration takes the steps
        of one render, and a loop rendering one sensor takes them every
        render. ``view``: a Sensor, or the hashable key of a view without a
        camera (a surface objective's: ``lines.view_key``)."""
        key = view_key(view)
        if self._round is not None and key not in self._round:
            self._round.add(key)
            return 0
        self._end_round()
        self._round, self.rounds = {key}, self.rounds + 1
        if self.gradients is not None:  # the last round's materials and their kept edges go (a view without a pass)
            self.gradients.drop_round_materials()
        steps = self.settings.render_steps
        if steps is None:  # the optimisation pace (resolved settings leave it unset only then)
            if isinstance(view, mi.Sensor):
                pixels = int(view.film().crop_size()[0]) * int(view.film().crop_size()[1])
                # this view's camera samples: the round's other views share the steps (pace.py, "Views")
                samples = int(spp) if spp else int(view.sampler().sample_count())
                pace, budget = self.optimisation, self.settings.line_budget
                steps = pace.render_steps(pixels, samples, budget)
            else:
                steps = SURFACE_STEPS
        self._round_steps = steps
        return steps

    @property
    def adjoint_steps(self) -> int:
        """The steps of one derivative pass: the ``adjoint_steps`` setting
        (unset: 16, or in an optimisation the pace's for the current round's
        primal steps)."""
        if self.settings.adjoint_steps is not None:
            return self.settings.adjoint_steps
        return self.optimisation.adjoint_steps(self._round_steps)

    def _end_round(self) -> None:
        """Close the current round."""
        self._round = None

    @property
    def round_size(self) -> int:
        """The views rendered in the current round (1 before any render)."""
        return 1 if self._round is None else len(self._round)

    def step(self, count: int) -> None:
        """``count`` steps of the iteration (the scene bound by the caller),
        with AD suspended: the iteration is never differentiated (the
        gradients solve the adjoint, 5.13), and a BSDF or emitter call in its
        walks would otherwise record any other live scene's parameters that
        have gradients enabled (a virtual call traces every registered
        instance), leaving AD nodes of the walk's symbolic loop behind."""
        with dr.suspend_grad():
            self.iteration.step(self.operator, self.sampler, count)

    def reset(self, scene: mi.Scene | None) -> None:
        """Back to ``L_0`` of the scene as it is now, the sampler reseeded.
        Without the scene (a scene's own integrator between calls) the
        iteration goes back to its own start now, and where that was a warm
        start the next call makes the start setting's ``L_0`` of the scene
        as it is then."""
        self.sampler.seed(0, 1)
        self._round = None
        if self.gradients is not None:
            self.gradients.reset()
        if scene is None:
            self.iteration.reset()
            self._start_pending = self._warm
        else:
            self.follow_changes(scene)
            self.iteration, self._warm = self._new_iteration(scene), False
        if isinstance(self.operator, ControlVariate):  # its escape rays' stream and its sums restart
            self.operator.restart()
        self.sampler.seed(0, 1)

    def make_iteration(self, start=None) -> StochasticIteration:
        """A new iteration of the surfaces (no direct part) with the ``start``
        and ``burn_in`` settings, from ``start`` (``mi.Color3f`` over the
        patches) when given: the gradient chain's."""
        return self._new_iteration(self.link.scene, start, direct=False)

    def _new_iteration(self, scene, start=None, direct=True) -> StochasticIteration:
        """The iteration from the start and burn-in settings: the ambient
        start on the patches of a scene without a medium, the coarse start
        with one (:meth:`_media_start`); the auto rule
        weighs the patches by area and leaves the voxels out. ``start``: a
        given ``L_0`` instead (the warm start of a change of materials).
        The direct part is kept where the display reads it, unless
        ``direct`` is False (the gradient chain, whose mean no display reads)."""
        s, count = self.settings, int(self.atlas.count)
        emission = self.operator.emission()
        surfaces_only = self.volume is None
        if start is None and surfaces_only:
            start = start_radiance(s.start, scene, self.atlas, emission)
        elif start is None:
            start = self._media_start(emission)
        weights = None
        if s.burn_in == "auto":
            weights = np.zeros(dr.width(emission))
            weights[:count] = np.asarray(self.atlas.area64, np.float64)
        # The direct part only where the display reads it (the integrator pays only for what it uses).
        keep_direct = direct and surfaces_only and self.named_display.needs_direct
        return StochasticIteration(
            emission, s.burn_in, start=start, weights=weights, direct=self.atlas.emission_area if keep_direct else None
        )

    def _media_start(self, emission: mi.Color3f) -> mi.Color3f:
        """``L_0`` with a medium: for ``start = "ambient"`` the coarse start
        (:func:`~si_mitsuba.transport.iteration.start.coarse_start`; the
        ambient model has no medium term), made once per operator (a reset
        reuses it: it depends on the scene and the settings alone), else
        ``Le``."""
        if self.settings.start != "ambient":
            return emission
        if self._coarse is None or self._coarse[0] is not self.operator:
            self._coarse = (self.operator, coarse_start(self.operator, emission))
        return self._coarse[1]

    # ------------------------------------------------------------ what is read
    def radiance(self, scene, ray, sampler, active) -> mi.Color3f:
        """The display's radiance along camera rays from the current estimate."""
        values = self.iteration.estimate32(self.display.reads)
        L, _ = self.display.radiance(scene, self.atlas, values, ray, active, sampler)
        return L

    @property
    def pace(self) -> dict | None:
        """``{"lines": N, "directions": D}`` of the bundles a step casts, or
        None for an operator that casts none of the pace rule's."""
        bundles = self.operator.bundles
        return None if bundles is None else {"lines": int(bundles.lines), "directions": int(bundles.directions)}

    def patch_radiance(self) -> np.ndarray:
        return self.iteration.mean_numpy()[: self.atlas.count]

    def voxel_radiance(self, per_bin: bool = False) -> np.ndarray:
        values = self.iteration.mean_numpy()[self.atlas.count :]
        if self.volume is None:
            return values.reshape(0, 1, 3) if per_bin else values
        phase = self.volume.phase
        values = values.reshape(self.volume.count, phase.count, 3)
        if per_bin:
            return values
        return np.einsum("vkc,k->vc", values, phase.solid_angle / (4 * np.pi))

    # ------------------------------------------------------------ gradients
    def gradients_for(self, scene: mi.Scene):
        """The adjoint and tangent iterations (``si_mitsuba.transport.gradients.adjoint``)
        after the checks of what can be differentiated; made once per atlas."""
        from .gradients.adjoint import Gradients, check_gradients

        if not self.named_display.differentiable:
            raise ParameterError(
                f"stochastic_iteration: parameter 'display' ({self.settings.display!r}) is not differentiable "
                "(its interpolation and the direct part have no adjoint); use display 'nee' for gradients"
            )
        check_gradients(scene, self.settings)
        if self.volume is not None:
            raise TransportError("stochastic_iteration: gradients of a scene with a medium are not supported")
        if self.gradients is None:
            self.gradients = Gradients(self)
        return self.gradients
