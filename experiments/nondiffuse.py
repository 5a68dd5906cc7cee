"""Study: non-diffuse surfaces (issue 22, item 6): the image of stochastic
iteration through ideal mirrors, glass and glossy materials against
Mitsuba's ``path``, its
converged error and its error against wall time at equal time, with the
caustic under the glass sphere measured on its own.

For each scene of the scale (:func:`_scenes`: the Cornell box with a glass
and a mirror sphere, ``scenes/cornell_spheres.xml``; and the glossy scenes
of Mitsuba's collection, :func:`_collection`: the material preview and four
``tests/scenes/bsdf_spheres`` scenes, measured where the environment
variable :data:`DATA_VARIABLE` names the collection's root and skipped,
named in the section's text, where it does not): one run of the
``stochastic_iteration`` integrator at its defaults but for the study's
patch and line counts (delta surfaces followed in the transport and in the
image, docs/design.md 5.14; glossy ones gathered, 5.15), shown by each
display of the scene's (:data:`DISPLAYS`; ``nee`` alone with glossy
surfaces), at the scale with the scene's overrides (the collection's
scenes smaller and shorter at the quick scale). At
each checkpoint of steps the mean is shown at each display spp of the
scale, then at one *balanced* spp whose display takes about as long as the
steps so far (the display study's rule,
:func:`experiments.display.balanced_spp`); a point's time is the
synchronised wall time of the steps so far plus its display's (the first
step and a warm-up display, with the JIT compilation, apart, as
path's warm-up render is). After the last step the mean is shown once at
``converged_spp``: the *converged* image, whose error against the reference
is the run's converged error. ``path`` (``max_depth`` -1, every bounce, as
the solution holds) gives the error-against-time curve at the spp of the
scale, measured by the same metrics on the same pixels.

**Reference and its own noise.** The reference is ``path`` at ``ref_spp``,
rendered as two independent halves (seeds 0 and 1, ``ref_spp / 2`` each,
both cached: :func:`si_mitsuba.study.references.path_reference`) and
averaged. Their difference estimates the reference's own error: for the
average of two independent halves, ``E|A - B|^2 = 4 E|R - R_inf|^2``, so
the reference's relative RMSE is ``relative_rmse((A - B) / 2, R)``; a
measured error near it says the reference, not the method, is what is
left. Path's curve uses seeds from 2 on, never the reference's passes.

**Metrics.** Relative RMSE, ``sqrt(sum (I - R)^2 / sum R^2)`` over pixels and
channels (:func:`si_mitsuba.study.metrics.relative_rmse`), the aims'
metric; relative L1 beside it, as the other image studies report.

**The caustic region** (:func:`caustic_mask`): the pixels whose camera ray
(through the pixel's centre) first meets the floor under the glass sphere
inside the disk of the sphere's radius around the point where the line
from the light's centre through the sphere's centre meets the floor (the
horizontal plane through the sphere's lowest point, on which it rests).
The light the sphere focuses lands there: a light-glass-floor path, which
``path``'s next-event estimation cannot sample (its shadow ray stops at the
glass) and finds only when a BSDF-sampled path happens to hit the small
light through the sphere. Floor seen through the glass is not in the
region (its camera ray first meets the sphere). The study figure shows the
region over the reference.

**Equal time.** Our error at time ``t`` is the lower envelope of our points
(the least error reached by ``t`` over steps and display spp); path's is
the least error its renders reached by ``t`` (:func:`path_front`),
interpolated log-log (no extrapolation:
:func:`si_mitsuba.study.runner.error_at_time`). The aims (:data:`AIMS`):
the converged whole-image error within 2 % relative RMSE of ``path``, and
the caustic's error at most half of path's at every compared time from
30 s on (at the full scale; the quick scale's run ends earlier and reports
what it sees).

Path's renders and our checkpoints run interleaved, one after the other
(:func:`interleave`), so that a shared machine's changing load weighs on
both curves alike.

Writes per scene the piece ``curves_<scene>.json`` (path's curve, with one
EXR per spp of its first seed, and our points, with the converged image of
each display as EXR), the two reference halves, ``images_<scene>.png``
(the reference, our converged images, path at about our time, the region;
the caustic crops below) and ``error_time.png``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from experiments.display import balanced_spp
from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.scaffold import Scale, checkpoints, load_integrator
from si_mitsuba.study.timing import timed

SCENE_DIR = Path(__file__).resolve().parents[1] / "scenes"

DISPLAYS = ("nee", "patch")
"""The displays shown of one run: ``nee`` (the default: direct light by
next-event estimation, indirect from one BSDF sample reading the solution at
the next diffuse vertex) and ``patch`` (each visible diffuse point shows its
patch's mean, the caustic the transport carried there included)."""

CAUSTIC = ("glass-sphere", "light")
"""The caustic region's shapes (:func:`caustic_mask`): the glass sphere and
the light, by their XML ids."""


class SceneEntry(NamedTuple):
    """One scene of the study: its ``name``, its ``file`` (in this checkout's
    ``scenes/``, or an absolute path), its XML ``params``, its caustic
    region (:data:`CAUSTIC`, or None: none measured apart), the
    ``displays`` shown of its run (a subset of :data:`DISPLAYS`: a scene
    with glossy surfaces refuses ``patch``), ``overrides`` of the scale's
    fields for it (a dict) and whether the :data:`AIMS` are judged on it."""

    name: str
    file: str
    params: dict
    caustic: tuple | None = None
    displays: tuple = DISPLAYS
    overrides: dict | None = None
    aims: bool = True


def _scenes(res: int) -> tuple:
    """The scale's own scenes (:class:`SceneEntry`), in this checkout."""
    return (SceneEntry("cornell_spheres", "cornell_spheres.xml", {"resx": res, "resy": res, "spp": 4}, CAUSTIC),)


DATA_VARIABLE = "MITSUBA_DATA"
"""The environment variable naming the root of Mitsuba's scene collection
(a checkout of ``mitsuba-renderer/mitsuba-data``: ``scenes/``,
``tests/scenes/``, ``docs/scenes/``; the main job's ``--mitsuba-data``
sets it)."""

DATA_HOW = (
    f"get Mitsuba's scene collection (git clone https://github.com/mitsuba-renderer/mitsuba-data) and set "
    f"{DATA_VARIABLE} to its root, or pass --mitsuba-data DIR to scripts/main.sh"
)


def _collection(res: int, overrides: dict) -> tuple:
    """The glossy scenes of Mitsuba's collection the study measures, each
    :class:`SceneEntry` with its file relative to the collection's root (the
    material preview, a plastic shell over a diffuse core on a checkered
    floor under an environment map, at ``res`` pixels wide; four
    ``tests/scenes/bsdf_spheres`` scenes at their own 48 x 48: a rough glass
    sphere, four rough-plastic spheres, a normal-mapped anisotropic rough
    metal, a textured principled; each lit by an environment map, an area
    light and a point light). ``nee`` only (glossy surfaces refuse
    ``patch``); no aims judged (the issue's aims are the Cornell box's)."""
    spheres = "tests/scenes/bsdf_spheres"
    glossy = dict(displays=("nee",), overrides=overrides, aims=False)
    return (
        SceneEntry("matpreview", "scenes/matpreview/matpreview.xml", {"width": res, "height": res * 3 // 4}, **glossy),
        SceneEntry("roughdielectric", f"{spheres}/test_roughdielectric_path.xml", {}, **glossy),
        SceneEntry("roughplastic", f"{spheres}/test_roughplastic_linear_path.xml", {}, **glossy),
        SceneEntry("normalmap_roughconductor", f"{spheres}/test_normalmap_roughconductor_path.xml", {}, **glossy),
        SceneEntry("texturedprincipled", f"{spheres}/test_texturedprincipled1_path.xml", {}, **glossy),
    )


def collection_root() -> Path | None:
    """The collection's root from :data:`DATA_VARIABLE`, or None where it is
    unset or empty. A value that is not a folder is a
    :class:`~si_mitsuba.errors.StudyError` naming it."""
    value = os.environ.get(DATA_VARIABLE, "").strip()
    if not value:
        return None
    root = Path(value).expanduser()
    if not root.is_dir():
        from si_mitsuba.errors import StudyError

        raise StudyError(f"{DATA_VARIABLE}={value!r} is not a folder; {DATA_HOW}")
    return root


def scene_entries(sc) -> tuple[list, list]:
    """``(entries, skipped)``: the scale's scenes and those of its
    ``collection`` found under :func:`collection_root` (their files made
    absolute), and the names of the collection's scenes left out with why
    (no root, or a file missing there)."""
    entries, skipped = list(sc.scenes), []
    root = collection_root()
    for e in sc.collection:
        if root is None:
            skipped.append((e.name, f"{DATA_VARIABLE} is not set"))
        elif not (root / e.file).is_file():
            skipped.append((e.name, f"{root / e.file} is missing"))
        else:
            entries.append(e._replace(file=str(root / e.file)))
    return entries, skipped


@dataclass(frozen=True)
class NonDiffuseScale(Scale):
    """The study's scale: the scenes (:func:`_scenes`); the integrator's
    ``patches`` and ``lines`` (None: the pace rule); the run's ``steps``
    (checkpoints at ``per_decade`` per decade); the display spp at each
    checkpoint, the most spp of its balanced point, and the converged
    image's; the reference's spp (two halves);
    path's spp and seeds; and the scenes of Mitsuba's collection
    (:func:`_collection`, measured where :func:`collection_root` finds them,
    each at the scale with its ``overrides``)."""

    scenes: tuple
    patches: int
    lines: int | None
    steps: int
    per_decade: int
    display_spps: tuple
    balanced_max_spp: int
    converged_spp: int
    ref_spp: int
    path_spps: tuple
    path_seeds: int
    collection: tuple = ()


# The collection's scenes at the quick scale: small, short and few spp (the main job's time), so that their
# converged error is a 30-step mean's; the full scale and `main --steps` take them further.
QUICK_COLLECTION = dict(
    patches=4096,
    steps=30,
    display_spps=(4, 16),
    balanced_max_spp=256,
    converged_spp=64,
    ref_spp=512,
    path_spps=tuple(2**k for k in range(8)),
)


QUICK = NonDiffuseScale(
    scenes=_scenes(96),
    patches=16384,
    lines=None,
    steps=100,
    per_decade=2,
    display_spps=(4, 16, 64, 256),
    balanced_max_spp=4096,
    converged_spp=1024,
    ref_spp=4096,
    path_spps=tuple(2**k for k in range(11)),
    path_seeds=1,
    collection=_collection(48, QUICK_COLLECTION),
)
FULL = NonDiffuseScale(
    scenes=_scenes(256),
    patches=65536,
    lines=None,
    steps=3000,
    per_decade=4,
    display_spps=(4, 16, 64, 256),
    balanced_max_spp=16384,
    converged_spp=4096,
    ref_spp=16384,
    path_spps=tuple(2**k for k in range(14)),
    path_seeds=1,
    collection=_collection(
        128, dict(patches=16384, steps=1000, ref_spp=8192, path_spps=tuple(2**k for k in range(12)))
    ),
)

AIMS = (
    # (region, kind, seconds, bound): set for the full scale
    ("image", "converged", None, 0.02),  # the converged image within 2 % relative RMSE of path's reference
    ("caustic", "ratio_from", 30.0, 0.5),  # the caustic at most half of path's error at equal time from 30 s on
)


def scale(full: bool) -> NonDiffuseScale:
    return FULL if full else QUICK


# ------------------------------------------------------------ the caustic region
def caustic_mask(scene, sphere_id: str, light_id: str) -> np.ndarray:
    """The caustic region (H x W boolean) of the scene's first sensor: the
    pixels whose ray through the pixel's centre first meets the floor,
    the horizontal plane through the lowest point of shape ``sphere_id``,
    within the sphere's radius (half its box's extent) of the point where
    the line from the centre of shape ``light_id``'s box through the
    sphere's centre meets that plane. A missing shape, or a light not above
    the sphere, is a :class:`~si_mitsuba.errors.StudyError` naming it."""
    import mitsuba as mi

    from si_mitsuba.errors import StudyError

    shapes = {s.id(): s for s in scene.shapes()}
    for what, sid in (("sphere", sphere_id), ("light", light_id)):
        if sid not in shapes:
            named = ", ".join(sorted(repr(k) for k in shapes if k))
            raise StudyError(f"caustic_mask: the scene has no shape with id {sid!r} (the {what}); ids: {named}")
    box = shapes[sphere_id].bbox()
    centre, radius, floor = np.array(box.center()), 0.5 * float(box.extents()[0]), float(box.min[1])
    light = np.array(shapes[light_id].bbox().center())
    drop = light[1] - centre[1]
    if not drop > 0:
        raise StudyError(f"caustic_mask: the light {light_id!r} is not above the sphere {sphere_id!r}")
    spot = light + (centre - light) * (light[1] - floor) / drop  # on the floor
    sensor = scene.sensors()[0]
    W, H = (int(v) for v in sensor.film().crop_size())
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    pos = mi.Point2f(((jj + 0.5) / W).ravel(), ((ii + 0.5) / H).ravel())
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    p = np.asarray(si.p).reshape(3, -1)
    hit = np.asarray(si.is_valid()).ravel()
    on_floor = hit & (np.abs(p[1] - floor) < 1e-4 * max(1.0, abs(floor)))
    near = np.hypot(p[0] - spot[0], p[2] - spot[2]) < radius
    return (on_floor & near).reshape(H, W)


# ------------------------------------------------------------ references and metrics
def references(file: str, params: dict, sc: NonDiffuseScale, out: Path) -> dict:
    """The reference of a scene file (the module docstring):
    ``image`` (the average of the two halves), ``seconds`` (both halves'
    render time) and ``noise`` (``(A - B) / 2``, whose relative RMSE
    estimates the reference's own)."""
    from si_mitsuba.study.references import path_reference

    half = max(1, sc.ref_spp // 2)
    a, b = (path_reference(SCENE_DIR / file, spp=half, seed=s, params=params, cache_dir=out) for s in (0, 1))
    return from_halves(a.image, b.image, a.seconds + b.seconds)


def from_halves(a, b, seconds: float) -> dict:
    """The reference of two independent halves ``a`` and ``b`` (H x W x 3):
    ``image`` their average (float32), ``noise`` ``(a - b) / 2`` (float64),
    whose root mean square is that of the average's own error, and
    ``seconds``."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return {"image": (0.5 * (a + b)).astype(np.float32), "seconds": float(seconds), "noise": 0.5 * (a - b)}


def errors(image, reference, mask) -> dict:
    """The study's metrics of ``image``: ``rmse`` and ``l1`` (relative,
    whole image), ``caustic_rmse`` and ``caustic_l1`` on ``mask`` (None
    without one)."""
    from si_mitsuba.study.metrics import relative_l1, relative_rmse

    image = np.asarray(image, dtype=np.float64)
    out = {"rmse": relative_rmse(image, reference), "l1": relative_l1(image, reference)}
    out["caustic_rmse"] = None if mask is None else relative_rmse(image, reference, mask=mask)
    out["caustic_l1"] = None if mask is None else relative_l1(image, reference, mask=mask)
    return out


def net_error(error: float, floor: float) -> float:
    """``sqrt(error^2 - floor^2)`` (0 where the error is below the floor):
    an error against a reference whose own independent error is ``floor``,
    net of it."""
    return float(np.sqrt(max(error * error - floor * floor, 0.0)))


def reference_noise(ref: dict, mask) -> dict:
    """The reference's own relative errors (:func:`errors` of its noise
    estimate against it)."""
    return errors(ref["image"] + ref["noise"], ref["image"], mask)


# ------------------------------------------------------------ the two curves
def path_curve(scene_file: Path, params: dict, sc: NonDiffuseScale, reference, mask, out: Path):
    """Path's metrics at each spp of ``sc.path_spps`` per seed (2, 3, ...),
    with the render time (a warm-up render first, apart); the first seed's
    image at each spp is written as ``<stem>_path_spp<N>.exr``. A generator
    (:func:`interleave`): it yields after each spp and returns its dict."""
    from si_mitsuba.study.images import write_exr
    from si_mitsuba.study.references import load_scene, path_integrator, render_path

    scene = load_scene(scene_file, params)
    integrator = path_integrator(-1)
    _, compile_seconds = render_path(scene, integrator, 1, seed=1000, progress=False)
    rows = []
    for spp in sc.path_spps:
        for k, seed in enumerate(range(2, 2 + sc.path_seeds)):
            image, t = render_path(scene, integrator, spp, seed=seed, progress=False)
            rows.append({"spp": spp, "seed": seed, "seconds": t, **errors(image, reference, mask)})
            if k == 0:
                write_exr(out / f"{scene_file.stem}_path_spp{spp}.exr", image)
        yield
    return {"rows": rows, "compile_seconds": compile_seconds}


def median_curve(path: dict, field: str) -> tuple[list, list]:
    """``(seconds, error)`` of path's curve: the median over seeds at each spp."""
    t, e = [], []
    for spp in sorted({r["spp"] for r in path["rows"]}):
        rows = [r for r in path["rows"] if r["spp"] == spp and r[field] is not None]
        if rows:
            t.append(float(np.median([r["seconds"] for r in rows])))
            e.append(float(np.median([r[field] for r in rows])))
    return t, e


def path_front(path: dict, field: str) -> tuple[list, list]:
    """Path's curve as the study compares it: of :func:`median_curve`'s
    points in order of time, those below every faster one (the least error
    reached by that time, as for our points); a render slowed by the
    machine's load then does not bend the curve up."""
    t, e = median_curve(path, field)
    front_t, front_e = [], []
    for ti, ei in sorted(zip(t, e)):
        if not front_e or ei < front_e[-1]:
            front_t.append(ti)
            front_e.append(ei)
    return front_t, front_e


def si_curve(scene_file: Path, params: dict, sc: NonDiffuseScale, reference, mask, out: Path, displays=DISPLAYS):
    """Our points on ``scene_file``, per display of ``displays`` (one
    run; the ``patch`` display shows a copy of its mean): at each
    checkpoint and display spp the metrics with the steps' cumulative
    seconds and the display's, then the converged image (written as
    ``<stem>_si_<display>.exr``) and its metrics. A generator
    (:func:`interleave`): it yields after each checkpoint and returns its
    dict."""
    from si_mitsuba.study.images import write_exr
    from si_mitsuba.study.references import load_scene

    scene = load_scene(scene_file, params)
    integs = {d: load_integrator(lines=sc.lines, patches=sc.patches, display=d) for d in displays}
    main = integs[displays[0]]
    _, first = timed(lambda: main.step(scene, 1))  # atlas build and JIT compilation
    for integ in integs.values():
        integ.prepare(scene)
        timed(lambda i=integ: i.render_mean(scene, spp=1, seed=1))  # the display's compilation
    shown = {d: {"rows": []} for d in displays}
    done, elapsed = 1, 0.0

    def show(spps: dict, seed):
        for d, integ in integs.items():
            if spps.get(d) is None:
                continue
            if integ is not main:  # the same mean (public API)
                integ.iteration.set_state(main.iteration.state())
            image, t = timed(lambda i=integ, n=spps[d]: i.render_mean(scene, spp=n, seed=seed))
            row = {"steps": done, "spp": spps[d], "step_seconds": elapsed, "display_seconds": t}
            yield d, np.asarray(image), {**row, "seconds": elapsed + t, **errors(image, reference, mask)}

    for c in checkpoints(sc.steps, sc.per_decade):
        if c > done:
            _, t = timed(lambda n=c - done: main.step(scene, n))
            elapsed, done = elapsed + t, c
        for spp in sc.display_spps:
            for d, _, row in show(dict.fromkeys(displays, spp), c):
                shown[d]["rows"].append(row)
        # One balanced point: the display about as long as the steps so far (experiments.display's rule),
        # the split that pays once the display's noise is what is left.
        extra = {}
        for d in displays:
            last = shown[d]["rows"][-1]  # the largest fixed spp
            extra[d] = balanced_spp(elapsed, last["display_seconds"] / last["spp"], last["spp"], sc.balanced_max_spp)
        for d, _, row in show(extra, c):
            shown[d]["rows"].append({**row, "balanced": True})
        yield
    for d, image, row in show(dict.fromkeys(displays, sc.converged_spp), sc.steps + 1):
        write_exr(out / f"{scene_file.stem}_si_{d}.exr", image)
        shown[d]["converged"] = row
    return {
        "displays": shown,
        "first_step_seconds": first,
        "patches": main.atlas.count,
        "integrator": str(main),
    }


def interleave(*runs) -> list:
    """Advance the generators ``runs`` in turn, one yield each, until all
    are done; their return values. Path's renders and our steps then share
    the machine's load alike (a shared machine's load changes within a
    minute)."""
    results, live = [None] * len(runs), list(enumerate(runs))
    while live:
        for k, run in list(live):
            try:
                next(run)
            except StopIteration as stop:
                results[k] = stop.value
                live.remove((k, run))
    return results


def curves(scene_file: Path, params: dict, sc: NonDiffuseScale, reference, mask, out: Path, displays=DISPLAYS) -> dict:
    """Path's curve and ours on one scene, interleaved (:func:`interleave`):
    ``{"path": ..., "si": ...}``."""
    path, si = interleave(
        path_curve(scene_file, params, sc, reference, mask, out),
        si_curve(scene_file, params, sc, reference, mask, out, displays),
    )
    return {"path": path, "si": si}


# ------------------------------------------------------------ equal time
def points(si: dict) -> list:
    """Every point of one display: its checkpoints' and its converged image's."""
    return [*si["rows"], si["converged"]]


def envelope_at(seconds: float, rows, field: str) -> float:
    """The least ``field`` of ``rows`` reached by ``seconds`` of total time;
    nan before the first point."""
    errs = [r[field] for r in rows if r["seconds"] <= seconds and r[field] is not None]
    return min(errs) if errs else float("nan")


def equal_time(rows, path: dict, field: str, since: float = 0.0) -> list[tuple]:
    """``(t, ours, path's, ratio)`` at each of our points' times ``t >=
    since`` inside path's curve: our envelope by ``t`` against path's
    curve (:func:`path_front`) at ``t`` (log-log interpolation)."""
    from si_mitsuba.study.runner import error_at_time

    t_path, e_path = path_front(path, field)
    out = []
    for t in sorted({r["seconds"] for r in rows if r["seconds"] >= since}):
        theirs = error_at_time(t, t_path, e_path)
        ours = envelope_at(t, rows, field)
        if np.isfinite(theirs) and np.isfinite(ours) and theirs > 0:
            out.append((t, ours, theirs, ours / theirs))
    return out


def aim_rows(si: dict, path: dict, ref_noise: dict, full: bool) -> list[tuple]:
    """One row per aim of :data:`AIMS` that the scene has a region for:
    ``(aim, measured, verdict)``; at the quick scale the verdicts are
    indicative and a time aim the run does not reach is judged at the
    times it does reach."""
    out = []
    quick = "" if full else " (indicative: quick scale)"
    for region, kind, seconds, bound in AIMS:
        field = "rmse" if region == "image" else f"{region}_rmse"
        if si["converged"].get(field) is None:
            continue
        if kind == "converged":
            e, floor = si["converged"][field], ref_noise[field]
            beyond = net_error(e, floor)
            measured = (
                f"relative RMSE {e:.4f} after {si['converged']['steps']} steps at {si['converged']['spp']} spp; "
                f"the reference's own {floor:.4f}; beyond it {beyond:.4f}"
            )
            verdict = (
                "met" if e <= bound else "met beyond the reference's noise" if beyond <= bound else "missed"
            ) + quick
            out.append((f"{region}: converged relative RMSE <= {bound:g}", measured, verdict))
        else:
            pts = equal_time(points(si), path, field, since=seconds)
            aim = f"{region}: relative RMSE <= {bound:g} x path's at equal time from {seconds:g} s on"
            if not pts:
                pts = equal_time(points(si), path, field)
                if not pts:
                    out.append((aim, "no time at which both curves have a value", "out of this run's range"))
                    continue
                worst = max(pts, key=lambda p: p[3])
                measured = (
                    f"the run ends before {seconds:g} s; over {pts[0][0]:.2g}-{pts[-1][0]:.2g} s the ratio is "
                    f"{min(p[3] for p in pts):.2f}-{worst[3]:.2f} (at {pts[-1][0]:.2g} s: ours {pts[-1][1]:.4f}, "
                    f"path {pts[-1][2]:.4f})"
                )
                out.append(
                    (
                        aim,
                        measured,
                        "out of this run's range: " + ("met" if worst[3] <= bound else "missed") + " where measured",
                    )
                )
                continue
            worst = max(pts, key=lambda p: p[3])
            measured = (
                f"ratio at most {worst[3]:.2f} (at {worst[0]:.2g} s: ours {worst[1]:.4f}, path {worst[2]:.4f}) "
                f"over {pts[0][0]:.2g}-{pts[-1][0]:.2g} s"
            )
            out.append((aim, measured, ("met" if worst[3] <= bound else "missed") + quick))
    return out


# ------------------------------------------------------------ the study
def scene_results(entry: SceneEntry, sc: NonDiffuseScale, out: Path) -> dict:
    """Everything one scene gives: its reference, region, reference noise
    and the two curves (pieces, resumable), at the scale ``sc`` with the
    entry's ``overrides`` (``scale``: that scale)."""
    from si_mitsuba.study.references import load_scene
    from si_mitsuba.study.runner import run_pieces

    entry = SceneEntry(*entry)
    name, file, params, caustic = entry.name, entry.file, entry.params, entry.caustic
    sc = sc.replace(**(entry.overrides or {}))
    ref = references(file, params, sc, out)
    mask = None if caustic is None else caustic_mask(load_scene(SCENE_DIR / file, params), *caustic)
    if mask is not None and not mask.any():
        from si_mitsuba.errors import StudyError

        raise StudyError(f"{name}: the caustic region of {caustic} holds no pixel at this resolution")
    key = f"curves_{name}"
    pieces = {key: lambda key, ckpt: curves(SCENE_DIR / file, params, sc, ref["image"], mask, out, entry.displays)}
    # (the scene by its name within its folder: a collection moved elsewhere keeps its pieces)
    scene_id = file if not Path(file).is_absolute() else "/".join(Path(file).parts[-3:])
    settings = {key: {"scene": scene_id, "params": params, "caustic": caustic, "displays": list(entry.displays)}}
    (run,) = run_pieces(out, pieces, desc=f"non-diffuse {name}", scale=sc, settings=settings).values()
    return {
        "reference": ref,
        "mask": mask,
        "noise": reference_noise(ref, mask),
        "path": run["path"],
        "si": run["si"],
        "reused": run["reused"],
        "scale": sc,
        "entry": entry,
    }


def run(out: Path, full: bool) -> list[Section]:
    return run_scale(out, scale(full), full)


def run_scale(out: Path, sc: NonDiffuseScale, full: bool) -> list[Section]:
    """The study's section at the scale ``sc`` (``full``: whether its
    verdicts count, or are indicative)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    entries, skipped = scene_entries(sc)
    results = {e.name: scene_results(e, sc, out) for e in entries}
    figures = [_images(e.name, e.file, results[e.name], out) for e in entries]
    figures.append(_plot(entries, results, out))
    converged, timing, findings = [], [], []
    for e in entries:
        r = results[e.name]
        n = r["noise"]
        for d in e.displays:
            si = r["si"]["displays"][d]
            c = si["converged"]
            for region, field in (("image", "rmse"), ("caustic", "caustic_rmse")):
                if c[field] is None:
                    continue
                l1 = field.replace("rmse", "l1")
                converged.append(
                    (
                        e.name,
                        d,
                        region,
                        f"{c['steps']} / {c['spp']}",
                        f"{c[field]:.4f}",
                        f"{net_error(c[field], n[field]):.4f}",
                        f"{c[l1]:.4f}",
                        f"{n[field]:.4f}",
                        f"{n[l1]:.4f}",
                    )
                )
                for t, ours, theirs, ratio in _sampled(equal_time(points(si), r["path"], field)):
                    timing.append((e.name, d, region, f"{t:.2g}", f"{ours:.4f}", f"{theirs:.4f}", f"{ratio:.2f}"))
            if e.aims:
                for aim, measured, verdict in aim_rows(si, r["path"], n, full):
                    findings.append(Finding(f"{e.name}, {d} display: {aim}", measured, verdict))
    text = (
        "Stochastic iteration through ideal mirrors and glass (docs/design.md 5.14: lines continue through "
        "delta surfaces with the BSDF's weight, the display follows the camera path through them to the first "
        "diffuse vertex) against Mitsuba's path at max_depth -1. The reference is path at high spp as two "
        "independent halves; half their difference estimates the reference's own error, the floor under every "
        "measured error. Errors are relative RMSE, sqrt(sum (I-R)^2 / sum R^2), over the whole image and over "
        "the caustic region alone: the floor pixels within the glass sphere's radius of where the line from the "
        "light's centre through the sphere's centre meets the floor (the region is outlined in the figure). "
        "A point's time is the steps so far plus its display (each checkpoint at fixed spp and at one balanced "
        "spp, the display about as long as the steps); our curve is the least error reached by that time "
        "(any steps, any display spp), compared with path's at the same time. Two displays of one run: nee "
        "(the default) reads the solution only at the vertex after the visible point, so on the floor under the "
        "glass it gathers the caustic itself by its BSDF sample through the sphere, as path does; patch shows "
        "each visible patch's mean, which holds the caustic the lines carried through the glass. Glossy scenes "
        "of Mitsuba's collection (docs/design.md 5.15: the lines gather what a glossy surface reflects by "
        "BSDF-sampled chains, the camera paths go on through glossy vertices; nee only, patch being refused "
        "there): the material preview and four bsdf_spheres scenes, at the scale with the overrides of the "
        "converged table's steps / spp column. The converged table's 'beyond the reference' is "
        "sqrt(error^2 - reference's^2), the error net of the reference's own noise."
    )
    if skipped:
        text += (
            " Skipped this run: "
            + ", ".join(f"{name} ({why})" for name, why in skipped)
            + f"; to measure them, {DATA_HOW}."
        )
    return [
        Section(
            "Non-diffuse surfaces: mirrors, glass and glossy materials against path",
            text,
            figures,
            [
                Table(
                    "Converged error of the last mean at its converged spp, net of the reference's own error, "
                    "and the reference's",
                    (
                        "scene",
                        "display",
                        "region",
                        "steps / spp",
                        "rel. RMSE",
                        "beyond the reference",
                        "rel. L1",
                        "reference's RMSE",
                        "reference's L1",
                    ),
                    converged,
                ),
                Table(
                    "Equal time: our least relative RMSE by that time, path's at that time, their ratio",
                    ("scene", "display", "region", "seconds", "ours", "path", "ratio"),
                    timing,
                ),
            ],
            findings,
        )
    ]


def _sampled(points, most: int = 5) -> list:
    """At most ``most`` of ``points``, spread over them, the last included."""
    if len(points) <= most:
        return list(points)
    idx = np.unique(np.round(np.linspace(0, len(points) - 1, most)).astype(int))
    return [points[i] for i in idx]


# ------------------------------------------------------------ figures
def _equal_time_image(name_file: str, path: dict, seconds: float, out: Path) -> tuple[np.ndarray, int]:
    """Path's image (first seed) whose render time is nearest ``seconds``
    (log scale), and its spp."""
    from si_mitsuba.study.images import read_exr

    first = min(r["seed"] for r in path["rows"])
    rows = [r for r in path["rows"] if r["seed"] == first]
    best = min(rows, key=lambda r: abs(np.log(max(r["seconds"], 1e-9) / max(seconds, 1e-9))))
    image, _ = read_exr(out / f"{Path(name_file).stem}_path_spp{best['spp']}.exr")
    return image, best["spp"]


def _crop_box(mask) -> tuple[slice, slice]:
    ii, jj = np.nonzero(mask)
    H, W = mask.shape
    margin = max(3, (ii.max() - ii.min() + jj.max() - jj.min()) // 4)
    return (
        slice(max(0, ii.min() - margin), min(H, ii.max() + 1 + margin)),
        slice(max(0, jj.min() - margin), min(W, jj.max() + 1 + margin)),
    )


def _images(name: str, file: str, r: dict, out: Path) -> Figure:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba.study.images import read_exr, tone_map
    from si_mitsuba.study.output import save_figure

    mask = r["mask"]
    shown = r["si"]["displays"]
    displays = tuple(shown)
    c0 = shown[displays[0]]["converged"]
    theirs, spp = _equal_time_image(file, r["path"], c0["seconds"], out)
    panels = [(r["reference"]["image"], f"path reference ({r['reference']['seconds']:.0f} s)", None)]
    for d in displays:
        c = shown[d]["converged"]
        image, _ = read_exr(out / f"{Path(file).stem}_si_{d}.exr")
        title = f"ours, {d}: {c['steps']} steps, {c['spp']} spp ({c['seconds']:.1f} s)\nrel. RMSE {c['rmse']:.3f}"
        panels.append((image, title, c.get("caustic_rmse")))
    path_title = f"path {spp} spp, about our time\nrel. RMSE {_path_error(r['path'], spp, 'rmse'):.3f}"
    panels.append((theirs, path_title, _path_error(r["path"], spp, "caustic_rmse")))
    cols = len(panels) + (mask is not None)
    rows = 2 if mask is not None else 1
    ratios = [1.0]
    if mask is not None:
        rs, cs = _crop_box(mask)
        ratios.append(max(0.3, (rs.stop - rs.start) / (cs.stop - cs.start)))
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(3.2 * cols, 3.4 * sum(ratios) + 0.6),
        layout="constrained",
        squeeze=False,
        gridspec_kw={"height_ratios": ratios},
    )
    for ax, (img, title, _) in zip(axes[0], panels):
        ax.imshow(tone_map(img))
        ax.set_title(title, fontsize=9)
    if mask is not None:
        ax = axes[0][-1]
        ax.imshow(tone_map(r["reference"]["image"]))
        ax.contour(mask, levels=[0.5], colors="cyan", linewidths=1.0)
        ax.set_title(f"caustic region ({int(mask.sum())} pixels)", fontsize=9)
        for k, (ax, (img, _, e)) in enumerate(zip(axes[1], panels)):
            ax.imshow(tone_map(img[rs, cs]), interpolation="nearest")
            ax.contour(mask[rs, cs], levels=[0.5], colors="cyan", linewidths=0.8)
            ax.set_title("reference, caustic crop" if k == 0 else f"caustic rel. RMSE {e:.3f}", fontsize=9)
        axes[1][-1].axis("off")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    path = save_figure(fig, out / f"images_{name}.png")
    caustic = ", and the caustic region; below, the caustic crop of each" if mask is not None else ""
    return Figure(
        path,
        f"{name}: path's reference, our converged images ({', '.join(displays)} displays of one run) and path at "
        f"about the {displays[0]} image's total time{caustic}.",
    )


def _path_error(path: dict, spp: int, field: str) -> float:
    first = min(r["seed"] for r in path["rows"])
    return next(r[field] for r in path["rows"] if r["spp"] == spp and r["seed"] == first)


PLOT_COLUMNS = 4


def _plot(entries, results: dict, out: Path) -> Figure:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba.study.output import save_figure

    panels = [
        (e.name, region, field)
        for e in entries
        for region, field in (("whole image", "rmse"), ("caustic region", "caustic_rmse"))
        if field == "rmse" or e.caustic is not None
    ]
    cols = min(len(panels), PLOT_COLUMNS)
    rows_ = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(5.5 * cols, 4.6 * rows_ + 0.8), layout="constrained", squeeze=False)
    for ax in axes.ravel()[len(panels) :]:
        ax.axis("off")
    for ax, (name, region, field) in zip(axes.ravel(), panels):
        r = results[name]
        sc = r["scale"]
        ax.loglog(*median_curve(r["path"], field), "ko", ms=3, label="path, each spp")
        ax.loglog(*path_front(r["path"], field), "k-", lw=1.8, label="path, least by then")
        for d, colour in zip(DISPLAYS, ("tab:blue", "tab:orange")):
            if d not in r["si"]["displays"]:
                continue
            rows = r["si"]["displays"][d]["rows"]
            for spp, marker in zip(sc.display_spps, "os^vD"):
                pts = sorted((p["seconds"], p[field]) for p in rows if p["spp"] == spp and not p.get("balanced"))
                faint = {"ms": 3, "lw": 0.7, "alpha": 0.45, "color": colour}
                ax.loglog(*zip(*pts), marker=marker, label=f"{d}, {spp} spp", **faint)
            pts = sorted((p["seconds"], p[field]) for p in rows if p.get("balanced"))
            if pts:
                ax.loglog(*zip(*pts), "D", color=colour, ms=5, label=f"{d}, display time = steps")
            every = points(r["si"]["displays"][d])
            env = sorted({p["seconds"] for p in every})
            least = [envelope_at(t, every, field) for t in env]
            ax.loglog(env, least, "-", color=colour, lw=2, label=f"{d}, least by then")
            c = r["si"]["displays"][d]["converged"]
            ax.loglog([c["seconds"]], [c[field]], "*", color=colour, mec="k", ms=11, label=f"{d}, {c['spp']} spp last")
        ax.axhline(r["noise"][field], color="gray", ls=":", label="reference's own error")
        ax.set_title(f"{name}: {region}")
        ax.set_xlabel("total wall time (s)")
        ax.set_ylabel("relative RMSE vs path reference")
        ax.grid(True, which="both", alpha=0.25)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=6, fontsize=8)
    path = save_figure(fig, out / "error_time.png")
    return Figure(
        path,
        "Relative RMSE against total wall time, whole image (each scene) and caustic region (the Cornell box's): "
        "ours (steps plus display, "
        "each display and display spp, and the least error reached by then; the star: the last mean at the "
        "converged spp) beside path at powers of two spp (each render, and the least error reached by then); "
        "dotted: the reference's own error.",
    )


def with_collection(sc: NonDiffuseScale, **changes) -> NonDiffuseScale:
    """``sc`` with the entries of its ``collection`` given ``changes`` to
    their overrides (the scale's own scenes left as they are)."""
    entries = tuple(e._replace(overrides={**(e.overrides or {}), **changes}) for e in sc.collection)
    return sc.replace(collection=entries)


def main(argv=None) -> None:
    """Run the study outside the main job, at the quick (or ``--full``)
    scale with ``--steps`` and path's largest spp changed (for the
    collection's scenes ``--collection-steps``, ``--collection-spp``,
    ``--collection-ref-spp``, ``--collection-path-max-spp`` and
    ``--collection-patches``; the
    collection from ``--mitsuba-data`` or :data:`DATA_VARIABLE`), and print
    its findings and tables."""
    import argparse

    ap = argparse.ArgumentParser(description="The non-diffuse study at a changed scale; prints findings and tables.")
    ap.add_argument("out", type=Path, help="output folder (pieces, references, figures)")
    ap.add_argument("--full", action="store_true", help="start from the full scale instead of the quick one")
    ap.add_argument("--steps", type=int, help="steps of the run")
    ap.add_argument("--path-max-spp", type=int, help="path's largest spp (powers of two from 1)")
    ap.add_argument("--mitsuba-data", type=Path, help=f"the root of Mitsuba's scene collection (else ${DATA_VARIABLE})")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="only these scenes (by name)")
    ap.add_argument("--collection-steps", type=int, help="steps of the collection scenes' runs")
    ap.add_argument("--collection-spp", type=int, help="the collection scenes' converged spp")
    ap.add_argument("--collection-ref-spp", type=int, help="the collection scenes' reference spp (two halves)")
    ap.add_argument("--collection-path-max-spp", type=int, help="path's largest spp on the collection scenes")
    ap.add_argument("--collection-patches", type=int, help="the collection scenes' patch budget")
    args = ap.parse_args(argv)
    if args.mitsuba_data is not None:
        os.environ[DATA_VARIABLE] = str(args.mitsuba_data)
    sc = scale(args.full)
    if args.steps is not None:
        sc = sc.replace(steps=args.steps)
    if args.path_max_spp is not None:
        sc = sc.replace(path_spps=_powers(args.path_max_spp))
    for value, field in (
        (args.collection_steps, "steps"),
        (args.collection_spp, "converged_spp"),
        (args.collection_ref_spp, "ref_spp"),
        (None if args.collection_path_max_spp is None else _powers(args.collection_path_max_spp), "path_spps"),
        (args.collection_patches, "patches"),
    ):
        if value is not None:
            sc = with_collection(sc, **{field: value})
    if args.only:
        keep = set(args.only)
        sc = sc.replace(
            scenes=tuple(e for e in sc.scenes if e.name in keep),
            collection=tuple(e for e in sc.collection if e.name in keep),
        )
    for section in run_scale(args.out, sc, args.full):
        for f in section.findings:
            print(f"{f.claim}\n    {f.measured}\n    -> {f.verdict}")
        for t in section.tables:
            print(f"\n{t.caption}\n  " + " | ".join(t.header))
            for row in t.rows:
                print("  " + " | ".join(str(c) for c in row))


def _powers(most: int) -> tuple:
    """The powers of two from 1 to ``most``."""
    return tuple(2**k for k in range(int(np.log2(most)) + 1))


if __name__ == "__main__":
    main()
