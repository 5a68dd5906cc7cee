"""The ``stochastic_iteration`` integrator plugin (docs/design.md section 5)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from si_mitsuba.checks import check_int
from si_mitsuba.errors import ParameterError, TransportError
from si_mitsuba.transport.adjoint import Gradients, check_gradients
from si_mitsuba.transport.atlas_build import layers_unchanged, refresh_materials
from si_mitsuba.transport.directions import values_per_step
from si_mitsuba.transport.display import SEPARATE_DIRECT, surface_radiance
from si_mitsuba.transport.iteration import StochasticIteration
from si_mitsuba.transport.live import DELTA, GEOMETRY, MEDIA, SceneWatch
from si_mitsuba.transport.media import view_radiance
from si_mitsuba.transport.settings import FIELDS, IntegratorSettings
from si_mitsuba.transport.shooting import Shooting
from si_mitsuba.transport.start import start_radiance
from si_mitsuba.transport.strategies import make_transport, operator_for
from si_mitsuba.transport.volume import scene_media


class StochasticIterationIntegrator(mi.SamplingIntegrator):
    r"""
    Stochastic iteration (:monosp:`stochastic_iteration`)
    -----------------------------------------------------

    Solves diffuse light transport on patches by iterating a *random*
    transport operator, ``L_m = Le + T*_m L_{m-1}`` from ``L_0 = Le``, and
    averaging the iterates in float64 (Szirmay-Kalos, the paper's
    section IV). The operator is the random-directions one: per step
    ``directions`` bundles of ``lines x lines`` parallel lines along
    directions uniform on the sphere carry the radiance of every patch to
    the patch it sees (``si_mitsuba.transport.directions``). Its randomness
    comes from the nested ``<sampler>`` alone; the sensor's sampler drives
    pixel sampling of the image, so the display never consumes the studied
    sequence.

    **One** ``mi.render`` call takes **one** step (``render_steps``), then
    returns the image of the current mean through the sensor (``display``):
    by default direct light at each camera hit by next-event estimation and
    indirect light from one BSDF sample that reads the patch solution.

    What it leaves out: non-diffuse reflection (refused by the atlas, or
    replaced by the BSDF's diffuse reflectance with
    ``diffuse_approximation``), media other than one homogeneous or
    heterogeneous medium with an isotropic or Henyey-Greenstein phase
    function (``si_mitsuba.transport.media``), a sensor in a medium that
    no shape carries (refused: the view would ignore it), and variation of
    radiance within a patch (the solution is piecewise constant; the ``nee``
    display computes direct light per visible point and reads the patches
    for indirect light only). Point,
    spot and directional emitters enter as first-shot emission of the
    patches (the atlas computes their direct light once) and, in a scene
    with a medium, of the voxels, by shadow rays through the medium. The
    iterates of a stiff scene (albedo near 1, closed) swing by large factors, and
    the mean's start-up bias decays only like ``|L_0 - L| / (M (1 - rho))``
    after ``M`` steps: the default ``start`` (``ambient``) begins near the
    answer, and ``burn_in = auto`` leaves a transient out when the run sees one.

    .. pluginparameters::

     * - strategy
       - |string|
       - The random transport operator: ``directions`` (random parallel
         line bundles; independent between steps), ``shooting``
         (radiance-proportional shooting from one point of one patch, chosen
         from the current iterate, so successive operators are *not*
         independent: ``si_mitsuba.transport.shooting``) or ``combined`` (a
         step shoots with probability ``shooting_probability``, else casts
         bundles: ``si_mitsuba.transport.combined``). All three have the same
         expected operator and converge to the same solution. Use
         ``directions``: in a stiff closed scene shooting's estimates are
         heavy-tailed (the mean can be off by large factors between seeds),
         and ``shooting`` and ``combined`` warn (``StiffnessWarning``) when
         the scene's estimated contraction exceeds 0.95.
         (Default: ``directions``)
     * - shooting_probability
       - |float|
       - ``combined`` only: the chance that a step shoots, in [0, 1].
         (Default: 0.5)
     * - bound
       - |float|
       - ``shooting`` and ``combined``: the clamp of the point-to-point
         form factor's singularity, ``r^2 >= bound * (A_i + A_j) / 2``, a
         number > 0. It only removes energy, more the larger it is
         (``si_mitsuba.transport.shooting``). (Default: 0.01)
     * - lines
       - |int|
       - ``N``: each bundle is ``N x N`` lines over the scene's bounding
         sphere. (Default: the pace rule, ``si_mitsuba.transport.directions.pace``:
         ``ceil(d / h)`` in [48, 1024], ``d`` the bounding sphere's
         diameter, ``h`` the square root of the median patch area: the line
         spacing is about a patch edge; the resolved value is
         ``integrator.pace``)
     * - patches
       - |int|
       - The patch budget for the whole scene (the atlas spreads it by area).
         (Default: 16384)
     * - offset
       - |string|
       - Grid offset of a bundle: ``jitter`` (two more sampler values per
         step; unbiased) or ``fixed`` (cell centres: the paper's 2D
         randomization point; biased by the grid). (Default: ``jitter``)
     * - directions
       - |int|
       - ``D`` bundles per step: 1 takes a uniform direction from two sampler
         values (the paper); ``D > 1`` rotates a fixed well-spread set of
         ``D`` axes by one random rotation (three values). (Default: with
         ``lines`` from the pace rule, ``max(1, round(line_budget /
         lines^2))``; with ``lines`` given, 6)
     * - line_budget
       - |int|
       - The lines per step that the pace rule fills with bundles where
         ``directions`` is not given. (Default: 393216 = 6 x 256^2)
     * - media_directions
       - |int|
       - Scenes with a medium: ``D`` axes per step along which light moves
         between the volume elements (voxels) and the patches (the paper
         uses 128; ``si_mitsuba.transport.media``). (Default: 128)
     * - media_resolution
       - |int|
       - Scenes with a medium: voxels along the longest axis of the
         medium's box. (Default: the ``gridvolume``'s own resolution, else 16)
     * - media_phase_bins
       - |int|
       - Scenes with a Henyey-Greenstein medium: ``n``, each voxel keeps the
         light it scatters in ``6 n^2`` direction bins (a cube map;
         ``si_mitsuba.transport.phase``). Memory grows as ``n^2``, time as
         ``n^4``. (Default: 4, 96 bins)
     * - start
       - |string|
       - ``L_0``: ``ambient`` (each patch ``Le + rho (1 - e) a``: ``e`` its
         fraction of cosine-distributed rays that hit no patch, estimated at
         prepare time with 16 rays per patch from a PCG32 of a fixed
         internal seed, never the transport's sampler; ``a`` the mean-field
         ambient radiance ``sum A (1-e) Le / sum A (1-e) (1 - rho (1-e))``,
         per channel: the classical radiosity ambient term in a closed scene,
         exact for a closed furnace, about 0 where most light escapes;
         ``si_mitsuba.transport.start``) or ``emission`` (``L_0 = Le``, the
         paper). The fixed point is the same; a start nearer it shrinks the
         start-up bias. A scene with a medium starts from ``Le``.
         (Default: ``ambient``)
     * - burn_in
       - |int| or |string|
       - Iterates left out of the mean: an integer >= 0, or ``auto``
         (``<string name="burn_in" value="auto"/>``): the run decides from
         the area-weighted mean of each iterate (one reduction per step,
         read on the host only at steps 64, 128, 256, ...). At each such
         step ``n`` it fits ``s_m = c + phi s_(m-1)`` to that series by least
         squares; it waits while ``phi`` is not in (-1, 1) or ``n/2 < 4 / (1 -
         phi)``; then, once for good, it keeps every iterate when the first
         one lies within 4 stationary standard deviations of the fitted
         answer ``c / (1 - phi)``, else restarts the mean at ``n/2`` (keeping
         the iterates after it) when the predicted mean squared error
         (start-up bias squared plus variance) of the second half is lower
         than that of all ``n``. At most one restart; a run started at its
         answer never restarts (``si_mitsuba.transport.burn_in``).
         ``start="emission"`` with ``burn_in=0`` is the paper's iteration.
         (Default: ``auto``)
     * - display
       - |string|
       - The image of the solution (``si_mitsuba.transport.display``): ``nee``
         (the first vertex of a path tracer: direct light from every
         emitter by next-event estimation with multiple importance sampling
         against BSDF sampling, as ``path`` does, and indirect light from
         one BSDF sample reading the solution less the emission of the patch
         it meets), ``patch`` (each hit shows its patch's mean) or
         ``gather`` (one cosine bounce of final gather reading the solution)
         or ``smooth`` (direct light by next-event estimation without MIS,
         and the patches' own indirect light interpolated smoothly between
         neighbouring patches, as radiosity systems show a solution; the
         iteration then keeps the direct part of the mean apart, one more
         float64 accumulator carried along the same lines; strategy
         ``directions`` only, no medium, no gradients).
         ``nee``, ``gather`` and ``smooth`` draw from the sensor's sampler.
         (Default: ``nee``)
     * - gather
       - |bool|
       - The old display switch, an alias: |true| is ``display="gather"``,
         |false| ``display="patch"``; refused beside a different ``display``.
     * - diffuse_approximation
       - |bool|
       - Treat non-diffuse BSDFs by their diffuse reflectance instead of
         refusing them. (Default: |false|)
     * - render_steps
       - |int|
       - Steps one ``mi.render`` call takes before its image, an integer
         >= 0 (0: the image of the current mean). (Default: 1)
     * - adjoint_steps
       - |int|
       - Gradients (``mi.render`` with ``params``, ``dr.backward`` or
         ``dr.forward``): steps of the adjoint (reverse mode) or tangent
         (forward mode) iteration per derivative pass, an integer >= 1
         (``si_mitsuba.transport.adjoint``). (Default: 16)
     * - (nested sampler)
       - |sampler|
       - The transport's sequence; seeded once (``seed(0, 1)``, one lane)
         and advanced after each step. (Default: ``pcg32`` of si-mitsuba,
         or Mitsuba's ``independent`` where that is absent)

    Sampler values per step, strategy ``directions``: 4 (``directions`` 1,
    ``jitter``), 2 (1, ``fixed``), 5 (``D > 1``, ``jitter``: the default), 3
    (``D > 1``, ``fixed``); ``shooting``: 4 (the shooter patch, the point on
    it, a seed for the receivers' points); ``combined``: one more for the
    choice, then the chosen operator's. ``values_per_step`` on the object
    says it.

    Live scene parameters (``si_mitsuba.transport.live``): before each step
    the integrator compares a fingerprint of ``mi.traverse(scene)`` with the
    one its transport was built from. A change of reflectance or emission
    (uniform or textured; a point, spot or directional emitter's intensity
    enters again through the first shot) is evaluated on the same patches,
    and the mean restarts from the current iterate (a warm start: the new
    mean's start-up bias is that of a start at the old solution,
    ``|L_old - L_new| / (M (1 - rho))`` after ``M`` steps, small for a small
    change); a change of geometry or of a medium rebuilds the transport as
    for a new scene (the transport sampler reseeded). ``reset()`` starts
    from the ``start`` setting's ``L_0`` of the scene as it is.

    Gradients (``si_mitsuba.transport.adjoint``): ``mi.render(scene, params)``
    differentiates the image with respect to diffuse reflectance (uniform,
    and bitmap texels through each patch's average) and area-emitter
    radiance, in reverse (``render_backward``) and forward
    (``render_forward``) mode: the derivative of the fixed point ``L = Le +
    T(rho) L``, its adjoint ``mu = g + T^T mu`` solved by ``adjoint_steps``
    steps of stochastic iteration along the transposed line bundles, on the
    transport's sampler, warm-started from the previous call's iterate. The
    derivative pass reads a second primal chain, independent of the one
    that made the image (its own sampler, stepped as many steps as the
    primal before each pass), so that a loss nonlinear in the image gets no
    bias from the two sharing one mean's noise. A
    parameter it cannot differentiate with gradients enabled (geometry, a
    non-diffuse BSDF's, a delta emitter's, a medium's, the sensor's) raises
    ``ParameterError`` naming it; strategies ``shooting`` and ``combined``
    and scenes with a medium raise ``TransportError``.

    The parameters are parsed and validated once, into the frozen
    ``settings`` (``si_mitsuba.transport.settings.IntegratorSettings``):
    integers are ``<integer>`` values (a float or boolean is refused),
    a boolean is a ``<boolean>`` or the string ``true`` or ``false``
    exactly (anything else is refused, naming the parameter), a string is
    one of its listed values. Sizes that would not fit in memory (a step's
    ``lines^2 x directions`` lines, the patch budget, and with the scene its
    triangles) are refused before anything is allocated. The settings are
    fixed from the first step on (also ``render_mean`` or ``prepare``):
    ``integrator.lines = 64`` changes them before it and raises after it;
    make a new integrator instead. ``mi.traverse`` lists them read-only.

    Python API on the integrator object: ``settings`` (the frozen
    settings; each also as an attribute, ``integrator.lines``),
    ``iterations`` (steps taken), ``patch_radiance()`` (numpy ``P x 3``,
    the mean), ``patch_areas()`` (numpy ``P``), ``step(scene, count=1)``
    (``count`` steps, an integer >= 0, without an image),
    ``render_mean(scene, sensor=0, seed=0, spp=0)`` (the image of the
    current mean, no step), ``reset()`` (back to ``L_0``, the
    transport sampler reseeded), ``prepare(scene)`` (build for ``scene``
    unless built for it already; the steps do it), ``scene`` (the scene it
    is prepared for, or None), ``atlas`` (the patch atlas), ``operator``
    (the random transport operator), ``iteration`` (the
    ``StochasticIteration``: iterate, float64 sum, ``state()`` and
    ``set_state()``), ``make_iteration(start=None)`` (a new one of the
    settings, from ``start`` if given), ``transport_sampler``, ``gradients`` (the adjoint and
    tangent iterations once a derivative pass ran, or None); in a scene with a medium also
    ``voxel_radiance(per_bin=False)`` (numpy ``V x 3``, or ``V x K x 3``
    per direction bin) and ``volume`` (the voxels: ``resolution``, ``lo``,
    ``cell``, ``phase``).

    .. tabs::

        .. code-tab:: xml

            <integrator type="stochastic_iteration">
                <integer name="lines" value="256"/>
                <integer name="patches" value="16384"/>
                <sampler type="halton"/>
            </integrator>

        .. code-tab:: python

            integrator = mi.load_dict({
                'type': 'stochastic_iteration',
                'lines': 256,
                'sampler': {'type': 'mt19937', 'seed': 7},
            })
            image = mi.render(scene, integrator=integrator)   # one step
            integrator.step(scene, count=99)                  # 99 more, no image
            image = integrator.render_mean(scene)             # the mean after 100
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self._settings = IntegratorSettings.from_properties(props)

        # The nested sampler arrives under a generated name (e.g. _arg_0).
        objects = [k for k in props.unqueried() if props.type(k) == mi.Properties.Type.Object]
        unknown = [k for k in props.unqueried() if k not in objects]
        if unknown:
            raise ParameterError(
                f"stochastic_iteration: unknown parameter(s) {', '.join(map(repr, unknown))} "
                "(see the plugin's parameter table)"
            )
        samplers = [props[k] for k in objects if isinstance(props[k], mi.Sampler)]
        if len(samplers) != len(objects) or len(samplers) > 1:
            raise ParameterError(
                "stochastic_iteration: the only nested object allowed is one <sampler> (the transport's)"
            )
        # Without a nested sampler the default is made on first use: loading
        # a plugin here, inside the scene parser, corrupts the parse. Seeding
        # waits for first use too.
        self._sampler = samplers[0] if samplers else None
        self._seeded = False

        self._scene = None
        self.atlas = None
        self.volume = None
        self._operator = None
        self._iteration = None
        self._watch = None
        self._grad = None
        self._rendering = False

    # ------------------------------------------------------------ settings
    @property
    def settings(self) -> IntegratorSettings:
        """The integrator's settings (frozen); each setting is also an
        attribute (``integrator.lines``)."""
        return self._settings

    @settings.setter
    def settings(self, settings: IntegratorSettings) -> None:
        if not isinstance(settings, IntegratorSettings):
            raise ParameterError(
                f"stochastic_iteration: settings must be an IntegratorSettings, got {type(settings).__name__}"
            )
        self._change_settings(settings)

    def _change_setting(self, name: str, value) -> None:
        self._change_settings(self._settings.replace(**{name: value}))

    def _change_settings(self, settings: IntegratorSettings) -> None:
        """Settings may change until the integrator is prepared for a scene
        (its first step); after that the atlas, operator and iterate are
        built with them, so a change is refused."""
        changed = [f for f in FIELDS if getattr(settings, f) != getattr(self._settings, f)]
        if changed and self._scene is not None:
            self._refuse_change(changed, settings)
        self._settings = settings

    def _refuse_change(self, names, settings=None) -> None:
        name = names[0]
        now = getattr(self._settings, name)
        wanted = f" with {name}={getattr(settings, name)!r}" if settings is not None else ""
        raise ParameterError(
            f"stochastic_iteration: setting {name!r} cannot change after the first step "
            f"(the atlas, operator and iterate are built with {name}={now!r}); "
            f"make a new integrator{wanted} instead"
        )

    # ------------------------------------------------------------ Python API
    @property
    def transport_sampler(self) -> mi.Sampler:
        """The transport's sampler (seeded once, with one lane)."""
        if self._sampler is None:
            self._sampler = _default_sampler()
        if not self._seeded:
            self._sampler.seed(0, 1)
            self._seeded = True
        return self._sampler

    @property
    def scene(self):
        """The scene the integrator is prepared for, or None."""
        return self._scene

    @property
    def iteration(self) -> StochasticIteration | None:
        """The iteration (iterate, float64 sum, step count) for :attr:`scene`, or None."""
        return self._iteration

    @property
    def gradients(self) -> Gradients | None:
        """The adjoint and tangent iterations (``si_mitsuba.transport.adjoint.Gradients``)
        once a derivative pass ran, or None."""
        return self._grad

    @property
    def operator(self):
        """The random transport operator for :attr:`scene`, or None."""
        return self._operator

    @property
    def iterations(self) -> int:
        return 0 if self._iteration is None else self._iteration.iterations

    @property
    def values_per_step(self):
        """Sampler values one step takes from the transport's sampler (the
        operator protocol's ``values_per_step``: for ``combined`` the most a
        step can take)."""
        if self._operator is not None:  # the scene decides (a medium's operator)
            return self._operator.values_per_step
        s = self._settings
        # Before the scene, directions chosen by the rule are not known: the most (D > 1).
        bundles = values_per_step(2 if s.directions is None else s.directions, s.offset)
        if s.strategy == "directions":
            return bundles
        if s.strategy == "shooting":
            return Shooting.values_per_step
        return 1 + max(bundles, Shooting.values_per_step)

    def step(self, scene: mi.Scene, count: int = 1) -> None:
        """Take ``count`` steps (an integer >= 0) of the iteration on ``scene`` without an image."""
        count = check_int(count, "stochastic_iteration: step count", 0)
        self.prepare(scene)
        self._iteration.step(self._operator, self.transport_sampler, count)

    def reset(self) -> None:
        """Back to ``L_0`` (the ``start`` setting's, of the scene's parameters
        as they are now) and no iterations; the transport sampler is
        reseeded, so the same steps follow again."""
        self.transport_sampler.seed(0, 1)
        if self._grad is not None:
            self._grad.reset()
        if self._iteration is not None:
            # The scene as it is now, from its own start (not a warm start's).
            self._follow_changes(self._scene)
            self._iteration = self._make_iteration(self._scene, self._operator.emission(), self.volume is None)
            self.transport_sampler.seed(0, 1)

    def make_iteration(self, start=None) -> StochasticIteration:
        """A new iteration of the prepared scene (without a medium) with the
        ``start`` and ``burn_in`` settings, from ``start`` (``mi.Color3f``
        over the patches) when given: the derivative passes' gradient chain
        (``si_mitsuba.transport.adjoint``)."""
        self._require_atlas("make_iteration()")
        return self._make_iteration(self._scene, self._operator.emission(), True, start, direct=False)

    def patch_radiance(self) -> np.ndarray:
        """The mean radiance of every patch, numpy ``(P, 3)`` float64 (before
        any kept iterate: the latest iterate, ``Le`` before the first step)."""
        self._require_atlas("patch_radiance()")
        return self._iteration.mean_numpy()[: self.atlas.count]

    def voxel_radiance(self, per_bin: bool = False) -> np.ndarray:
        """The mean radiance each volume element scatters, numpy float64:
        ``(V, 3)``, averaged over directions (by solid angle), or with
        ``per_bin`` ``(V, K, 3)`` per direction bin (``K = 1`` for isotropic
        media); empty for a scene without a medium."""
        self._require_atlas("voxel_radiance()")
        values = self._iteration.mean_numpy()[self.atlas.count :]
        if self.volume is None:
            return values.reshape(0, 1, 3) if per_bin else values
        phase = self.volume.phase
        values = values.reshape(self.volume.count, phase.count, 3)
        if per_bin:
            return values
        return np.einsum("vkc,k->vc", values, phase.solid_angle / (4 * np.pi))

    def patch_areas(self) -> np.ndarray:
        """The area of every patch, numpy ``(P,)`` float64."""
        self._require_atlas("patch_areas()")
        return np.asarray(self.atlas.area64, dtype=np.float64)

    def render_mean(self, scene: mi.Scene, sensor=0, seed: int = 0, spp: int = 0) -> mi.TensorXf:
        """The image of the current mean through ``sensor``, without a step."""
        self.prepare(scene)
        return self._image(scene, sensor, seed, spp, True, True)

    def prepare(self, scene: mi.Scene) -> None:
        """Build the atlas, operator and iteration for ``scene`` unless they
        belong to it already (the transport sampler is reseeded); from then
        on the settings are fixed."""
        if self._scene is scene:
            self._follow_changes(scene)
            return
        s = self._settings
        s.check_scene(scene)  # the atlas's size, before building it
        if s.display in SEPARATE_DIRECT and scene_media(scene)[0] is not None:
            raise ParameterError(
                f"stochastic_iteration: parameter 'display' ({s.display!r}) needs the direct part of the "
                "surface transport, which the media operator does not keep apart; use display 'nee' in a "
                "scene with a medium"
            )
        transport = make_transport(scene, s)
        self.atlas, self.volume, self._operator = transport.atlas, transport.volume, transport.operator
        self._iteration = self._make_iteration(scene, self._operator.emission(), transport.volume is None)
        self.transport_sampler.seed(0, 1)
        self._watch = SceneWatch(scene)
        self._scene = scene

    def _follow_changes(self, scene) -> None:
        """Live parameters (``si_mitsuba.transport.live``): a change of
        reflectance or emission re-evaluates them on the same patches and
        restarts the mean from the current iterate (a warm start); any other
        change (geometry, a medium, a layer that was left out as black)
        rebuilds the transport as for a new scene."""
        changes = self._watch.changes()
        if not changes:
            return
        if self.volume is not None or changes & {GEOMETRY, MEDIA} or not layers_unchanged(scene, self.atlas):
            self._scene = None
            self.prepare(scene)
            return
        refresh_materials(scene, self.atlas, first_shot=True, delta_changed=DELTA in changes)
        self._operator = operator_for(scene, self.atlas, self._settings)
        self._iteration = self._make_iteration(scene, self._operator.emission(), True, self._iteration.current)
        self._watch.mark()

    def _make_iteration(self, scene, emission, surfaces_only: bool, start=None, direct=True) -> StochasticIteration:
        """The iteration from the start and burn-in settings: the ambient
        start on the patches of a scene without a medium (with a medium,
        ``L_0 = Le``: the ambient model has no medium term); the auto rule
        weighs the patches by area and leaves the voxels out. ``start``: a
        given ``L_0`` instead (the warm start of a change of materials).
        With a display that reads it (``smooth``) the iteration keeps the
        direct part apart, unless ``direct`` is False (the gradient chain,
        whose mean no display reads)."""
        s, count = self._settings, int(self.atlas.count)
        if start is None:
            start = start_radiance(s.start if surfaces_only else "emission", scene, self.atlas, emission)
        weights = None
        if s.burn_in == "auto":
            weights = np.zeros(dr.width(emission))
            weights[:count] = np.asarray(self.atlas.area64, np.float64)
        # The direct part only where the display reads it (the integrator pays only for what it uses).
        direct = self.atlas.emission_area if direct and s.display in SEPARATE_DIRECT and surfaces_only else None
        return StochasticIteration(emission, s.burn_in, start=start, weights=weights, direct=direct)

    # ------------------------------------------------------------ Mitsuba API
    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        # The base class's render dispatches back to this override once.
        if self._rendering:
            return super().render(scene, sensor, seed, spp, develop, evaluate)
        self.step(scene, self._settings.render_steps)
        return self._image(scene, sensor, seed, spp, develop, evaluate)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0) -> None:
        self._gradients(scene).backward(scene, grad_in, sensor, seed, spp)

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        return self._gradients(scene).forward(scene, sensor, seed, spp)

    def sample(self, scene, sampler, ray, medium=None, active=True):
        if self.volume is not None:
            return (
                mi.Spectrum(view_radiance(self._operator, self._iteration.mean32(), ray, active)),
                mi.Bool(active),
                [],
            )
        display = self._settings.display
        # smooth reads the mean's indirect part (the display adds the direct light itself).
        values = self._iteration.indirect32() if display in SEPARATE_DIRECT else self._iteration.mean32()
        L, _ = surface_radiance(scene, self.atlas, values, ray, mi.Bool(active), display, sampler)
        return mi.Spectrum(L), mi.Bool(active), []

    def traverse(self, callback) -> None:
        # The settings, read-only: they are fixed once the integrator is built for a scene.
        # A setting of None (its default) is listed as "default": mi.render(scene, params) turns the
        # parameters into a Dr.Jit tree, which cannot hold None.
        for name in FIELDS:
            value = getattr(self._settings, name)
            callback.put(
                name, "default" if value is None else value, mi.ParamFlags.NonDifferentiable | mi.ParamFlags.ReadOnly
            )

    def parameters_changed(self, keys=()) -> None:
        settings = [k for k in keys if k in FIELDS]
        if settings and self._scene is not None:
            self._refuse_change(settings)

    @property
    def pace(self) -> dict | None:
        """``{"lines": N, "directions": D}`` of the bundles a step casts, as
        the settings or the pace rule fixed them for :attr:`scene`; None
        before a scene or for an operator that casts no bundles."""
        op = self._operator
        op = getattr(op, "directions", None) if not hasattr(op, "cell_area") else op
        if op is None or not hasattr(op, "cell_area"):
            return None
        return {"lines": int(op.lines), "directions": int(op.directions)}

    def to_string(self):
        pace = self.pace
        pace = "" if pace is None else f", pace={pace['lines']}^2 x {pace['directions']}"
        return f"StochasticIterationIntegrator[{self._settings.describe()}{pace}, iterations={self.iterations}]"

    # ------------------------------------------------------------ internals
    def _gradients(self, scene) -> Gradients:
        """The adjoint and tangent iterations for the scene as it is now
        (made anew when the transport was rebuilt), after the checks of what
        can be differentiated."""
        with dr.suspend_grad():
            self.prepare(scene)
        if self._settings.display in SEPARATE_DIRECT:
            raise ParameterError(
                f"stochastic_iteration: parameter 'display' ({self._settings.display!r}) is not differentiable "
                "(its interpolation and the direct part have no adjoint); use display 'nee' for gradients"
            )
        check_gradients(scene, self._settings)
        if self.volume is not None:
            raise TransportError("stochastic_iteration: gradients of a scene with a medium are not supported")
        if self._grad is None or self._grad.atlas is not self.atlas:
            self._grad = Gradients(self)
        return self._grad

    def _image(self, scene, sensor, seed, spp, develop, evaluate):
        self._rendering = True
        try:
            return super().render(scene, sensor, seed, spp, develop, evaluate)
        finally:
            self._rendering = False

    def _require_atlas(self, what: str) -> None:
        if self._iteration is None:
            raise RuntimeError(
                f"stochastic_iteration: {what} needs a scene first "
                "(call mi.render, step(scene), render_mean(scene) or prepare(scene))"
            )


def _setting(name: str) -> property:
    """The attribute ``integrator.<name>``: the setting's value; assigning
    replaces the settings (validated) before the first step, and is refused after."""

    def get(self):
        return getattr(self._settings, name)

    def set(self, value):
        self._change_setting(name, value)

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
