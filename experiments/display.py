"""Study: the image of the patch solution against path tracing at equal
total time.

For each scene (the Cornell box, the Sierpinski scene, a closed bright
interior) one run of the ``stochastic_iteration`` integrator with the
default display ``nee`` (direct light by next-event estimation with MIS,
indirect light from the solution: ``si_mitsuba.transport.display.displays``) and,
beside it, the paper's plain ``patch`` display of the same run, and a twin
run with display ``smooth`` (direct light by next-event estimation, the
patches' own indirect light interpolated between neighbouring patches): the
same transport sampler and seed, so the same iterates, whose steps also
carry the direct part apart, which the twin's step times include. At each
checkpoint of steps the mean is shown at a few display spp; a point's time
is the synchronised wall time of the steps so far plus that of its display
(the first step and a warm-up display, which hold the JIT compilation, are
timed apart, as path's warm-up render is). Mitsuba's ``path`` (full depth)
gives the error-against-time curve at powers of two spp (median over
seeds), and the reference is ``path`` at high spp
(``si_mitsuba.study.references``). The crossing time is the first point of
the lower envelope of the stochastic-iteration points below path's curve at
the same time (``error_at_time``, log-log interpolation, no extrapolation).

Writes one piece per scene (``si_<scene>.json``), the references and path
curves, ``error_time.png`` and the images of the last checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.scaffold import Scale, checkpoints, load_integrator
from si_mitsuba.study.timing import timed

SCENES = Path(__file__).resolve().parents[1] / "scenes"
DISPLAYS = ("nee", "smooth", "patch")
# The run each display shows: patch shows nee's mean; smooth its own twin's (module docstring).
_RUN_OF = {"nee": "nee", "patch": "nee", "smooth": "smooth"}


@dataclass(frozen=True)
class DisplayScale(Scale):
    """The study's scale: per scene ``(name, file, XML parameters)``; the
    integrator's ``lines`` and ``patches``; the run's ``steps`` (checkpoints
    at ``per_decade`` per decade); the display spp at each checkpoint, and
    the most spp of a balanced point (:func:`balanced_spp`); the
    reference's spp; path's spp and seeds."""

    scenes: tuple
    lines: int
    patches: int
    steps: int
    per_decade: int
    display_spps: tuple
    balanced_max_spp: int
    ref_spp: int
    path_spps: tuple
    path_seeds: int


def _scenes(res: int, patches: int, lines: int) -> tuple:
    size = {"resx": res, "resy": res, "spp": 4}
    return (
        ("cornell_box", "cornell_box.xml", size),
        ("sierpinski", "sierpinski.xml", {**size, "transport": "pcg32", "patches": patches, "lines": lines}),
        ("closed_room", "closed_room.xml", {}),
    )  # its film is 64^2 at both scales


QUICK = DisplayScale(
    scenes=_scenes(64, 4096, 128),
    lines=128,
    patches=4096,
    steps=100,
    per_decade=2,
    display_spps=(4, 16, 64, 256),
    balanced_max_spp=4096,
    ref_spp=2048,
    path_spps=tuple(2**k for k in range(11)),
    path_seeds=1,
)
FULL = DisplayScale(
    scenes=_scenes(256, 16384, 256),
    lines=256,
    patches=16384,
    steps=3000,
    per_decade=4,
    display_spps=(4, 16, 64, 256),
    balanced_max_spp=16384,
    ref_spp=16384,
    path_spps=tuple(2**k for k in range(13)),
    path_seeds=1,
)


# The measurement behind the choice of display (python -m experiments.display --choice OUT): the
# integrator's defaults (16384 patches, the pace rule) on the Cornell box at 128^2 and the closed room.
CHOICE = DisplayScale(
    scenes=(("cornell_box", "cornell_box.xml", {"resx": 128, "resy": 128, "spp": 4}), _scenes(64, 0, 0)[2]),
    lines=None,
    patches=16384,
    steps=300,
    per_decade=2,
    display_spps=(4, 16, 64),
    balanced_max_spp=1024,
    ref_spp=4096,
    path_spps=tuple(2**k for k in range(11)),
    path_seeds=1,
)


def scale(full: bool) -> DisplayScale:
    return FULL if full else QUICK


# ------------------------------------------------------------ one scene's run
def path_spps(spps, pixels: int, most: int) -> tuple:
    """``spps`` and, for a film of ``pixels`` smaller than the study's
    largest (``most``), doublings of its last spp up to the same samples in
    all: path's curve then spans about the same time on every scene (the
    closed room's 64^2 film beside 256^2 ones)."""
    spps = list(spps)
    samples = most * spps[-1]
    while 2 * spps[-1] * pixels <= samples:
        spps.append(2 * spps[-1])
    return tuple(spps)


