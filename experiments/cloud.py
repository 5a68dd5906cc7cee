"""Study: the cloud of the paper's Fig. 7 (scenes/cloud.xml), stochastic
iteration in a participating medium against Mitsuba's ``volpath``; and the
same cloud in the sun (scenes/cloud_sun.xml: Henyey-Greenstein scattering
on direction bins, a directional sun entering as first-shot light).

Fig. 7: the cloud after 10, 50 and 90 iterations and the converged image,
for a good generator (``pcg32``) and for the paper's ``rand`` and
``halton``. Beside it, the relative L1 error of the displayed mean against
a ``volpath`` reference (full depth, cached as EXR with its settings in the
header) against the number of iterations and against wall time, with
``volpath``'s own error against its render time on the same axes.

The transport is :class:`~si_mitsuba.transport.operators.media.MediaTransport` (voxels
of the cloud's density grid coupled with the light's patches) iterated by
:class:`~si_mitsuba.transport.iteration.stochastic.StochasticIteration` with the
generator as its nested sampler (one lane, ``advance()`` per step), and
shown through the sensor by :func:`~si_mitsuba.transport.operators.media.view_radiance`
(box-filtered over ``per_pixel`` uniform positions per pixel, as the film).
The mean keeps every iterate (no burn-in), as in the paper, so the early
images are darker than the converged one: the light has not yet been
scattered often enough.

The two scenes are two runs of the same study (``SKY`` and ``SUN``, their
settings in :func:`scale`), the sun's in the subfolder ``sun/``. Each
generator's run is one resumable piece (:func:`runner.run_pieces`):
its JSON (errors, times) and its images are written when it is done and
reused when the study runs again.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study import scaffold
from si_mitsuba.study.output import digest, read_json_or_none, save_figure, write_json
from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.timing import timed

SCENES = Path(__file__).resolve().parents[1] / "scenes"
SCENE = SCENES / "cloud.xml"
SUN_SCENE = SCENES / "cloud_sun.xml"
SKY, SUN = "sky", "sun"
GENERATORS = ("pcg32", "rand", "halton")
COLORS = scaffold.COLORS
FIG7_STEPS = (10, 50, 90)
# The step counts at which a curve is measured, besides 1 and the last step.
CHECKPOINTS = (2, 5, 20, 200, 500, *FIG7_STEPS)
# Display rays per pixel: the view's own noise stays well below the errors
# studied (measured on the cloud: 4 rays per pixel move the error by < 0.2 %).
PER_PIXEL = 4


@dataclass(frozen=True)
class CloudScale(scaffold.Scale):
    """The study's scale: the voxel grid's resolution, directions per step,
    steps, image width, light patches, the volpath reference's spp and
    volpath's curve (spp, seeds), and the scene file in scenes/."""

    resolution: int
    directions: int
    steps: int
    width: int
    patches: int
    ref_spp: int
    volpath_spps: tuple
    volpath_seeds: int
    scene: str = SCENE.name


SCALES = {
    (SKY, False): CloudScale(
        resolution=32,
        directions=16,
        steps=300,
        width=32,
        patches=64,
        ref_spp=16384,
        volpath_spps=tuple(2**k for k in range(13)),
        volpath_seeds=2,
    ),
    (SKY, True): CloudScale(
        resolution=32,
        directions=128,
        steps=1000,
        width=64,
        patches=64,
        ref_spp=65536,
        volpath_spps=tuple(2**k for k in range(15)),
        volpath_seeds=4,
    ),
    (SUN, False): CloudScale(
        scene=SUN_SCENE.name,
        resolution=16,
        directions=16,
        steps=300,
        width=32,
        patches=64,
        ref_spp=16384,
        volpath_spps=tuple(2**k for k in range(13)),
        volpath_seeds=2,
    ),
    (SUN, True): CloudScale(
        scene=SUN_SCENE.name,
        resolution=32,
        directions=64,
        steps=500,
        width=64,
        patches=64,
        ref_spp=65536,
        volpath_spps=tuple(2**k for k in range(15)),
        volpath_seeds=4,
    ),
}


def scale(full: bool, lighting: str = SKY) -> CloudScale:
    """The study's settings. Quick: 32^3 voxels (the file's own) but 16
    directions per step (the paper: 128) and a 32 x 32 image. The sun's
    Henyey-Greenstein cloud keeps 96 direction bins per voxel, so a step
    costs several times the isotropic one, and more so at 32^3: its quick
    run resamples the grid to 16^3."""
    return SCALES[(lighting, bool(full))]


