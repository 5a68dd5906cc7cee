"""Building the transport: the operator of a strategy (``directions``,
``shooting`` or ``combined``; docs/design.md section 5), or in a scene with a
medium the coupled media operator, and the atlas and volume elements it
works on (:func:`make_transport`, what the integrator runs).

Every operator follows :class:`~si_mitsuba.transport.operators.protocol.TransportOperator`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import mitsuba as mi

from ...checks import check_choice
from ...errors import MediaError, StiffnessWarning, TransportError
from ..atlas.build import build_atlas
from ..atlas.patches import PatchAtlas
from ..iteration.start import check_solvable
from ..media.volume import VolumeElements, check_sensor_media, scene_media
from .combined import Combined
from .control import ControlVariate
from .directions import DEFAULT_LINE_BUDGET, DeltaDirections, RandomDirections, scene_pace
from .directions import values_per_step as bundle_values
from .emitter_shot import EmitterShot, emitting_patches
from .media import DEFAULT_MEDIA_DIRECTIONS, MediaTransport
from .protocol import TransportOperator
from .shooting import CONTRACTION_RAYS, DEFAULT_BOUND, STIFF_CONTRACTION, Shooting, contraction

STRATEGIES = ("directions", "shooting", "combined")
CONTROLS = ("auto", "none", "mean", "optimal")
"""The control variates of ``directions`` (:mod:`.control`): none, the
area-mean control (``mean``), the per-patch least-squares weight learned from
the earlier steps (``optimal``); ``auto`` (the integrator's default):
``optimal`` where the control applies (strategy ``directions``, no medium,
no delta surface), else none (:func:`resolve_control`)."""


def resolve_control(control: str, strategy: str, atlas: PatchAtlas, volume) -> str:
    """The control a setting ``control`` gives on this scene: ``auto`` is
    ``optimal`` with strategy ``directions`` on a scene without a medium and
    without delta surfaces (where its escape rays and weight are exact), else
    ``none`` (and :class:`ControlVariate` turns ``auto``'s off before the
    first step where its survey finds the scene open); the other values are
    themselves."""
    check_choice(control, "parameter control", CONTROLS)
    if control != "auto":
        return control
    applies = strategy == "directions" and volume is None and atlas.delta is None
    return "optimal" if applies else "none"


def resolve_emitter_shot(settings, atlas: PatchAtlas, volume) -> bool:
    """Whether the ``settings``' operator on ``atlas`` (and ``volume``) takes
    the first shot of area lights: ``emitter_shot`` itself where it is a
    boolean (the user's choice, refused by :func:`make_operator` where it
    cannot apply); ``auto``: on where it applies, that is strategy
    ``directions``, control ``none`` or ``auto``, a display that does not
    read the direct part apart, no medium, no delta or glossy surface, and
    lamps (emitting shapes within
    :data:`~si_mitsuba.transport.operators.emitter_shot.LAMP_SHARE`) in the
    atlas; else off."""
    if settings.emitter_shot != "auto":
        return bool(settings.emitter_shot)
    return (
        settings.strategy == "directions"
        and settings.control in ("none", "auto")
        and not settings.reads_direct
        and volume is None
        and atlas.delta is None
        and emitting_patches(atlas).size > 0
    )


def make_operator(
    strategy: str,
    scene: mi.Scene,
    atlas: PatchAtlas,
    *,
    lines: int | None = None,
    directions: int | None = None,
    offset: str = "jitter",
    shooting_probability: float = 0.5,
    bound: float = DEFAULT_BOUND,
    volume: VolumeElements | None = None,
    media_directions: int = DEFAULT_MEDIA_DIRECTIONS,
    line_budget: int = DEFAULT_LINE_BUDGET,
    control: str = "none",
    emitter_shot: bool = False,
) -> TransportOperator:
    """The operator of ``strategy`` on ``atlas``, or with ``volume`` (the
    scene's voxels) the media operator, which needs ``directions``.

    ``lines``, ``directions``, ``offset``: the random-directions operator's
    (used by ``directions`` and ``combined``); ``lines`` or ``directions``
    None (what the integrator passes by default): the pace rule picks it
    from the atlas's patch size and ``line_budget``
    (:func:`~si_mitsuba.transport.operators.directions.scene_pace`; the operator's
    ``lines`` and ``directions`` say what it picked);
    ``shooting_probability``: the chance that a ``combined`` step shoots
    (in [0, 1]); ``bound``: the
    shooting operator's G clamp; ``media_directions``: the media operator's
    axes per step (its lines follow the voxel size); ``control``: ``mean``
    or ``optimal`` wraps ``directions`` in the control variate
    (:class:`~si_mitsuba.transport.operators.control.ControlVariate`),
    ``auto`` as :func:`resolve_control` says (``none`` with ``emitter_shot``);
    ``emitter_shot``: ``directions`` with the emitting patches' light carried
    by shadow rays (:class:`~si_mitsuba.transport.operators.emitter_shot.EmitterShot`;
    refused with another strategy, a control variate, delta or glossy
    surfaces, or a medium). Bad values raise a ``ValueError`` naming the
    parameter.
    """
    check_choice(strategy, "parameter strategy", STRATEGIES)
    requested = control
    control = "none" if emitter_shot and control == "auto" else resolve_control(control, strategy, atlas, volume)
    if emitter_shot:
        _refuse_emitter_shot(strategy, atlas, volume, control)
    _refuse_delta(strategy, atlas, volume, control)
    if volume is not None:
        _refuse_in_media(strategy)
        if control != "none":
            raise MediaError(f"control {control!r} does not handle participating media; use control 'none'")
        return MediaTransport(scene, atlas, volume, directions=media_directions)
    if strategy != "directions":
        warn_if_stiff(strategy, scene, atlas)
    if strategy != "shooting":
        budget = DEFAULT_LINE_BUDGET if line_budget is None else line_budget  # None: the default budget
        lines, directions = scene_pace(scene, atlas, budget, lines=lines, directions=directions)
    if strategy == "directions":
        kind = RandomDirections if atlas.delta is None else DeltaDirections
        op = kind(scene, atlas, lines, directions, offset)
        if emitter_shot:
            return EmitterShot(op)
        return op if control == "none" else ControlVariate(op, control, closed_only=requested == "auto")
    if strategy == "shooting":
        return Shooting(scene, atlas, bound)
    return Combined(
        RandomDirections(scene, atlas, lines, directions, offset), Shooting(scene, atlas, bound), shooting_probability
    )


DEFAULT_PATCHES = 16384
"""The patch budget of settings that leave ``patches`` unset and pick no other
(the integrator's plain default; an optimisation's pace picks its own)."""


@dataclass(frozen=True)
class Transport:
    """What stochastic iteration runs on a scene: the patch ``atlas``, the
    ``volume`` elements (None without a medium) and the ``operator``, whose
    ``emission()`` is the iteration's ``Le``."""

    atlas: PatchAtlas
    volume: VolumeElements | None
    operator: TransportOperator


def make_transport(scene: mi.Scene, settings, link=None) -> Transport:
    """The atlas, volume elements and operator of ``scene`` for the
    integrator's ``settings``: any object with the attributes ``strategy``,
    ``lines``, ``patches``, ``directions``, ``line_budget``, ``offset``,
    ``shooting_probability``, ``bound``, ``diffuse_approximation``,
    ``media_directions``, ``media_resolution`` (None: the grid's own) and
    ``media_phase_bins``, already checked. ``link``: the
    :class:`~si_mitsuba.transport.lines.SceneLink` the atlas and operator
    hold the scene by (default: a plain reference).

    A sensor in a medium that no shape carries, or whose medium is not the
    one the shapes put at the camera, is refused
    (:func:`~si_mitsuba.transport.media.volume.check_sensor_media`), and so is a
    scene without a finite solution (:func:`operator_for`); ``shooting``
    and ``combined`` warn on a stiff scene (:func:`warn_if_stiff`).
    Without a medium the atlas takes the first shot of delta emitters and
    no volume code runs; with one the first shot goes through the medium
    (:meth:`MediaTransport.emission`) and the strategy must be
    ``directions``.
    """
    medium, _ = scene_media(scene)
    check_sensor_media(scene, medium)
    atlas = build_atlas(
        scene,
        patches=DEFAULT_PATCHES if settings.patches is None else settings.patches,  # None: the plain default
        diffuse_approximation=settings.diffuse_approximation,
        first_shot=medium is None,
        link=link,
    )
    volume = None
    if medium is not None:
        _refuse_in_media(settings.strategy)  # before the voxels are built
        volume = VolumeElements(scene, resolution=settings.media_resolution, phase_bins=settings.media_phase_bins)
    return Transport(atlas, volume, operator_for(scene, atlas, settings, volume))


def operator_for(scene: mi.Scene, atlas: PatchAtlas, settings, volume: VolumeElements | None = None):
    """The operator of the integrator's ``settings`` (as :func:`make_transport`)
    on ``atlas`` and ``volume``: also what a change of the materials makes
    anew on the same patches (the operator keeps ``rho``). A scene without a
    finite solution is refused (:func:`~si_mitsuba.transport.iteration.start.check_solvable`)."""
    if volume is None:
        check_solvable(scene, atlas, atlas.emission)
    operator = make_operator(
        settings.strategy,
        scene,
        atlas,
        lines=settings.lines,
        directions=settings.directions,
        offset=settings.offset,
        shooting_probability=settings.shooting_probability,
        bound=settings.bound,
        volume=volume,
        media_directions=settings.media_directions,
        line_budget=settings.line_budget,
        control=settings.control,
        emitter_shot=resolve_emitter_shot(settings, atlas, volume),
    )
    if volume is not None:  # the first shot through the medium is the operator's
        check_solvable(scene, atlas, operator.emission(), volume)
    return operator


def values_per_step(settings) -> int:
    """Sampler values one step of the ``settings``' operator takes, before a
    scene decides (directions the pace rule picks count as ``D > 1``, the
    most); ``combined``: the most a step can take. An operator says it
    exactly once built (``values_per_step``)."""
    bundles = bundle_values(2 if settings.directions is None else settings.directions, settings.offset)
    if settings.strategy == "directions":
        return bundles + (0 if settings.emitter_shot is False else 1)  # the shot's seed (auto: the most)
    if settings.strategy == "shooting":
        return Shooting.values_per_step
    return 1 + max(bundles, Shooting.values_per_step)


def warn_if_stiff(strategy: str, scene: mi.Scene, atlas: PatchAtlas) -> None:
    """Warn (:class:`~si_mitsuba.errors.StiffnessWarning`) where shooting's
    variance is known to be heavy-tailed: a scene whose contraction
    (:func:`~si_mitsuba.transport.operators.shooting.contraction`) exceeds
    ``STIFF_CONTRACTION``. The iterates then spike by large factors and seeds
    disagree by several times, with no sign of it in the noise of one run;
    ``directions`` has no such tail."""
    c = contraction(scene, atlas)
    if c > STIFF_CONTRACTION:
        warnings.warn(
            f"strategy {strategy!r}: the scene is stiff (contraction {c:.3f} > {STIFF_CONTRACTION}: "
            f"area-weighted reflectance x the share of {CONTRACTION_RAYS} cosine rays from the patches "
            f"that arrive on a patch), where shooting's estimates are heavy-tailed and the mean can be "
            f"off by large factors without looking noisy; use strategy 'directions'",
            StiffnessWarning,
            stacklevel=3,
        )


def _refuse_emitter_shot(strategy: str, atlas: PatchAtlas, volume, control: str) -> None:
    """The first shot of area lights is the plain ``directions`` operator's, on surfaces that shadow rays see through
    (no delta or glossy surface), without a medium or a control variate."""
    why = None
    if strategy != "directions":
        why = f"needs strategy 'directions', got {strategy!r}"
    elif volume is not None:
        why = "does not handle participating media (its shadow rays carry no transmittance)"
    elif atlas.delta is not None:
        what = "delta or glossy surfaces" if atlas.delta.glossy else "delta surfaces"
        why = f"cannot pass the {what} {atlas.delta.names()} (its shadow rays stop at them)"
    elif control != "none":
        why = f"does not combine with control {control!r} (use control 'none' or 'auto')"
    if why:
        raise TransportError(f"stochastic_iteration: parameter 'emitter_shot' (the first shot of area lights) {why}")


def _refuse_in_media(strategy: str) -> None:
    """Only the random directions carry light through the volume elements."""
    if strategy != "directions":
        raise MediaError(
            f"strategy {strategy!r} does not handle participating media; "
            "a scene with a medium needs strategy 'directions'"
        )


def _refuse_delta(strategy: str, atlas: PatchAtlas, volume, control: str = "none") -> None:
    """Only the random directions' lines go on through delta surfaces, and not through a medium's voxels;
    the control variate's escape rays stop at them (its expected term would be biased)."""
    if atlas.delta is None:
        return
    what = "delta or glossy surfaces" if atlas.delta.glossy else "delta surfaces"
    if control != "none":
        raise TransportError(
            f"control {control!r}: its escape rays do not follow the {what} {atlas.delta.names()} "
            "(the expected term would be biased); use control 'none' in a scene with mirrors or glass"
        )
    if volume is not None:
        raise TransportError(
            f"stochastic_iteration: {what} {atlas.delta.names()} in a scene with a medium are not "
            "supported (the media operator's lines do not follow them); give them a diffuse BSDF, or a null "
            "BSDF where one bounds the medium (an index-matched boundary), or render the scene with volpath"
        )
    if strategy != "directions":
        raise TransportError(
            f"strategy {strategy!r}: shooting's shadow rays cannot pass the {what} "
            f"{atlas.delta.names()}; use strategy 'directions', whose lines go on through them"
        )
