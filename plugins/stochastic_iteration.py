"""The ``stochastic_iteration`` integrator plugin: a thin Mitsuba adapter over
:class:`~si_mitsuba.transport.solve.Solve` (docs/design.md section 5.11)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from si_mitsuba.checks import check_int
from si_mitsuba.errors import ParameterError
from si_mitsuba.transport.iteration.stochastic import StochasticIteration
from si_mitsuba.transport.lines import SceneLink
from si_mitsuba.transport.operators.build import values_per_step
from si_mitsuba.transport.settings import FIELDS, IntegratorSettings
from si_mitsuba.transport.solve import Solve


class StochasticIterationIntegrator(mi.SamplingIntegrator):
    r"""
    Stochastic iteration (:monosp:`stochastic_iteration`)
    -----------------------------------------------------

    Solves light transport on patches by iterating a *random* transport
    operator, ``L_m = Le + T*_m L_{m-1}``, and averaging the iterates in
    float64 (the paper's section IV; docs/design.md section 5). **One**
    ``mi.render`` call takes **one** step (``render_steps``), then renders
    the current mean through the sensor. The nested ``<sampler>`` drives the
    transport alone; the sensor's sampler drives the pixels.

    .. pluginparameters::

     * - strategy
       - |string|
       - ``directions`` (random parallel line bundles), ``shooting``
         (radiance-proportional shooting) or ``combined`` (a step shoots with
         probability ``shooting_probability``); design 5.4-5.6. (Default: ``directions``)
     * - shooting_probability, bound
       - |float|
       - ``combined``: the chance that a step shoots (0.5); ``shooting``: the
         clamp ``r^2 >= bound (A_i + A_j) / 2`` of the form factor (0.01).
     * - lines
       - |int|
       - ``N``: each bundle is ``N x N`` lines over the bounding sphere.
         (Default: the pace rule, design 5.4; the resolved value is ``integrator.pace``)
     * - patches
       - |int|
       - The patch budget for the whole scene. (Default: 16384; with gradients enabled the optimisation
         pace, design 5.13)
     * - offset
       - |string|
       - A bundle's grid offset: ``jitter`` (unbiased) or ``fixed`` (the paper's). (Default: ``jitter``)
     * - directions
       - |int|
       - ``D`` bundles per step. (Default: the pace rule fills ``line_budget``; 6 with ``lines`` given)
     * - line_budget
       - |int|
       - Lines per step the pace rule fills. (Default: 6 x 256^2; with gradients enabled the optimisation pace)
     * - media_directions, media_resolution, media_phase_bins
       - |int|
       - A medium's axes per step (128), voxels along its longest axis (the
         grid's own, else 16), HG bins ``6 n^2`` (4); design 5.9.
     * - start
       - |string|
       - ``L_0``: ``ambient`` (near the answer) or ``emission`` (the paper's); design 5.8. (Default: ``ambient``)
     * - burn_in
       - |int| or |string|
       - Iterates left out of the mean, or ``auto`` (the run decides, at most
         one restart); design 5.8. (Default: ``auto``)
     * - display
       - |string|
       - The image: ``nee``, ``patch``, ``gather`` or ``smooth``; design 5.10. (Default: ``nee``)
     * - gather
       - |bool|
       - The old switch: |true| is ``display="gather"``, |false| ``"patch"``.
     * - diffuse_approximation
       - |bool|
       - Take non-diffuse BSDFs by their diffuse reflectance (the paper's setting). (Default: |false|)
     * - render_steps
       - |int|
       - Steps one ``mi.render`` takes before its image (0: none). (Default: 1; with gradients enabled the
         optimisation pace's, by the film and ``spp``)
     * - adjoint_steps
       - |int|
       - Steps of the adjoint or tangent iteration per derivative pass; design 5.13. (Default: 16; with
         gradients enabled half the round's render steps)
     * - control
       - |string|
       - The control variate of ``directions`` (unbiased; design 5.4.1): ``optimal`` (a per-patch weight
         learned from the earlier steps), ``mean`` (the area-mean radiance), ``none``, or ``auto``: ``optimal``
         with strategy ``directions`` in a scene without a medium or delta surfaces, else ``none``.
         (Default: ``auto``)
     * - emitter_shot
       - |bool| or |string|
       - The first shot of area lights: the lamps' light carried by shadow rays from every patch every step
         instead of by the lines (unbiased; design 5.4.2; ``directions`` without a control variate, delta
         surfaces or media). ``auto``: on where it applies (and the scene has lamps), else off; |true| or
         |false|: the user's choice. (Default: ``auto``)
     * - (nested sampler)
       - |sampler|
       - The transport's sequence, seeded once. (Default: ``pcg32``, else ``independent``)

    Scene parameters are live (design 5.12) and the image is differentiable
    in diffuse reflectance and area-emitter radiance, delta and glossy surfaces in the scene or not
    (design 5.13). The
    Python API (``step``, ``render_mean``, ``patch_radiance``, ``reset``,
    ...) is in design 5.11.
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        # Without a nested sampler the default is made on first use (loading a plugin
        # inside the scene parser corrupts the parse); seeding waits for first use too.
        self._settings, self._sampler = IntegratorSettings.parse(props)
        self._seeded = False
        self._solve: Solve | None = None
        self._rendering = False

    # ------------------------------------------------------------ settings
    @property
    def settings(self) -> IntegratorSettings:
        """The frozen settings; each is also an attribute (``integrator.lines``)."""
        return self._settings

    @settings.setter
    def settings(self, settings: IntegratorSettings) -> None:
        if not isinstance(settings, IntegratorSettings):
            raise ParameterError(
                f"stochastic_iteration: settings must be an IntegratorSettings, got {type(settings).__name__}"
            )
        changed = [f for f in FIELDS if getattr(settings, f) != getattr(self._settings, f)]
        if changed and self._solve is not None:
            self._refuse_change(changed, settings)
        self._settings = settings

    def _refuse_change(self, names, settings=None) -> None:
        name = names[0]
        wanted = f" with {name}={getattr(settings, name)!r}" if settings is not None else ""
        raise ParameterError(
            f"stochastic_iteration: setting {name!r} cannot change after the first step "
            f"(the atlas, operator and iterate are built with {name}={getattr(self._settings, name)!r}); "
            f"make a new integrator{wanted} instead"
        )

    # ------------------------------------------------------------ what the solve holds
    @property
    def transport_sampler(self) -> mi.Sampler:
        """The transport's sampler (seeded once, with one lane)."""
        if self._sampler is None:
            self._sampler = _default_sampler()
        if not self._seeded:
            self._sampler.seed(0, 1)
            self._seeded = True
        return self._sampler

    solve = property(lambda self: self._solve, doc="The :class:`Solve` of the scene prepared for, or None.")
    atlas = property(lambda self: _part(self._solve, "atlas"), doc="The patch atlas, or None.")
    volume = property(lambda self: _part(self._solve, "volume"), doc="A medium's volume elements, or None.")
    operator = property(lambda self: _part(self._solve, "operator"), doc="The random transport operator, or None.")
    iteration = property(lambda self: _part(self._solve, "iteration"), doc="The StochasticIteration, or None.")
    gradients = property(lambda self: _part(self._solve, "gradients"), doc="The Gradients once a pass ran, or None.")
    pace = property(lambda self: _part(self._solve, "pace"), doc='{"lines": N, "directions": D}, or None.')

    @property
    def scene(self):
        """The scene prepared for (None before one, or for a scene that holds this
        integrator: it is held only during calls, design 5.11)."""
        return None if self._solve is None else self._solve.link.held_scene

    def prepared_for(self, scene: mi.Scene) -> bool:
        """Whether the solve belongs to ``scene``."""
        return self._solve is not None and self._solve.is_for(scene)

    @property
    def iterations(self) -> int:
        return 0 if self._solve is None else self._solve.iteration.iterations

    @property
    def values_per_step(self):
        """Sampler values one step takes (``combined``: the most)."""
        # The operator once there is one (a medium's decides), else the settings' bound.
        return values_per_step(self._settings) if self._solve is None else self._solve.operator.values_per_step

    # ------------------------------------------------------------ Python API
    def prepare(self, scene: mi.Scene) -> None:
        """Build the solve for ``scene`` unless it belongs to it (then follow its changes)."""
        if self.prepared_for(scene):
            with self._solve.bound(scene):
                self._solve.follow_changes(scene)
            return
        # Owned: the scene holds this integrator, and the solve must not hold the scene.
        self._solve = Solve(self._settings, self.transport_sampler, scene, owned=scene.integrator() is self)

    def in_scene(self, scene: mi.Scene):
        """``with integrator.in_scene(scene):`` the scene held for direct use of the operator."""
        self.prepare(scene)
        return self._solve.bound(scene)

    def step(self, scene: mi.Scene, count: int = 1) -> None:
        """``count`` steps (an integer >= 0) on ``scene`` without an image."""
        count = check_int(count, "stochastic_iteration: step count", 0)
        with self.in_scene(scene):
            self._solve.step(count)

    def reset(self, scene: mi.Scene | None = None) -> None:
        """Back to ``L_0`` of the scene as it is now, the sampler reseeded."""
        self.transport_sampler.seed(0, 1)
        if self._solve is None:
            return
        scene = self.scene if scene is None else scene
        if scene is None:  # a scene's own integrator: the solve finishes at the next call (Solve.reset)
            self._solve.reset(None)
            return
        with self.in_scene(scene):
            self._solve.reset(scene)

    def make_iteration(self, start=None) -> StochasticIteration:
        """A new iteration of the prepared scene from ``start`` (the gradient chain's)."""
        return self._require("make_iteration()").make_iteration(start)

    def patch_radiance(self) -> np.ndarray:
        """The mean radiance of every patch, numpy ``(P, 3)`` float64."""
        return self._require("patch_radiance()").patch_radiance()

    def voxel_radiance(self, per_bin: bool = False) -> np.ndarray:
        """A medium's voxels' mean radiance, ``(V, 3)`` (``per_bin``: ``(V, K, 3)``)."""
        return self._require("voxel_radiance()").voxel_radiance(per_bin)

    def patch_areas(self) -> np.ndarray:
        """The area of every patch, numpy ``(P,)`` float64."""
        return np.asarray(self._require("patch_areas()").atlas.area64, dtype=np.float64)

    def render_mean(self, scene: mi.Scene, sensor=0, seed: int = 0, spp: int = 0) -> mi.TensorXf:
        """The image of the current mean through ``sensor``, without a step."""
        with self.in_scene(scene):
            return self._image(scene, sensor, seed, spp, True, True)

    # ------------------------------------------------------------ Mitsuba API
    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        if self._rendering:  # the base class's render dispatches back to this override once
            return super().render(scene, sensor, seed, spp, develop, evaluate)
        with self.in_scene(scene):  # the views of one round share its steps (Solve.render_steps)
            self._solve.step(self._solve.render_steps(SceneLink.sensor(scene, sensor), spp))
            return self._image(scene, sensor, seed, spp, develop, evaluate)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0) -> None:
        with self._bound_for_gradients(scene):
            self._solve.gradients_for(scene).backward(self, scene, grad_in, sensor, seed, spp)

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        with self._bound_for_gradients(scene):
            return self._solve.gradients_for(scene).forward(self, scene, sensor, seed, spp)

    def sample(self, scene, sampler, ray, medium=None, active=True):
        return mi.Spectrum(self._solve.radiance(scene, ray, sampler, mi.Bool(active))), mi.Bool(active), []

    def traverse(self, callback) -> None:
        # The settings, read-only (fixed once built for a scene); None (a default) is listed as
        # "default": mi.render(scene, params) turns the parameters into a Dr.Jit tree, which cannot hold None.
        for name in FIELDS:
            value = getattr(self._settings, name)
            callback.put(
                name, "default" if value is None else value, mi.ParamFlags.NonDifferentiable | mi.ParamFlags.ReadOnly
            )

    def parameters_changed(self, keys=()) -> None:
        settings = [k for k in keys if k in FIELDS]
        if settings and self._solve is not None:
            self._refuse_change(settings)

    def to_string(self):
        pace = self.pace
        pace = "" if pace is None else f", pace={pace['lines']}^2 x {pace['directions']}"
        return f"StochasticIterationIntegrator[{self._settings.describe()}{pace}, iterations={self.iterations}]"

    # ------------------------------------------------------------ internals
    def _bound_for_gradients(self, scene):
        """:meth:`in_scene`, the solve prepared with gradients suspended (a derivative pass runs outside them)."""
        with dr.suspend_grad():
            self.prepare(scene)
        return self._solve.bound(scene)

    def _image(self, scene, sensor, seed, spp, develop, evaluate):
        self._rendering = True
        try:
            return super().render(scene, sensor, seed, spp, develop, evaluate)
        finally:
            self._rendering = False

    def _require(self, what: str) -> Solve:
        if self._solve is None:
            raise RuntimeError(
                f"stochastic_iteration: {what} needs a scene first "
                "(call mi.render, step(scene), render_mean(scene) or prepare(scene))"
            )
        return self._solve


def _part(solve, name: str):
    return None if solve is None else getattr(solve, name)


def _setting(name: str) -> property:
    """``integrator.<name>``: the setting; assigning replaces the settings
    (validated) before the first step, and is refused after."""

    def get(self):
        return getattr(self._settings, name)

    def set(self, value):
        self.settings = self._settings.replace(**{name: value})

    return property(get, set, doc=f"The setting {name!r} (see the parameter table).")


for _name in FIELDS:
    setattr(StochasticIterationIntegrator, _name, _setting(_name))
del _name


def _default_sampler() -> mi.Sampler:
    try:
        return mi.load_dict({"type": "pcg32"})
    except RuntimeError:  # si-mitsuba's samplers are not registered
        return mi.load_dict({"type": "independent"})


mi.register_integrator("stochastic_iteration", lambda props: StochasticIterationIntegrator(props))