def balanced_spp(step_seconds: float, seconds_per_spp: float, above: int, most: int) -> int | None:
    """The spp (a power of two) whose display takes about as long as the
    steps so far (``step_seconds``), the time split a user would make once
    the display's noise, not the solution's, is what is left (measured by
    ``benchmarks/bench_display_limits.py``); None unless it lies in
    ``(above, most]``."""
    if not (step_seconds > 0 and seconds_per_spp > 0):
        return None
    spp = 2 ** int(round(np.log2(step_seconds / seconds_per_spp)))
    return spp if above < spp <= most else None


def si_curve(scene_file: Path, params: dict, sc: DisplayScale, reference: np.ndarray, out: Path) -> dict:
    """One run on ``scene_file``: at each checkpoint, the relative L1 error
    of every display at every spp of ``sc.display_spps``, with the steps'
    cumulative seconds and the display's seconds."""

    from si_mitsuba.study.images import write_exr, write_png
    from si_mitsuba.study.metrics import relative_l1
    from si_mitsuba.study.references import load_scene

    scene = load_scene(scene_file, params)
    # lines None: the integrator's pace rule (its default).
    integs = {d: load_integrator(lines=sc.lines, patches=sc.patches, display=d) for d in DISPLAYS}
    main, other = integs["nee"], integs["patch"]
    runs = {r: integs[r] for r in set(_RUN_OF.values())}
    first = {}
    for r, integ in runs.items():
        _, first[r] = timed(lambda i=integ: i.step(scene, 1))  # atlas build and JIT compilation
    other.prepare(scene)
    for integ in integs.values():  # the display kernels' compilation
        timed(lambda i=integ: i.render_mean(scene, spp=1, seed=1))
    rows, done, elapsed = [], 1, dict.fromkeys(runs, 0.0)
    for c in checkpoints(sc.steps, sc.per_decade):
        if c > done:
            for r, integ in runs.items():
                _, t = timed(lambda i=integ, n=c - done: i.step(scene, n))
                elapsed[r] += t
            done = c
        # The patch display shows the same mean: a copy of the iteration's state (public API).
        other.iteration.set_state(main.iteration.state())
        for d in DISPLAYS:
            steps_seconds = elapsed[_RUN_OF[d]]
            spps = list(sc.display_spps)
            for spp in spps:
                image, t = timed(lambda i=integs[d], n=spp, s=c: i.render_mean(scene, spp=n, seed=s))
                image = np.asarray(image)
                rows.append(
                    {
                        "display": d,
                        "steps": c,
                        "spp": spp,
                        "balanced": spp not in sc.display_spps,
                        "step_seconds": steps_seconds,
                        "display_seconds": t,
                        "seconds": steps_seconds + t,
                        "error": relative_l1(image, reference),
                    }
                )
                # After the fixed spps, one balanced point (the display as long as the steps) where the
                # piecewise-constant display's floor does not make more spp pointless.
                if spp == sc.display_spps[-1] and d != "patch":
                    extra = balanced_spp(steps_seconds, t / spp, spp, sc.balanced_max_spp)
                    if extra:
                        spps.append(extra)
                if c == done == sc.steps and spp == spps[-1]:
                    write_exr(out / f"{scene_file.stem}_{d}.exr", image)
                    write_png(out / f"{scene_file.stem}_{d}.png", image)
    return {
        "rows": rows,
        "first_step_seconds": first["nee"],
        "first_step_seconds_smooth": first["smooth"],
        "patches": main.atlas.count,
        "integrator": str(main),
    }