def scene_file(sc: CloudScale) -> Path:
    """The scene of a run: ``sc.scene`` in scenes/, by default cloud.xml."""
    return SCENES / sc.scene


def scene_params(sc: dict) -> dict:
    return {"width": sc.width}


def check_scale(sc) -> CloudScale:
    """``sc`` (a :class:`CloudScale` or a mapping) checked: every entry
    there, the scene file there, enough steps for Fig. 7."""
    try:
        sc = CloudScale.of(sc)
    except ValueError as e:
        raise ValueError(f"cloud study scale: {e}") from None
    if not scene_file(sc).is_file():
        raise ValueError(f"cloud study scale: scene {scene_file(sc)} does not exist")
    if int(sc.steps) < max(FIG7_STEPS):
        raise ValueError(f"cloud study scale: steps must be >= {max(FIG7_STEPS)} (Fig. 7), got {sc.steps}")
    return sc


# ------------------------------------------------------------ references
def volpath_integrator():
    import mitsuba as mi

    return mi.load_dict({"type": "volpath", "max_depth": -1})


def volpath_reference(sc: dict, out: Path) -> tuple[np.ndarray, float]:
    """``(image, seconds)``: ``volpath`` at ``ref_spp``, cached in ``out`` as
    EXR; reused only when the header's scene hash, parameters, spp and
    Mitsuba version all match."""
    import mitsuba as mi

    from si_mitsuba.study.images import write_exr
    from si_mitsuba.study.references import load_scene, params_text, read_cached_image, render_path, scene_hash

    params = scene_params(sc)
    header = {
        "si_mitsuba.integrator": "volpath",
        "si_mitsuba.max_depth": "-1",
        "si_mitsuba.spp": str(sc.ref_spp),
        "si_mitsuba.seed": "0",
        "si_mitsuba.variant": mi.variant(),
        "si_mitsuba.mitsuba_version": mi.__version__,
        "si_mitsuba.scene_hash": scene_hash(scene_file(sc)),
        "si_mitsuba.params": params_text(params),
    }
    key = hashlib.sha256(repr(sorted(header.items())).encode()).hexdigest()[:12]
    path = out / f"cloud_volpath_spp{sc.ref_spp}_{key}.exr"
    cached = read_cached_image(path, header)
    if cached is not None:
        return cached[0], float(cached[1]["si_mitsuba.seconds"])
    scene = load_scene(scene_file(sc), params)
    image, seconds = render_path(scene, volpath_integrator(), sc.ref_spp, seed=0)
    write_exr(path, image, {**header, "si_mitsuba.seconds": repr(seconds)})
    return image, seconds


def volpath_curve(sc: dict, reference: np.ndarray, out: Path) -> dict:
    """``volpath``'s relative L1 error against ``reference`` and its render
    time at each of ``volpath_spps``, median over seeds 1.. (the reference
    is seed 0); a warm-up render takes the JIT compilation apart."""
    from si_mitsuba.study.metrics import relative_l1
    from si_mitsuba.study.references import load_scene, render_path

    file = out / "volpath_curve.json"
    settings = {
        "spps": list(sc.volpath_spps),
        "seeds": int(sc.volpath_seeds),
        "reference_sha256": hashlib.sha256(np.ascontiguousarray(reference, np.float32).tobytes()).hexdigest(),
    }
    cached = read_json_or_none(file)
    if isinstance(cached, dict) and cached.get("settings") == settings:
        return cached
    scene = load_scene(scene_file(sc), scene_params(sc))
    integ = volpath_integrator()
    _, compile_seconds = render_path(scene, integ, 1, seed=9999, progress=False)
    err, sec = [], []
    for spp in settings["spps"]:
        runs = [render_path(scene, integ, spp, seed=s, progress=False) for s in range(1, 1 + settings["seeds"])]
        err.append(float(np.median([relative_l1(img, reference) for img, _ in runs])))
        sec.append(float(np.median([t for _, t in runs])))
    result = {"settings": settings, "median_error": err, "median_seconds": sec, "compile_seconds": compile_seconds}
    write_json(file, result)
    return result


# ------------------------------------------------------------ one run
def display(op, it, rays, shape, per_pixel: int = PER_PIXEL) -> np.ndarray:
    """The iteration's mean seen through the sensor, H x W x 3."""
    from si_mitsuba.transport.operators.media import view_radiance

    H, W = shape
    img = np.asarray(view_radiance(op, it.mean32(), rays)).T
    return img.reshape(H * W, per_pixel, 3).mean(axis=1).reshape(H, W, 3)


def make_sampler(gen: str, seed: int = 1):
    import mitsuba as mi

    s = mi.load_dict(scaffold.sampler(gen, seed))
    s.seed(0, 1)
    return s


