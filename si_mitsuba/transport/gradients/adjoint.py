"""Gradients of the patch solution: the adjoint (and tangent) system of the
fixed point, solved by stochastic iteration (docs/design.md section 5.13).

**What is differentiated.** The iteration converges to the fixed point of
the expected operator ``T = diag(rho) F`` (``F`` the form factors):

    L = b + T L,        b = Le + rho E_env + rho E_fs / pi,

``Le`` the patches' area emission, ``E_env`` the environment's irradiance
and ``E_fs`` the first shot's (both per unit ``rho``). The derivative is
that of the fixed point, not of the history of iterates: for a loss ``l(L)``
with ``g = dl/dL`` (per patch and channel; the display's part, by Dr.Jit's
AD through the image), the adjoint ``mu`` solves

    mu = g + T^T mu,

and then, ``theta`` a parameter, ``dl/dtheta = mu^T (db/dtheta + dT/dtheta L)``.
``T`` depends on ``rho_i`` (channel by channel) only through row ``i``:
``dT/drho_i L = e_i (F L)_i``, so

    dl/dLe_i   = mu_i,
    dl/drho_i  = mu_i (E_i + E_fs_i / pi),   E_i = (F L)_i + E_env_i = (L_i - b_i + rho_i E_i) / rho_i,

the irradiance-like term ``E_i``: the radiance patch ``i`` gathers (what it
reflects, ``(T L)_i + rho_i E_env_i = L_i - Le_i - rho_i E_fs_i / pi``, over
``rho_i``). With the mean ``Lbar`` for ``L`` it is ``(Lbar_i - emission_i) /
rho_i``, free from the primal iteration; where ``rho_i = 0`` the primal
steps see nothing of it and, where that reflectance is differentiated, the
adjoint steps gather it on their own lines (``2 Phi_i(Lbar) / (D A_i)``;
elsewhere ``w_i`` meets no derivative). A parameter ``theta`` of the materials then
gets ``dl/dtheta`` by Dr.Jit's AD from ``sum_i mu_i . (rho_i(theta) w_i +
Le_i(theta))``, ``w_i = E_i + E_fs_i / pi`` held fixed: a bitmap's texels
through the patches' averages of the texture.

**The transposed operator.** One step of the random-directions operator
is ``(T* L)_i = k_i Phi_i(L)``, ``k_i = 2 rho_i / (D A_i)``, where the line
walk's ``Phi(L) = dA S L`` (plus the environment's light) and ``S_ij`` counts
the free segments between the side of patch ``i`` and that of patch ``j``
on the step's lines. Every segment carries light both ways (``L_j`` to
``i``, ``L_i`` to ``j``), so ``S`` is symmetric and

    (T*)^T mu = dA S diag(k) mu = Phi(k mu):

the transpose is the same walk along the same lines, carrying ``k mu``, with
``rho`` (and ``1 / A``) applied at the source end instead of the receiving
end, and no environment term (the environment is part of ``b``, not of the
linear map: ``transposed_flux`` leaves it out).

*Through delta surfaces* (mirrors, glass, thin dielectrics, ``null``,
``mask``; design 5.14) a segment is a chain of free segments joined by
delta vertices, and its patches exchange ``t L`` both ways with the
chain's one weight ``t`` (a line's own random branch choices: the same
chains for ``k mu`` as for ``L`` on the same lines), so ``S`` stays
symmetric line by line and the transpose is still the walk itself. (That
one chain may serve both senses is reciprocity: the delta samples'
probability times weight is the same traversed either way, Fresnel and
colours depending on the angles alone; ``tests/test_nondiffuse_gradients.py``.)

*Through glossy surfaces* (design 5.15) a line that meets a glossy hit also
gathers for the patch ``i`` it left along a sampled chain to a diffuse (or
mixed) hit ``k``: ``Phi = dA (S + G) L`` with ``G_ik = 2 t``, one sense only,
so ``G`` is not symmetric and the transpose carries it backwards: on each
gathered chain ``k`` receives ``2 t (k mu)_i`` (``transposed_flux``; the
point lights a chain's vertex reflects are part of ``b`` and left out too).

``E[(T*)^T] = (E[T*])^T = T^T``, so ``mu_m = g + (T*_m)^T mu_{m-1}``
converges in mean to ``mu`` as the primal does to ``L``, at the same rate
(``T`` and ``T^T`` have the same spectrum). ``T = diag(rho) F`` with every
chain in ``F``, and ``F`` holds no differentiated parameter: the delta and
glossy BSDFs' own parameters are refused (:func:`check_gradients`), as are
those of a diffuse BSDF nested in one (the mixed surface's patches keep
its lobe's albedo). Only ``directions`` has a transpose:
shooting's operator picks its shooter from the current iterate, so its
steps are not linear maps of a fixed distribution, and gradients refuse
``shooting`` and ``combined``; media are refused too.

**The tangent (forward mode).** ``dL = (I - T)^{-1} (dLe + drho w)``, solved
by ``x_m = s + T*_m x_{m-1}`` with the primal operator itself.

**The gradient chain (why the estimate is unbiased).** With one mean
``Lbar`` for the image (hence ``g``) and for ``w`` a loss nonlinear in the
image (an MSE) makes ``g`` and ``w`` share ``Lbar``'s noise, and ``E[mu_i
w_i]`` carries their covariance. So the derivative pass reads a second,
independent primal chain ``L'`` (``prb``'s gradient pass renders with
another seed for the same reason): the same operator, iterated from the
same start on its own sampler (the transport sampler's ``fork``, seeded at
the stream offset :data:`GRADIENT_STREAM`), stepped lazily before each pass
as many steps as the primal iteration has taken, and warm-started afresh
whenever the primal mean restarts (a change of materials). The image the
loss sees (and so ``grad_in``) comes from ``Lbar``; the pass displays
``Lbar'`` (the display is affine in ``L``, so ``g = J^T grad_in`` does not
depend on which mean it is taken at, and the display's own dependence on
the parameters meets ``grad_in`` through ``Lbar'``), and ``w`` is that of
``Lbar'``. Per parameter the estimate is ``sum_i mu_i(g) w_i(Lbar') +
(dI/dtheta)(Lbar')^T grad_in``, with ``mu`` linear in ``g``, ``g`` affine in
``Lbar`` (for an MSE: ``grad_in = 2 (I(Lbar) - target) / N``), ``w`` and
``dI/dtheta`` affine in ``Lbar'``, and the adjoint's lines independent of
both chains' (its own draws of the transport sampler). The factors are
independent, so the expectation is the product of expectations: that of
the exact derivative of the discrete system at ``E[Lbar] = E[Lbar'] = L``,
for any loss whose gradient is affine in the image (linear losses, MSE).
What is left is each mean's start-up bias (that of the warm start,
``|x_0 - x| / (M (1 - rho))``, shared with the primal itself) and, for a
loss whose gradient is not affine, the curvature's ``E[g(I)] - g(E[I])``,
which ``prb`` has too. Variance: for independent factors ``Var(mu w) =
Var(mu) Var(w) + Var(mu) E[w]^2 + E[mu]^2 Var(w)``, the same terms as with
one shared mean less the covariance ones; the cost is one step of the
second chain per primal step.

Both iterations draw from the transport's sampler (the studied sequence
goes on through them) and keep their iterate between calls: each call
warm-starts from it and averages its ``steps`` iterates afresh (the
source changes between an optimiser's steps). The mean after ``M`` steps
from a start ``x_0`` has the start-up bias ``|x_0 - x| / (M (1 - rho))``:
small when the source has changed little since the last call.
"""