def crossing(rows, path_curve: dict, display: str = "nee") -> dict:
    """Where the lower envelope of ``display``'s points (the least error
    reached by that time, over steps and display spp) lies below path's
    median curve at the same time: ``crossing_seconds``, the earliest time
    from which it stays below at every later point within path's range
    (None when the last such point is not below), and the best point."""
    from si_mitsuba.study.runner import error_at_time, error_at_time_text

    t_path, e_path = path_curve["median_seconds"], path_curve["median_error"]
    pts = sorted((r["seconds"], r["error"]) for r in rows if r["display"] == display)
    envelope = np.minimum.accumulate([e for _, e in pts])
    compared = [
        (t, e < p)
        for (t, _), e in zip(pts, envelope, strict=True)
        if np.isfinite(p := error_at_time(t, t_path, e_path))
    ]
    cross = None
    for t, below in reversed(compared):
        if not below:
            break
        cross = t
    best = min(pts, key=lambda p: p[1])
    return {
        "crossing_seconds": cross,
        "best_error": best[1],
        "best_seconds": best[0],
        "path_at_best": error_at_time(best[0], t_path, e_path),
        "path_at_best_text": error_at_time_text(best[0], t_path, e_path),
    }


AIMS = (
    # (scene, seconds, bound, kind): the aims at equal total time, set for the full scale (256^2)
    ("cornell_box", 2.0, 0.059, "error"),  # below the peer's best full image (RenderPark's Galerkin: 5.9 %)
    ("cornell_box", 5.0, 1.0, "from"),  # at most path's error from 5 s on (the crossing by 5 s)
    ("cornell_box", 60.0, 0.5, "ratio"),  # at most half of path's at 60 s
    ("closed_room", 30.0, 0.25, "ratio"),  # at most a quarter of path's in the closed interior at 30 s
)


def envelope_at(seconds: float, rows, display: str = "nee") -> float:
    """The least error of ``display``'s points reached by ``seconds`` of
    total time (any steps, any display spp); nan before the first point."""
    errors = [r["error"] for r in rows if r["display"] == display and r["seconds"] <= seconds]
    return min(errors) if errors else float("nan")


def aim_rows(runs: dict, curves: dict, full: bool, display: str = "nee") -> list[tuple]:
    """One row per aim of :data:`AIMS`: ``display``'s error by that
    time, path's at that time, their ratio, and the verdict (at the quick
    scale only indicative: the aims are set for 256^2). A ``from`` aim is
    met when ``display`` stays below path from that time on
    (:func:`crossing` at or before it)."""
    from si_mitsuba.study.runner import error_at_time, error_at_time_text

    out = []
    for name, seconds, bound, kind in AIMS:
        if f"si_{name}" not in runs:
            continue
        rows = runs[f"si_{name}"]["rows"]
        ours = envelope_at(seconds, rows, display)
        curve = curves[name]
        theirs = error_at_time(seconds, curve["median_seconds"], curve["median_error"])
        theirs_text = error_at_time_text(seconds, curve["median_seconds"], curve["median_error"])
        first = min((r["seconds"] for r in rows if r["display"] == display), default=None)
        ours_text = (
            f"{ours:.4f}"
            if np.isfinite(ours)
            else f"{display}'s first point at {first:.2g} s"
            if first is not None
            else f"no {display} point"
        )
        ratio = ours / theirs if np.isfinite(ours) and theirs > 0 else float("nan")
        ratio_text = f"{ratio:.2f}" if np.isfinite(ratio) else "none (no value on one side)"
        value = ours if kind == "error" else ratio
        aim = {"error": f"error <= {bound:.3f}", "ratio": f"ratio <= {bound:g}", "from": "below path from then on"}[
            kind
        ]
        if not np.isfinite(value):
            why = ours_text if not np.isfinite(ours) else theirs_text
            verdict = f"out of this run's range: {why}"
        else:
            if kind == "from":
                cross = crossing(runs[f"si_{name}"]["rows"], curve, display)["crossing_seconds"]
                met = cross is not None and cross <= seconds
            else:
                met = value <= bound
            verdict = ("met" if met else "missed") + ("" if full else " (indicative: quick scale)")
        out.append((name, f"{seconds:g}", aim, ours_text, theirs_text, ratio_text, verdict))
    return out