def run_piece(sc: CloudScale, gen: str, reference: np.ndarray, out: Path):
    """The piece of one generator: ``steps`` steps, the error of the
    displayed mean at the :data:`CHECKPOINTS`, the Fig. 7 images."""

    def compute(key, checkpoint):
        from si_mitsuba.study.images import write_exr, write_png
        from si_mitsuba.study.metrics import relative_l1
        from si_mitsuba.study.references import load_scene
        from si_mitsuba.transport.atlas.build import build_atlas
        from si_mitsuba.transport.display.displays import camera_rays
        from si_mitsuba.transport.iteration.stochastic import StochasticIteration
        from si_mitsuba.transport.media.volume import VolumeElements
        from si_mitsuba.transport.operators.media import MediaTransport

        scene = load_scene(scene_file(sc), scene_params(sc))
        t0 = time.perf_counter()
        atlas = build_atlas(scene, patches=sc.patches, first_shot=False)  # the medium takes the first shot
        op = MediaTransport(scene, atlas, VolumeElements(scene, resolution=sc.resolution), directions=sc.directions)
        it = StochasticIteration(op.emission())
        setup = time.perf_counter() - t0
        sampler = make_sampler(gen)
        rays, shape = camera_rays(scene, PER_PIXEL)
        steps = int(sc.steps)
        at = scaffold.checkpoints(steps, None, CHECKPOINTS)
        rec = {
            "generator": gen,
            "at": [],
            "seconds": [],
            "error": [],
            "view_seconds": [],
            "setup_seconds": setup,
            "first_step_seconds": None,
            "voxels": op.volume.count,
            "patches": op.patches,
            "lines": op.lines,
            "directions": op.directions,
        }
        total = 0.0
        for m in range(1, steps + 1):
            _, dt = timed(lambda: it.step(op, sampler, 1))
            if m == 1:
                rec["first_step_seconds"] = dt  # JIT compilation: kept apart
            else:
                total += dt
            if m in at:
                img, view = timed(lambda: display(op, it, rays, shape))
                rec["view_seconds"].append(view)
                rec["at"].append(m)
                rec["seconds"].append(total)
                rec["error"].append(relative_l1(img, reference))
                if m in FIG7_STEPS or m == steps:
                    name = f"{gen}_{m}"
                    write_exr(
                        out / f"{name}.exr",
                        img,
                        {
                            "si_mitsuba.generator": gen,
                            "si_mitsuba.steps": m,
                            "si_mitsuba.directions": op.directions,
                            "si_mitsuba.voxels": op.volume.count,
                        },
                    )
                    write_png(out / f"{name}.png", img)
        return rec

    return compute


def run_curves(out: Path, sc: CloudScale | dict, progress: bool = True) -> tuple[dict, np.ndarray, float, dict]:
    """Every generator's piece, the reference and ``volpath``'s curve."""
    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.runner import run_pieces

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = check_scale(sc)
    reference, ref_seconds = volpath_reference(sc, out)
    vcurve = volpath_curve(sc, reference, out)
    # The pieces' folder is named by the settings and the reference, so a
    # changed scale never reuses curves measured against another reference.
    reference_sha = vcurve["settings"]["reference_sha256"]
    key = digest({"scale": sc.as_dict(), "reference_sha256": reference_sha})[:12]
    pieces = {gen: run_piece(sc, gen, reference, out / "images") for gen in GENERATORS}
    (out / "images").mkdir(exist_ok=True)
    settings = {gen: {"generator": gen, "seed": 1, "reference_sha256": reference_sha} for gen in GENERATORS}
    results = run_pieces(out / f"curves_{key}", pieces, desc="cloud", progress=progress, scale=sc, settings=settings)
    return results, reference, ref_seconds, vcurve


# ------------------------------------------------------------ figures
def _fig7(out: Path, sc: dict, reference: np.ndarray) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba.study.images import read_exr, tone_map

    cols = [*FIG7_STEPS, sc.steps]
    fig, axes = plt.subplots(len(GENERATORS), len(cols) + 1, figsize=(2.4 * (len(cols) + 1), 2.5 * len(GENERATORS)))
    for r, gen in enumerate(GENERATORS):
        for c, m in enumerate(cols):
            img, _ = read_exr(out / "images" / f"{gen}_{m}.exr")
            axes[r, c].imshow(tone_map(img))
            axes[r, c].set_title(f"{gen}, {m} it." + (" (converged)" if m == sc.steps else ""), fontsize=8)
        axes[r, -1].imshow(tone_map(reference))
        axes[r, -1].set_title(f"volpath {sc.ref_spp} spp", fontsize=8)
    for ax in axes.ravel():
        ax.set_axis_off()
    fig.tight_layout()
    return save_figure(fig, out / "fig7.png")