from __future__ import annotations

import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int
from ...errors import GeneratorError, ParameterError, TransportError
from ..atlas.build import NON_DIFFUSE_LOBES, atlas_entries, has_gradients
from ..delta import DELTA, KIND_NAMES, surface_kind
from ..display.wavefront import view_images
from ..lines import SceneLink, view_key
from ..live import EMISSION, MATERIAL, classify
from ..operators.protocol import BundleOperator
from .one_source import one_source, source_tangent, source_weight

GRADIENT_STREAM = 1 << 20
"""The seed ``s`` of the gradient chain's sampler (``fork().seed(s, 1)``):
for a seeded generator the stream ``seed + s``, for a deterministic
sequence the points from number ``seed + s`` on, far from the primal's."""

__all__ = [
    "GRADIENT_STREAM",
    "LinearIteration",
    "check_gradients",
    "gathered_irradiance",
    "reflected_weight",
    "transposed_apply",
]


# ------------------------------------------------------------ the transposed operator
def transposed_apply(operator, mu: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
    """``(T*)^T mu`` for one step of ``operator`` (module docstring): its
    ``adjoint_operator``'s ``apply_transposed`` (the plain bundles: the
    step's lines from ``sampler``, carrying ``k mu``; with a first shot of
    area lights its shadow rays read backwards too); without the
    environment's light."""
    return operator.adjoint_operator.apply_transposed(mu, sampler)


def _gather_factor(operator: BundleOperator) -> mi.Float:
    """``2 / (D A_i)`` per patch: ``Phi_i`` to the radiance gathered (the
    random-directions operator's gain without ``rho``; see its module)."""
    area = np.asarray(operator.atlas.area64, np.float64)
    inv = np.divide(2.0 / operator.directions, area, out=np.zeros_like(area), where=area > 0)
    return mi.Float(np.minimum(inv, np.finfo(np.float32).max).astype(np.float32))


def gathered_irradiance(operator: BundleOperator, radiance: mi.Color3f, sampler: mi.Sampler) -> mi.Color3f:
    """One step's estimate of ``E = F L + E_env``: the radiance each patch
    gathers along the step's lines (``2 Phi_i / (D A_i)``), ``rho`` left out."""
    return _gather_factor(operator) * operator.flux(radiance, *operator.bundle(*operator.draw(sampler)))


def reflected_weight(mean: mi.Color3f, emission: mi.Color3f, rho: mi.Color3f, first_shot) -> tuple:
    """``(w, missing)``: ``w = E + E_fs / pi`` per patch (module docstring)
    from the primal mean, ``E = (Lbar - emission) / rho``, and the mask of
    the entries where ``rho = 0`` (there ``E`` must come from
    :func:`gathered_irradiance`; ``w`` holds only ``E_fs / pi``)."""
    missing = rho <= 0
    w = dr.select(missing, 0.0, (mean - emission) / dr.select(missing, 1.0, rho))
    if first_shot is not None:
        w += first_shot
    return w, missing


# ------------------------------------------------------------ the iterations
class LinearIteration:
    """``x_m = s + A_m x_{m-1}`` for a random linear map ``A_m`` (``apply(x,
    sampler)``): the adjoint (``A = (T*)^T``) or the tangent (``A = T*``)
    iteration. The iterate persists between :meth:`solve` calls (a warm
    start); each call's mean is of its own iterates."""

    def __init__(self, size: int):
        self.size = size
        self.current = None
        self.steps = 0

    def solve(self, apply, source: mi.Color3f, sampler: mi.Sampler, steps: int, extra=None) -> mi.Color3f:
        """``steps`` steps from the kept iterate (``source`` at the first
        call), then their mean (float64 sum). ``extra(sampler)``, if given,
        is called after each step on the same sequence (the lines of the
        next draw); the mean of its values is returned too."""
        steps = check_int(steps, "LinearIteration.solve: steps", 1)
        source = mi.Color3f(source)
        x = source if self.current is None else self.current
        total = dr.zeros(mi.Array3f64, self.size)
        extra_total = dr.zeros(mi.Array3f64, self.size) if extra is not None else None
        for _ in range(steps):
            x = source + apply(x, sampler)
            sampler.advance()
            total += mi.Array3f64(x)
            if extra is not None:
                extra_total += mi.Array3f64(extra(sampler))
                sampler.advance()
            dr.eval(x, total, extra_total)
        self.current, self.steps = x, self.steps + steps
        mean = mi.Color3f(total / steps)
        return mean if extra is None else (mean, mi.Color3f(extra_total / steps))

    def reset(self) -> None:
        self.current, self.steps = None, 0


# ------------------------------------------------------------ what can be differentiated
def check_gradients(scene: mi.Scene, settings) -> list:
    """The keys of ``mi.traverse(scene)`` whose values have gradients
    enabled; raises :class:`~si_mitsuba.errors.ParameterError` naming the
    first one the integrator cannot differentiate (anything but the
    reflectance of a diffuse BSDF and an area emitter's radiance: geometry,
    the parameters of a delta, glossy or other non-diffuse BSDF and of the
    BSDFs nested in one, a delta emitter, a medium, the sensor), and
    :class:`~si_mitsuba.errors.TransportError` for a strategy without the
    adjoint (module docstring). Delta and glossy surfaces are no reason to
    refuse: the adjoint walks the lines' chains through them
    (``transposed_flux``) and the displays' backward pass follows the camera
    paths."""
    if settings.strategy != "directions":
        raise TransportError(
            f"stochastic_iteration: gradients need strategy 'directions' (its line bundles are "
            f"their own transpose); strategy {settings.strategy!r} has no adjoint"
        )
    params = mi.traverse(scene)
    enabled = []
    for key, (value, value_type, node, _) in params.properties.items():
        if isinstance(node, mi.Integrator):
            continue
        if value_type is not None:
            value = params.get_property(value, value_type, node)
        if not (dr.is_array_v(value) or dr.is_struct_v(value)) or not dr.grad_enabled(value):
            continue
        why = _not_differentiable(key, node, params.hierarchy, settings.diffuse_approximation)
        if why:
            raise ParameterError(
                f"stochastic_iteration: parameter {key!r} has gradients enabled, but {why}; "
                f"it differentiates only diffuse reflectance and area-emitter radiance "
                f"(disable its gradient: dr.disable_grad)"
            )
        enabled.append(key)
    return enabled


def _not_differentiable(key: str, node, hierarchy, diffuse_approximation: bool = False) -> str | None:
    """Why ``key`` cannot be differentiated, or None when it can."""
    kind = classify(node, hierarchy)
    parts = key.split(".")
    owner = node
    while owner is not None and not isinstance(owner, (mi.BSDF, mi.Emitter, mi.Shape, mi.Medium, mi.Sensor)):
        owner = hierarchy.get(owner, (None, 0))[0]
    if kind == MATERIAL:
        if int(owner.flags()) & NON_DIFFUSE_LOBES:
            return f"it belongs to {_non_diffuse(owner, diffuse_approximation)}"
        outer = _enclosing_non_diffuse(owner, hierarchy)
        if outer is not None and not diffuse_approximation:
            return f"its diffuse BSDF is nested in {_non_diffuse(outer, False)}"
        return None if "reflectance" in parts else "it is no reflectance of the diffuse BSDF"
    if kind == EMISSION and isinstance(owner, mi.Emitter) and mi.has_flag(owner.flags(), mi.EmitterFlags.Surface):
        return None if "radiance" in parts else "it is no radiance of the area emitter"
    if kind is None:
        return "the integrator does not differentiate the sensor, the film or its own settings"
    return {
        "emission": "the environment's light enters as a constant, not a differentiated source",
        "delta": "a point, spot or directional emitter's light enters through the first shot, which is "
        "not differentiated",
        "geometry": "geometry moves the patches (the transport is rebuilt, not differentiated)",
        "media": "media are not differentiated",
    }[kind]


def _enclosing_non_diffuse(bsdf, hierarchy):
    """The outermost BSDF above ``bsdf`` (a blend, mask or two-sided BSDF holding it) with a lobe that is
    not diffuse reflection, or None."""
    found, node = None, hierarchy.get(bsdf, (None, 0))[0]
    while isinstance(node, mi.BSDF):
        if int(node.flags()) & NON_DIFFUSE_LOBES:
            found = node
        node = hierarchy.get(node, (None, 0))[0]
    return found


def _non_diffuse(bsdf, diffuse_approximation: bool) -> str:
    """The non-diffuse BSDF ``bsdf`` as a refusal names it, and why its parameters have no derivative."""
    name = f"the non-diffuse BSDF {bsdf.class_name()}" + (f" '{bsdf.id()}'" if bsdf.id() else "")
    if diffuse_approximation:
        return f"{name} (the patches keep its diffuse part only)"
    kind = surface_kind(bsdf)
    if kind == DELTA:
        return (
            f"{name} (a delta BSDF: its weights enter the lines' chains and the camera paths, which carry "
            "no derivative of them)"
        )
    return (
        f"{name} ({KIND_NAMES[kind]}: its patches keep only its diffuse lobe's albedo, and the chains and "
        "camera paths sampled through its other lobes carry no derivative of them)"
    )


# ------------------------------------------------------------ the differentiable image
class _MaterialView:
    """The atlas as the display reads it, with ``rho``, ``emission`` and
    ``emission_area`` replaced by arrays that carry the scene parameters'
    gradients (the lookups stay the atlas's)."""

    def __init__(self, atlas, rho, emission, emission_area):
        self._atlas = atlas
        self.rho, self.emission, self.emission_area = rho, emission, emission_area

    def __getattr__(self, name):
        return getattr(self._atlas, name)


# ------------------------------------------------------------ gradients of the integrator
# The Gradients of every live solve whose round's materials keep AD edges (Gradients._round_materials).
_KEEPING: weakref.WeakSet = weakref.WeakSet()


def drop_kept_edges() -> None:
    """Clear the AD edges that the round of every live solve of the process
    keeps (:meth:`Gradients.drop_round_materials`), as a forward pass does
    first: a virtual call of its traversal (the display's BSDF and emitter
    calls) traces every registered instance, another scene's too, and
    forward-propagates from their parameters, so it would meet another
    solve's kept edges outside its ``dr.isolate_grad()`` scope. A round whose
    materials are dropped evaluates them anew at its next pass (its
    gradients are the same)."""
    for gradients in list(_KEEPING):
        gradients.drop_round_materials()


class Gradients:
    """The adjoint and tangent iterations of one solve's transport (module
    docstring), and the two derivative passes ``mi.render`` asks for:
    :meth:`backward` (``render_backward``) and :meth:`forward`
    (``render_forward``). ``solve``: the
    :class:`~si_mitsuba.transport.solve.Solve` (its ``atlas``,
    ``operator``, ``iteration``, ``display``, ``settings`` and ``sampler``);
    the passes take the Mitsuba integrator that renders, for its image
    set-up (``ADIntegrator``'s)."""

    def __init__(self, solve):
        self.solve = solve
        self.atlas = solve.atlas
        # One adjoint iterate per view (its sensor): each warm-starts from its own source's
        # last solution, never another view's; the tangent's source is the same for all views.
        self.adjoint: dict[int, LinearIteration] = {}
        self.tangent = LinearIteration(solve.atlas.count)
        self.last_adjoint = None  # the latest call's mean of mu (a diagnostic)
        self.last_gradient_source = None
        self.chain = None  # the gradient chain (module docstring): a StochasticIteration
        self.chain_sampler = None
        self._follows = None  # the primal iteration the chain is in step with
        self._chain_materials = None  # the materials the chain steps with (Solve.materials)
        self._w = self._w_of = None  # the latest w (_weight), and the chain state and primal iteration it is of
        # The round's materials (_round_materials), whose, and the derivative passes that have used them.
        self._round_mats = self._materials_of = None
        self._passes, self._spent = 0, []
        self._follower = self._follower_of = None  # the chain's and the tangent's operator, and whose
        self._share = self._share_of = None  # a view's share of the adjoint lines (view_share), and whose

    def follower(self):
        """The operator the gradient chain and the tangent iteration step:
        the primal operator's ``follower()`` (the plain operator itself; a
        control variate's linear ``mean`` mode on its own escape stream, which
        neither learns from nor disturbs the primal's weights), made once per
        primal operator."""
        op = self.solve.operator
        if self._follower_of is not op:
            self._follower, self._follower_of = op.follower(), op
        return self._follower

    def reset(self) -> None:
        """Forget the iterates: the adjoint's, the tangent's and the gradient
        chain's (its sampler seeded again), as the integrator's ``reset``."""
        self.adjoint.clear()
        self.tangent.reset()
        self.chain = self.chain_sampler = self._follows = self._w = self._w_of = None
        self.drop_round_materials()
        self._follower = self._follower_of = self._share = self._share_of = None

    # ------------------------------------------------------------ the gradient chain
    def chain_mean(self) -> mi.Color3f:
        """The gradient chain's mean ``Lbar'`` (module docstring), first
        stepped until it has taken as many steps as the primal iteration
        (made anew, warm-started from its own iterate, when the primal one
        was: a change of materials)."""
        it = self.solve
        primal = it.iteration
        try:
            if self.chain_sampler is None:
                self.chain_sampler = it.sampler.fork()
                self.chain_sampler.seed(GRADIENT_STREAM, 1)
            if self._follows is not primal:
                scale = None if self.chain is None else it.carried_scale(self._follows)
                if scale is not None:
                    # the primal mean went on scaled (a change that only scaled the light's sources): so does this
                    chain = it.make_iteration(self.chain.current)
                    chain.carry(self.chain, scale)
                    self.chain = chain
                else:
                    # warm-started from its own iterate, carried to the new materials as the primal is
                    start = None if self.chain is None else it.warm_start(self.chain.current, self._chain_materials)
                    self.chain = it.make_iteration(start)
                self._follows, self._chain_materials = primal, it.materials()
            missing = primal.iterations - self.chain.iterations
            if missing > 0:
                with dr.suspend_grad():
                    self.chain.step(self.follower(), self.chain_sampler, missing)
        except GeneratorError as e:
            # A finite sequence (pi_powers) cannot reach the chain's offset: say why it is needed.
            self.chain_sampler = None
            raise GeneratorError(
                f"stochastic_iteration gradients: the gradient pass runs a second, independent primal chain on the "
                f"transport sampler's values from number {GRADIENT_STREAM} on (so that an MSE's gradient carries no "
                f"covariance bias), and this sampler cannot give them ({e}); use a seeded generator (pcg32, "
                f"mt19937, drand48, ...) as the transport sampler for gradients"
            ) from e
        return self.chain.mean32()

    # ------------------------------------------------------------ shared pieces
    def _first_shot(self):
        """``E_fs / pi`` per patch as ``mi.Color3f``, or None."""
        irradiance = self.atlas.first_shot_irradiance
        if irradiance is None:
            return None
        return mi.Color3f((irradiance / np.pi).T.astype(np.float32))

    def _weight(self, scene, sampler) -> mi.Color3f:
        """``w = E + E_fs / pi`` (module docstring) from the gradient chain's
        mean; on channels of ``rho = 0`` whose reflectance is differentiated
        ``E`` from ``adjoint_steps`` steps of lines (elsewhere ``w`` meets no
        derivative: a black emitter's ``E`` is not needed)."""
        atlas, op = self.atlas, self.solve.operator.bundles
        mean = self.chain_mean()
        # The views of one round read the same chain mean and materials: one w for all of them.
        key = (self.chain, self.chain.iterations, self.solve.iteration, self.solve.operator)
        if self._w_of is not None and all(a is b for a, b in zip(self._w_of, key)) and self._w_of[1] == key[1]:
            return self._w
        w, missing = reflected_weight(mean, atlas.emission, atlas.rho, self._first_shot())
        missing &= self._differentiated_reflectance(scene)
        if dr.any(missing[0] | missing[1] | missing[2], axis=None):
            total = dr.zeros(mi.Array3f64, atlas.count)
            steps = self.solve.adjoint_steps
            for _ in range(steps):
                total += mi.Array3f64(gathered_irradiance(op, mean, sampler))
                sampler.advance()
                dr.eval(total)
            w = dr.select(missing, w + mi.Color3f(total / steps), w)
        dr.eval(w)
        self._w, self._w_of = w, key
        return w

    def _differentiated_reflectance(self, scene) -> mi.Bool:
        """Per patch, whether its shape's BSDF has a parameter with gradients enabled."""
        mask = np.zeros(self.atlas.count, bool)
        for rec, e in zip(self.atlas.shapes, atlas_entries(scene, self.atlas)):
            if has_gradients(e.shape.bsdf()):
                mask[rec.first : rec.first + rec.total] = True
        return mi.Bool(mask)

    def _materials(self, scene):
        """``(rho, emission, emission_area)`` of the patches with the scene
        parameters' gradients (:func:`~si_mitsuba.transport.atlas.build.material_arrays`;
        the shapes whose materials have none keep the atlas's values)."""
        from ..atlas.build import material_arrays

        rho, le = material_arrays(scene, self.atlas, only_differentiated=True)
        fs = self._first_shot()
        return rho, (le if fs is None else le + rho * fs), le

    def _round_materials(self, scene):
        """:meth:`_materials` once a round (``Solve.rounds``) of unchanged
        materials (the same primal iteration and operator): the derivative
        passes of the round's views all record their gradients through the
        same AD graph, whose edges their traversals keep until the pass that
        completes the round (as many passes as it has views) clears them, or
        :meth:`drop_round_materials` does (another round, a forward pass, a reset)."""
        key = (self.solve.rounds, self.solve.iteration, self.solve.operator)
        cached = self._materials_of
        if cached is None or cached[0] != key[0] or cached[1] is not key[1] or cached[2] is not key[2]:
            self.drop_round_materials()
            self._materials_of, self._round_mats, self._passes = key, self._materials(scene), 0
            _KEEPING.add(self)
        return self._round_mats

    def drop_round_materials(self) -> None:
        """Forget the round's materials, clearing the edges their passes kept
        and those of the round's spent images (a traversal of zero gradients
        with the default flags), so that no later derivative pass (a forward
        one from the same parameters, or any forward pass of the process:
        :func:`drop_kept_edges`) finds them."""
        if self._round_mats is not None or self._spent:
            dr.enqueue(dr.ADMode.Backward, *(self._round_mats or ()), *self._spent)
            dr.traverse(dr.ADMode.Backward)
        self._round_mats = self._materials_of = None
        self._spent = []
        _KEEPING.discard(self)

    def _displays(self, integrator, scene, sensors, seed, spp, L, materials=None) -> list:
        """The images of the patch solution ``L`` (a Dr.Jit leaf) through
        ``sensors`` and the solve's display, its materials (``materials``,
        else :meth:`_materials`) carrying gradients, the display traced once
        for views that share a wavefront (:func:`~si_mitsuba.transport.display.wavefront.view_images`)."""
        rho, emission, le = self._materials(scene) if materials is None else materials
        view = _MaterialView(self.atlas, rho, emission, le)
        display = self.solve.display

        def radiance(ray, sampler, active):
            return display.radiance(scene, view, L, mi.Ray3f(ray), active, sampler)[0]

        return view_images(integrator, scene, sensors, seed, spp, radiance, record=True)

    # ------------------------------------------------------------ reverse mode
    def backward(self, integrator, scene, grad_in, sensor, seed, spp) -> None:
        """Accumulate ``dl/dtheta`` into the scene parameters' gradients for
        the image's adjoint ``grad_in`` (module docstring)."""
        # The gradient chain's mean, not the primal one that made the image (module docstring).
        L = mi.Color3f(dr.detach(self.chain_mean()))
        dr.enable_grad(L)
        materials = self._round_materials(scene)  # one evaluation for the round's passes (they keep its edges)
        (image,) = self._displays(integrator, scene, [sensor], seed, spp, L, materials)
        # The display's own dependence on the parameters reaches them here;
        # the solution's, g = dl/dL, stays on L.
        dr.set_grad(image, grad_in)
        dr.enqueue(dr.ADMode.Backward, image)
        # Keep the edges (the default flags clear them): a texture's own interior nodes (a bitmap's) also
        # carry the second pass below, which would otherwise lose its gradient to the texels.
        dr.traverse(dr.ADMode.Backward, flags=dr.ADFlag.ClearInput | dr.ADFlag.ClearInterior)
        g = mi.Color3f(dr.grad(L))
        dr.eval(g)
        self.backward_source(scene, g, SceneLink.sensor(scene, sensor), image, materials=materials)

    def backward_source(self, scene, g: mi.Color3f, view, *spent, materials=None) -> None:
        """Accumulate ``mu . (drho w + dLe)`` into the scene parameters'
        gradients, ``mu`` the adjoint of the per-patch source ``g = dl/dL``
        (``mi.Color3f`` over the patches) on the adjoint iterate of ``view``
        (a Sensor, or a surface objective's key: ``lines.view_key``).
        ``spent``: AD graphs whose gradients were spent with their edges kept
        (the image's), cleared with the round's materials' once every view of
        the round has had its pass (:meth:`drop_round_materials`);
        ``materials``: the :meth:`_round_materials` of the image's pass (else
        taken here)."""
        steps, op = self.view_share()
        rho, _, le = self._round_materials(scene) if materials is None else materials
        second = self._second_term(scene, g, view, steps, op, rho, le)
        self._passes += 1
        if self._passes >= self.solve.round_size:
            # The round's last pass: one traversal with the default flags clears every graph its passes kept
            # (the spent images', this one's, the materials'), whose gradients are spent (zero) but this one's.
            dr.enqueue(dr.ADMode.Backward, second, *spent, *self._spent, *(self._round_mats or ()))
            dr.traverse(dr.ADMode.Backward)
            self._round_mats = self._materials_of = None
            self._spent = []
            _KEEPING.discard(self)
            return
        # The edges stay: the round's materials (_round_materials) carry the next view's passes too. The
        # spent graphs (their gradients zero now) are cleared with the materials' when the round's passes end.
        dr.enqueue(dr.ADMode.Backward, second)
        dr.traverse(dr.ADMode.Backward, flags=dr.ADFlag.ClearInput | dr.ADFlag.ClearInterior)
        self._spent.extend(spent)

    def _second_term(self, scene, g: mi.Color3f, view, steps: int, op, rho, le) -> mi.Float:
        """``sum_i mu_i . (rho_i w_i + Le_i)`` with its gradient set to one,
        ``mu`` the mean of ``steps`` steps of ``op``'s transpose on the
        adjoint iterate of ``view`` from the source ``g``, ``w`` (held fixed)
        from the gradient chain: the second pass's node, for the caller to
        traverse."""
        sampler = self.solve.sampler
        # w only where a reflectance has gradients (the emission's need mu alone): the gradient chain's
        # steps are the second half of an optimiser step's cost, and a lamp's radiance does without them.
        reflectance = dr.grad_enabled(rho)
        # The iterations record nothing for AD (inside a derivative pass each step would otherwise be
        # traced into the AD scope and compiled anew).
        with dr.suspend_grad():
            if not reflectance and one_source(scene, le, self.solve.volume):
                # The lamp's parameters scale the one source: mu . dLe = g . dL, no adjoint iterate (one_source).
                mu = source_weight(g, self.chain_mean(), le)
            else:
                mu = self._view_adjoint(view).solve(lambda x, s: transposed_apply(op, x, s), g, sampler, steps)
            w = self._weight(scene, sampler) if reflectance else None
        self.last_adjoint, self.last_gradient_source = mu, g
        # rho's part of the emission (the first shot) is in w already.
        second = dr.sum(mu * (rho * w + le) if reflectance else mu * le, axis=None)
        dr.set_grad(second, 1.0)
        return second

    def backward_views(self, integrator, scene, grads, sensors, seed, spp) -> None:
        """Accumulate ``dl/dtheta`` for the adjoints ``grads`` of the images
        of ``sensors`` (a round's views, all rendered:
        :func:`~si_mitsuba.transport.gradients.views.render_views`) in one
        pass: the views' display on the gradient chain's mean (one wavefront
        where their films allow: :meth:`_displays`) and one traversal of
        their images (their ``g`` summed on the patches), one adjoint solve of
        the summed source (``adjoint_steps`` steps of the whole operator, on
        the views' one iterate) and one second pass. By
        linearity its mean is that of the sum of the views' own solves
        (:meth:`backward`); the materials are this pass's own, and its last
        traversal (the default flags) clears every edge it recorded."""
        L = mi.Color3f(dr.detach(self.chain_mean()))
        dr.enable_grad(L)
        rho, emission, le = materials = self._materials(scene)
        images = self._displays(integrator, scene, sensors, seed, spp, L, materials)
        for image, grad_in in zip(images, grads):
            dr.set_grad(image, grad_in)
        # The edges stay: the materials (a bitmap's interior nodes) carry the second pass below too.
        dr.enqueue(dr.ADMode.Backward, *images)
        dr.traverse(dr.ADMode.Backward, flags=dr.ADFlag.ClearInput | dr.ADFlag.ClearInterior)
        g = mi.Color3f(dr.grad(L))
        dr.eval(g)
        view = ("views", tuple(view_key(s) for s in sensors))
        op = self.solve.operator.adjoint_operator
        second = self._second_term(scene, g, view, self.solve.adjoint_steps, op, rho, le)
        dr.enqueue(dr.ADMode.Backward, second, *images, rho, emission, le)
        dr.traverse(dr.ADMode.Backward)

    def _view_adjoint(self, view) -> LinearIteration:
        """The adjoint iterate of ``view`` (a Sensor or a surface objective's key)."""
        key = view_key(view)
        if key not in self.adjoint:
            self.adjoint[key] = LinearIteration(self.atlas.count)
        return self.adjoint[key]

    def view_share(self) -> tuple:
        """``(steps, operator)``: the view's share of the round's adjoint
        lines, ``adjoint_steps`` steps of the primal operator's
        ``adjoint_operator`` (its bundles, or a first shot of area lights) among
        the K views of the round. Each view's iterate takes ``ceil(S / K)``
        steps of that operator where ``K <= S``, else one step of the same
        lines with ``D' = max(1, round(D S / K))`` directions (an operator of
        its own, unbiased as any number of directions is): K views of one
        optimiser iteration cost one view's adjoint lines in all, plus a
        step's fixed kernels a view. By linearity the sum of the K means has
        the noise of one solve of the summed source over those lines (each
        view's mean over ``1 / K`` of them has K times the variance, for a
        source K times smaller), and each view's warm start is its own."""
        views, steps, op = self.solve.round_size, self.solve.adjoint_steps, self.solve.operator.adjoint_operator
        if views <= steps:
            return -(-steps // views), op
        directions = max(1, int(round(op.bundles.directions * steps / views)))
        if directions == op.bundles.directions:
            return 1, op
        if self._share_of is not op or self._share.bundles.directions != directions:
            self._share, self._share_of = op.with_directions(directions), op
        return 1, self._share

    # ------------------------------------------------------------ forward mode
    def forward(self, integrator, scene, sensor, seed, spp) -> mi.TensorXf:
        """The image's derivative along the parameters' gradients (set by
        the caller with ``dr.set_grad``)."""
        dL = self.tangent_solution(scene)
        L = mi.Color3f(dr.detach(self.chain_mean()))
        dr.enable_grad(L)
        dr.set_grad(L, dL)
        (image,) = self._displays(integrator, scene, [sensor], seed, spp, L)
        dr.forward_to(image)
        return dr.grad(image)

    def forward_views(self, integrator, scene, sensors, seed, spp) -> list:
        """The derivatives of the images of ``sensors`` along the parameters'
        gradients (:func:`~si_mitsuba.transport.gradients.views.render_views`):
        one tangent ``dL`` for all (it is view-independent), then the views'
        displays (traced once for views that share a wavefront) and one
        forward propagation."""
        dL = self.tangent_solution(scene)
        L = mi.Color3f(dr.detach(self.chain_mean()))
        dr.enable_grad(L)
        dr.set_grad(L, dL)
        images = self._displays(integrator, scene, sensors, seed, spp, L)
        dr.forward_to(*images)
        return [dr.grad(image) for image in images]

    def tangent_solution(self, scene) -> mi.Color3f:
        """``dL`` over the patches along the parameters' gradients (set by
        the caller with ``dr.set_grad``): ``adjoint_steps`` steps of the
        tangent iteration (module docstring)."""
        # Every solve's kept edges go: this one's would carry the tangent into the reverse passes' graph, and
        # another scene's would be met by the display's virtual calls (drop_kept_edges).
        drop_kept_edges()
        it, op, sampler = self.solve, self.follower(), self.solve.sampler
        rho, _, le = self._materials(scene)
        reflectance = dr.grad_enabled(rho)  # (asked before the tangents, whose propagation clears the edges)
        d_rho, d_le = _tangent(rho), _tangent(le)
        with dr.suspend_grad():
            if not reflectance and one_source(scene, le, it.volume):
                # a change of the one source scales the solution with it (one_source)
                return source_tangent(d_le, self.chain_mean(), le)
            w = self._weight(scene, sampler)
            source = mi.Color3f(d_le + d_rho * w)
            dr.eval(source)
            return self.tangent.solve(op.apply, source, sampler, it.adjoint_steps)


def _tangent(x: mi.Color3f) -> mi.Color3f:
    """The forward derivative of ``x`` along the parameters' gradients (zero
    where ``x`` depends on no parameter with gradients)."""
    if not dr.grad_enabled(x):
        return dr.zeros(mi.Color3f, dr.width(x))
    # Keep the parameters' gradients (the default flags clear them): the display's own dependence on
    # the parameters (nee's BSDF and emitters, gather's rho) takes its tangent from them afterwards.
    return mi.Color3f(dr.forward_to(x, flags=dr.ADFlag.ClearEdges | dr.ADFlag.ClearInterior))