# ------------------------------------------------------------ the study
def path_baselines(sc: DisplayScale, out: Path) -> tuple[dict, dict]:
    """``(references, curves)`` per scene of ``sc``: path's high-spp
    reference and its error curve against it (:func:`path_spps`), both
    cached in ``out``."""
    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.references import path_error_curve, path_reference

    out.mkdir(parents=True, exist_ok=True)
    refs, curves = {}, {}
    for name, file, params in sc.scenes:
        refs[name] = path_reference(SCENES / file, spp=sc.ref_spp, seed=0, params=params, cache_dir=out)
    most = max(r.image.shape[0] * r.image.shape[1] for r in refs.values())
    for name, file, params in sc.scenes:
        curves[name] = path_error_curve(
            SCENES / file,
            spps=path_spps(sc.path_spps, refs[name].image.shape[0] * refs[name].image.shape[1], most),
            seeds=range(1, 1 + sc.path_seeds),
            reference=refs[name],
            params=params,
            out=out / f"path_{name}.json",
        )
    return refs, curves


def run(out: Path, full: bool) -> list[Section]:
    from si_mitsuba.study.runner import run_pieces

    sc = scale(full)
    out = Path(out)
    refs, curves = path_baselines(sc, out)

    def piece(name, file, params):
        return lambda key, ckpt: si_curve(SCENES / file, params, sc, refs[name].image, out)

    pieces = {f"si_{name}": piece(name, file, params) for name, file, params in sc.scenes}
    settings = {
        f"si_{name}": {"scene": file, "params": params, "displays": list(DISPLAYS)} for name, file, params in sc.scenes
    }
    runs = run_pieces(out, pieces, desc="display", scale=sc, settings=settings)

    figure = _plot(sc, runs, curves, out)
    rows, findings = [], []
    for name, _, _ in sc.scenes:
        r = runs[f"si_{name}"]["rows"]
        for d in DISPLAYS:
            c = crossing(r, curves[name], d)
            cross = "none in range" if c["crossing_seconds"] is None else f"{c['crossing_seconds']:.2f}"
            rows.append((name, d, f"{c['best_error']:.4f}", f"{c['best_seconds']:.2f}", c["path_at_best_text"], cross))
            if d in ("nee", "smooth"):
                verdict = (
                    f"below path from {c['crossing_seconds']:.2f} s"
                    if c["crossing_seconds"] is not None
                    else "not below path in the measured range"
                )
                findings.append(
                    Finding(
                        f"{name}: the {d} display of stochastic iteration beats path at equal total time",
                        f"best {c['best_error']:.4f} at {c['best_seconds']:.2f} s; "
                        + (
                            f"path {c['path_at_best_text']} at that time"
                            if np.isfinite(c["path_at_best"])
                            else c["path_at_best_text"]
                        ),
                        verdict,
                    )
                )
    aims = []
    for d in (d for d in DISPLAYS if d != "patch"):
        for name, seconds, aim, ours, theirs, ratio, verdict in aim_rows(runs, curves, full, d):
            aims.append((name, d, seconds, aim, ours, theirs, ratio, verdict))
            if verdict.startswith("out of this run's range"):
                continue  # in the table, not among the findings: this run says nothing about it
            findings.append(
                Finding(
                    f"{name}: the {d} display's equal-time aim at {seconds} s ({aim})",
                    f"{d} {ours} by {seconds} s, path {theirs} at {seconds} s, ratio {ratio}",
                    verdict,
                )
            )
    text = (
        "Relative L1 error of the image against path at high spp, against total wall time: the "
        "steps so far plus the display (the first step and a warm-up display, with the JIT "
        "compilation, apart), beside path (full depth) at powers of two spp. 'nee' is the default "
        "display (direct light by next-event estimation with MIS, indirect light from the solution); "
        "'patch' the paper's (each hit shows its patch's mean), of the same mean; 'smooth' (direct "
        "light by next-event estimation, the patches' own indirect part interpolated between "
        "neighbouring patches) of a twin run with the same iterates whose steps also keep the "
        "direct part apart (its time included). The "
        "crossing is the first point below path's curve at the same time; the reference's own "
        "noise is an error floor common to both."
    )
    return [
        Section(
            "The display: stochastic iteration against path at equal time",
            text,
            [figure],
            [
                Table(
                    "Best error of each display, path at that time, and the crossing time",
                    ("scene", "display", "best error", "seconds", "path at that time", "crossing (s)"),
                    rows,
                ),
                Table(
                    "The aims at equal total time (set for 256^2): each display's least error by "
                    "that time, path's at that time, their ratio",
                    ("scene", "display", "seconds", "aim", "error", "path", "ratio", "verdict"),
                    aims,
                ),
            ],
            findings,
        )
    ]