def _curves_plot(out: Path, results: dict, vcurve: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for gen in GENERATORS:
        r = results[gen]
        a.loglog(r["at"], r["error"], "-o", ms=3, color=COLORS[gen], label=gen)
        b.loglog(_wall(r), r["error"], "-o", ms=3, color=COLORS[gen], label=f"SI {gen}")
    b.loglog(vcurve["median_seconds"], vcurve["median_error"], "k-s", ms=3, label="volpath (median)")
    a.set_xlabel("iterations")
    b.set_xlabel("wall time, s (steps after the first + one display; JIT compile excluded)")
    a.set_ylabel("relative L1 error vs volpath reference")
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out / "cloud_error.png")


def _wall(rec: dict) -> np.ndarray:
    """Wall time at each checkpoint: the steps after the first, plus one
    display (the median display time after the first, which compiles)."""
    views = rec["view_seconds"][1:] or rec["view_seconds"]
    return np.asarray(rec["seconds"]) + float(np.median(views))


def error_at(rec: dict, step: int) -> float:
    return float(rec["error"][rec["at"].index(step)])


def run(out: Path, full: bool) -> list[Section]:
    out = Path(out)
    return [_section(out, full, SKY), _section(out / "sun", full, SUN)]


_LIGHTING = {
    SKY: (
        f"The procedural cloud ({SCENE.name}: albedo 0.9, isotropic scattering, density scale 12, constant sky "
        "0.3 and an area light above)",
        "tests/test_media.py measured 1.7 % for the 32^3 voxels against volpath.",
    ),
    SUN: (
        f"The same cloud in the sun ({SUN_SCENE.name}: albedo 0.9, Henyey-Greenstein g = 0.6 on 96 direction "
        "bins per voxel, a directional sun of irradiance 3 shining from behind the cloud towards the camera, "
        "constant sky 0.1). The sun is a delta emitter that no line can hit: it enters as first-shot light, "
        "scattered once into every voxel's bins by shadow rays through the voxels' transmittance, and the "
        "display takes that first shot in the exact view direction (a forward lobe narrower than a bin stays "
        "sharp)",
        "at the quick scale's 16^3 voxels the voxels are the floor, not the bins: after 120-150 steps "
        "(D = 16, 16384-spp reference) 5.0 % with 16^3 voxels and 4 bins per cube face, 4.9 % with 6 bins "
        "(216), 5.5 % with 2 (24), and 2.0 % with the file's own 32^3 voxels and 4 bins; "
        "tests/test_media_phase.py measured 5.5 % with 4 bins and 3.4 % with 8 (300 steps) on a sun-lit "
        "HG ball (g = 0.6, against the sun), 2.2 % for the same ball isotropic.",
    ),
}