def _plot(sc, runs, curves, out: Path) -> Figure:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba.study.output import save_figure

    fig, axes = plt.subplots(1, len(sc.scenes), figsize=(5 * len(sc.scenes), 5), layout="constrained")
    for ax, (name, _, _) in zip(np.atleast_1d(axes), sc.scenes, strict=True):
        c = curves[name]
        ax.loglog(c["median_seconds"], c["median_error"], "k-o", ms=3, lw=1.8, label="path", zorder=5)
        rows = runs[f"si_{name}"]["rows"]
        for d, style in zip(DISPLAYS, ("tab:blue", "tab:green", "tab:orange"), strict=True):
            for spp, marker in zip(sc.display_spps, "os^vD"[: len(sc.display_spps)], strict=True):
                pts = sorted((r["seconds"], r["error"]) for r in rows if r["display"] == d and r["spp"] == spp)
                faint = {"ms": 3, "lw": 0.7, "alpha": 0.45}  # the fixed spps: context for the balanced points
                ax.loglog(*zip(*pts, strict=True), marker=marker, color=style, label=f"{d}, {spp} spp", **faint)
            pts = sorted((r["seconds"], r["error"]) for r in rows if r["display"] == d and r.get("balanced"))
            if pts:
                ax.loglog(*zip(*pts, strict=True), "*-", color=style, ms=7, lw=2, label=f"{d}, display time = steps")
        ax.set_title(name)
        ax.set_xlabel("total wall time (s)")
        ax.set_ylabel("relative L1 vs path reference")
        ax.grid(True, which="both", alpha=0.25)
    # One legend for the three panels, below them, so that it hides no curve.
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=5, fontsize=8)
    path = save_figure(fig, out / "error_time.png")
    return Figure(
        path,
        "Image error against total wall time: stochastic iteration (steps plus display; nee, "
        "smooth and patch displays at several spp) beside path.",
    )


# ------------------------------------------------------------ the choice of display
def choice(out: Path, sc: DisplayScale = CHOICE) -> dict:
    """Every display's error against total time, its display time per spp
    and path's error at the same time, on ``sc``'s scenes, printed as a
    table; returns ``{scene: si_curve's result}``."""
    import os

    from si_mitsuba.study.runner import error_at_time

    out = Path(out)
    refs, curves = path_baselines(sc, out)
    results = {}
    for name, file, params in sc.scenes:
        curve = curves[name]
        load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
        r = results[name] = si_curve(SCENES / file, params, sc, refs[name].image, out)
        print(f"\n{name} ({r['patches']} patches; {r['integrator']}); load average {load} before the run")
        print(
            f"{'display':>8} {'steps':>5} {'spp':>4} {'steps s':>8} {'display s':>9} {'total s':>8} "
            f"{'error':>7} {'path then':>9} {'ms/spp':>7}"
        )
        for row in r["rows"]:
            p = error_at_time(row["seconds"], curve["median_seconds"], curve["median_error"])
            print(
                f"{row['display']:>8} {row['steps']:>5} {row['spp']:>4} {row['step_seconds']:8.2f} "
                f"{row['display_seconds']:9.3f} {row['seconds']:8.2f} {row['error']:7.4f} {p:9.4f} "
                f"{1e3 * row['display_seconds'] / row['spp']:7.2f}"
            )
        for spp, e, t in zip(curve["spp"], curve["median_error"], curve["median_seconds"], strict=True):
            print(f"{'path':>8} {'':>5} {spp:>4} {'':>8} {'':>9} {t:8.2f} {e:7.4f}")
        for d in DISPLAYS:
            c = crossing(r["rows"], curve, d)
            print(
                f"{d}: best {c['best_error']:.4f} at {c['best_seconds']:.2f} s (path then {c['path_at_best']:.4f}); "
                f"below path from {c['crossing_seconds']} s"
            )
    return results


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(
        description="The display study's choice measurement: every display against path at equal time."
    )
    ap.add_argument("--choice", metavar="OUT", required=True, help="folder for references and images")
    choice(Path(ap.parse_args().choice))