def _section(out: Path, full: bool, lighting: str) -> Section:
    from si_mitsuba.study.runner import error_at_time

    sc = scale(full, lighting)
    results, reference, ref_seconds, vcurve = run_curves(out, sc)
    f7 = _fig7(out, sc, reference)
    fc = _curves_plot(out, results, vcurve)

    rows, t_rows = [], []
    for gen in GENERATORS:
        r = results[gen]
        rows.append(
            (
                gen,
                *[error_at(r, m) for m in FIG7_STEPS],
                error_at(r, sc.steps),
                r["seconds"][-1] / max(r["at"][-1] - 1, 1),
                float(r["first_step_seconds"]),
            )
        )
        # At the wall time of each Fig. 7 checkpoint and of the last step
        # (where volpath's curve reaches that far: no extrapolation).
        w = _wall(r)
        for m in (*FIG7_STEPS, sc.steps):
            T = float(w[r["at"].index(m)])
            si_T = error_at(r, m)
            vp_T = error_at_time(T, vcurve["median_seconds"], vcurve["median_error"])
            if np.isfinite(vp_T):
                t_rows.append(
                    (gen, m, T, si_T, vp_T, vp_T / si_T, "SI" if si_T < vp_T else ("volpath" if vp_T < si_T else "-"))
                )
    write_json(
        out / "summary.json",
        {
            "scale": sc.as_dict(),
            "fig7": rows,
            "equal_time": t_rows,
            "reference_seconds": ref_seconds,
            "volpath_compile_seconds": vcurve["compile_seconds"],
        },
    )
    r0 = results[GENERATORS[0]]
    own = r0["voxels"] == 32**3
    grid = "the cloud file's own 32^3 grid" if own else "resampled from the file's 32^3 grid"
    scale_note = (
        f"{'the paper' if full else 'quick'} scale: {r0['voxels']} voxels ({grid}), "
        f"{sc.directions} directions per iteration"
        + ("" if full else " (the paper: 128)")
        + f", {r0['lines']}x{r0['lines']} lines per direction and sense, {r0['patches']} light patches, "
        f"{sc.width}x{sc.width} image, display {PER_PIXEL} rays per pixel"
    )
    scene_text, measured = _LIGHTING[lighting]
    text = (
        f"{scene_text}, {scale_note}. Reference: Mitsuba's volpath, full depth, {sc.ref_spp} spp "
        f"({ref_seconds:.1f} s). The mean keeps every iterate from the first (as in the paper), so after 10 "
        "iterations it still lacks the light of the later scattering orders and looks darker. The error "
        "levels off where the voxels' discretization (and the reference's noise) dominate; "
        f"{measured} Wall time: step times "
        "after the first (JIT) plus one display of the mean; volpath's time is its render time."
    )
    ratios = [row[5] for row in t_rows]
    if ratios:
        lead = "volpath" if max(ratios) < 1 else ("stochastic iteration" if min(ratios) > 1 else "neither method")
        text += (
            f"\n\nReading: at equal wall time volpath's error is {min(ratios):.2f} to {max(ratios):.2f} times "
            f"stochastic iteration's over these checkpoints ({lead} ahead throughout). A step's cost grows "
            "with the lines times the voxels they cross, not with the image (only the display does), so larger "
            "images should move the balance towards stochastic iteration (not measured here) and finer "
            "voxels away from it (benchmarks/bench_media.py measures the step cost). "
            "After 10 iterations the generators differ "
            + ", ".join(f"{g}: {error_at(results[g], 10):.2%}" for g in GENERATORS)
            + f"; after {sc.steps}: "
            + ", ".join(f"{g}: {error_at(results[g], sc.steps):.2%}" for g in GENERATORS)
            + "."
        )
    tables = [
        Table(
            "Fig. 7: relative L1 error of the displayed mean vs volpath",
            (
                "generator",
                *[f"after {m}" for m in FIG7_STEPS],
                f"after {sc.steps} (converged)",
                "s per step",
                "first step (s)",
            ),
            rows,
        ),
        Table(
            "Equal time: SI's error after m iterations (wall time T) and volpath's at the same T "
            "(its curve interpolated log-log; rows only where volpath's curve reaches T)",
            ("generator", "m", "T (s)", "SI at T", "volpath at T", "volpath / SI", "wins at T"),
            t_rows,
        ),
    ]
    figs = [
        Figure(
            f7,
            f"Fig. 7, {scale_note}: the cloud after 10, 50 and 90 iterations and after "
            f"{sc.steps} (converged), per generator, beside the volpath reference.",
        ),
        Figure(
            fc,
            "The error of the displayed mean against the volpath reference against iterations (left) "
            "and wall time (right), with volpath's own error against its render time (median over "
            f"{sc.volpath_seeds} seeds).",
        ),
    ]
    title = (
        "Cloud: stochastic iteration in a participating medium (Fig. 7)"
        if lighting == SKY
        else "Cloud in the sun: Henyey-Greenstein scattering and first-shot sunlight in the medium"
    )
    return Section(title, text, figs, tables, findings=findings(lighting, results, sc.steps, t_rows))


def findings(lighting: str, results: dict, steps: int, t_rows) -> list[Finding]:
    """The cloud's claims: every generator converges alike in the medium,
    and who wins at equal time (from the pieces and the equal-time rows)."""
    final = {g: error_at(results[g], steps) for g in GENERATORS}
    spread = max(final.values()) / min(final.values())
    where = "the cloud" if lighting == SKY else "the cloud in the sun"
    out = [
        Finding(
            f"Fig. 7: stochastic iteration converges in {where} with a good generator, rand and Halton alike",
            f"after {steps} iterations: " + ", ".join(f"{g} {e:.2%}" for g, e in final.items()),
            "confirmed" if spread < 1.5 else "not confirmed",
        )
    ]
    ratios = [row[5] for row in t_rows]
    if ratios:
        lead = "volpath ahead" if max(ratios) < 1 else "SI ahead" if min(ratios) > 1 else "mixed"
        out.append(
            Finding(
                f"At equal time in {where}, which method has the lower error?",
                f"volpath's error is {min(ratios):.2f}-{max(ratios):.2f}x stochastic iteration's",
                lead,
            )
        )
    return out
