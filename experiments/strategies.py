"""Study: the paper's Fig. 8 and the three transport strategies side by side
on the Cornell box (scenes/cornell_box.xml).

Fig. 8: the image after 100 *shooting* steps with ``rand`` (seed 1) and the
converged one (shooting with pcg32 after the run's last step), both
displayed through ``render_mean`` and tone-mapped.

The comparison: for each strategy (``directions``, ``shooting``,
``combined``) and each generator (pcg32 as the good one, and the paper's
``rand``, ``halton``, ``hammersley``) the relative L1 error of the mean
(area-weighted over patches) against the one converged solution of the
atlas, the direct patch solve of :mod:`si_mitsuba.study.patch_solve`,
against iterations and against wall time (one figure, two panels). Every
strategy runs with one bundle direction per step and a jittered offset
(:data:`STRATEGY_OPTIONS`), so all three operators have the same expected
operator and any bias left in a curve comes from the generator (or from the
shooting operator's documented bound of ``G``, a loss of a few tenths of a
percent). Seeded generators run several seeds (line: median, band:
min..max); the dashed lines are each run's own batch-means estimate of its
error, and the bias/variance verdict is the rule of
:mod:`si_mitsuba.study.scaffold`, as in the Fig. 5 study.

``hammersley`` is a finite point set: its ``m`` is the run's step count, so
the set spans the run as the paper's m = 10^4 did for 10^4 steps.

Each (strategy, generator, seed) curve is one resumable piece
(:mod:`si_mitsuba.study.runner`).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.errors import StudyError
from si_mitsuba.study.output import read_json_or_none, save_figure, warn, write_json
from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.runner import error_at_time
from si_mitsuba.study.scaffold import (
    BATCHES,
    BIAS_FACTOR,
    COLORS,
    Scale,
    bias_or_variance,
    checkpoints,
    final_values,
    load_integrator,
    sampler,
    seed_mean_error,
    seeds,
    series,
)
from si_mitsuba.transport.settings import PAPER

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"

STRATEGIES = ("directions", "shooting", "combined")
GENERATORS = ("pcg32", "rand", "halton", "hammersley")
# One direction per step as in the paper, jittered so that every strategy
# estimates the same solution without the fixed grid's bias.
# The paper's iteration (L_0 = Le, a plain mean from step 1), pinned: this study reproduces its figures.
STRATEGY_OPTIONS = {"directions": 1, "offset": "jitter", **PAPER}
STRATEGY_COLORS = {"directions": "tab:blue", "shooting": "tab:red", "combined": "tab:green"}
GENERATOR_STYLES = {"pcg32": "-", "rand": "--", "halton": ":", "hammersley": "-."}
FIG8_STEPS = 100


class StrategiesStudyError(StudyError):
    """A bad scale of the strategies study (names the entry and why)."""


@dataclass(frozen=True)
class StrategiesScale(Scale):
    """The study's scale: lines, patch budget, steps, seeds per seeded
    generator, image side, display spp, the patch solve's rays per patch and
    the generators run."""

    lines: int
    patches: int
    steps: int
    seeds: int
    res: int
    display_spp: int
    solve_rays: int
    generators: tuple = GENERATORS


QUICK = StrategiesScale(lines=64, patches=1024, steps=1000, seeds=3, res=64, display_spp=8, solve_rays=16384)
FULL = StrategiesScale(lines=256, patches=16384, steps=10000, seeds=8, res=128, display_spp=16, solve_rays=65536)


def scale(full: bool) -> StrategiesScale:
    return FULL if full else QUICK


def _check_scale(sc) -> StrategiesScale:
    try:
        sc = StrategiesScale.of(sc)
    except StudyError as e:
        raise StrategiesStudyError(f"strategies study scale: {e}") from None
    for k in ("lines", "patches", "steps", "seeds", "res", "display_spp", "solve_rays"):
        v = getattr(sc, k)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise StrategiesStudyError(f"scale entry {k!r} must be an integer >= 1, got {v!r}")
    if sc.steps < 2 * BATCHES:
        raise StrategiesStudyError(
            f"scale entry 'steps' must be >= {2 * BATCHES} (two per batch of the self-estimate), got {sc.steps}"
        )
    bad = [g for g in sc.generators if g not in COLORS]
    if bad or not sc.generators:
        raise StrategiesStudyError(
            f"scale entry 'generators' must name some of {', '.join(COLORS)}, got {sc.generators!r}"
        )
    return sc


def make_integrator(strategy: str, gen: str, seed: int, sc: StrategiesScale):
    params = {"m": int(sc.steps)} if gen == "hammersley" else {}
    # display: the paper's (each hit shows its patch's mean), which its Fig. 8 images show.
    return load_integrator(
        strategy=strategy,
        lines=sc.lines,
        display="patch",
        patches=sc.patches,
        sampler=sampler(gen, seed, **params),
        **STRATEGY_OPTIONS,
    )


def _fig8_name(gen: str, steps: int) -> str:
    return f"fig8_shooting_{gen}_{steps}"


def _curve_piece(scene_ref, sc, strategy, gen, seed, solution, out):
    import drjit as dr

    from si_mitsuba.study.images import write_exr, write_png
    from si_mitsuba.study.metrics import expected_relative_l1, patch_relative_l1
    from si_mitsuba.study.runner import iteration_curve

    steps = sc.steps
    fig8 = {("rand", 1, min(FIG8_STEPS, steps)), ("pcg32", 1, steps)} if strategy == "shooting" else set()

    def compute(key, ckpt):
        scene = scene_ref.get()  # a piece carries the scene by reference (it may run on a Dask worker)
        integ = make_integrator(strategy, gen, seed, sc)

        def measure(it, bm):
            L, A = it.patch_radiance(), it.patch_areas()
            rec = {"patch_error": patch_relative_l1(L, solution, A), "self_error": None}
            if bm.complete >= bm.batches:
                rec["self_error"] = expected_relative_l1(bm.mean(), bm.stderr(), A)
            m = it.iterations
            if (gen, seed, m) in fig8:
                img = it.render_mean(scene, seed=0, spp=sc.display_spp)
                dr.eval(img)
                img = np.asarray(img)
                name = _fig8_name(gen, m)
                write_exr(
                    out / f"{name}.exr",
                    img,
                    {"si_mitsuba.generator": gen, "si_mitsuba.steps": m, "si_mitsuba.strategy": strategy},
                )
                write_png(out / f"{name}.png", img)
            return rec

        at = checkpoints(steps, extra=[a for _, _, a in fig8])
        rec = iteration_curve(
            integ, scene, steps, at, measure, checkpoint=ckpt, checkpoint_seconds=30.0, batches=BATCHES
        )
        rec.update(
            strategy=strategy,
            generator=gen,
            seed=seed,
            patches=int(integ.atlas.count),
            integrator=str(integ),
            radiance=integ.patch_radiance().astype(np.float32),
        )
        if strategy == "combined":
            rec["shots"] = int(integ.operator.shots)
        return rec

    return compute


def _plot(curves, sc, path, caption_scale):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), sharey=True)
    for strategy in STRATEGIES:
        for gen in sc.generators:
            runs = curves[(strategy, gen)]
            at, m = series(runs, "patch_error")
            t = np.median([np.asarray(r["seconds"], float) for r in runs], axis=0)
            c, ls = STRATEGY_COLORS[strategy], GENERATOR_STYLES.get(gen, "-")
            med = np.median(m, axis=0)
            label = f"{strategy}, {gen}" + (f" ({len(runs)} seeds)" if len(runs) > 1 else "")
            axes[0].loglog(at, med, color=c, ls=ls, label=label)
            if len(runs) > 1:
                axes[0].fill_between(at, m.min(axis=0), m.max(axis=0), color=c, alpha=0.12)
            keep = t > 0  # step 1 (compile) is off the time axis
            axes[1].loglog(t[keep], med[keep], color=c, ls=ls, marker=".", ms=3)
            if gen == "pcg32":  # the self-estimate of the good generator only, to stay legible
                _, s = series(runs, "self_error")
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    axes[0].loglog(at, np.nanmedian(s, axis=0), color=c, lw=0.8, ls=(0, (1, 3)))
    axes[0].set_xlabel("iterations (steps)")
    axes[1].set_xlabel("wall time of the steps, s (first step with JIT compile excluded)")
    axes[0].set_ylabel("relative L1 error vs the patch solve (area-weighted)")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title("against iterations")
    axes[1].set_title("against wall time")
    fig.suptitle(f"Cornell box: shooting, directions and combined ({caption_scale})")
    return save_figure(fig, path)


def _verdicts(curves, sc, solution, areas, ref_err):
    """Rows of the final-error table, with the verdict rule of the scaffold."""
    rows = []
    for strategy in STRATEGIES:
        for gen in sc.generators:
            runs = curves[(strategy, gen)]
            err = final_values(runs, "patch_error")
            self_e = float(np.nanmedian(final_values(runs, "self_error")))
            ratio, verdict = bias_or_variance(float(np.median(err)), self_e, ref_err)
            seed_mean = seed_mean_error(runs, solution, areas)
            seconds = float(np.median([r["seconds"][-1] for r in runs]))
            # err(M) / err(M/10): about 10^-1/2 = 0.32 where the error is noise, near 1 where it stalls
            decay = float(
                np.median(
                    [
                        error_at_time(r["at"][-1], r["at"], [x["patch_error"] for x in r["records"]])
                        / error_at_time(r["at"][-1] / 10, r["at"], [x["patch_error"] for x in r["records"]])
                        for r in runs
                    ]
                )
            )
            rows.append(
                (
                    strategy,
                    gen,
                    len(runs),
                    float(np.median(err)),
                    float(err.min()),
                    float(err.max()),
                    self_e,
                    ratio,
                    seed_mean,
                    decay,
                    seconds,
                    verdict,
                )
            )
    return rows


def _reference(out: Path, scene, atlas, sc: dict, params: dict):
    """The patch solve the curves are measured against, kept in
    ``out/reference.npz``: a resumed study must judge its saved curves by
    the solution they were measured against, and the patch solve's own
    cache key (the atlas's bits) is not stable between scene loads."""
    from si_mitsuba.files import atomic_write
    from si_mitsuba.study.patch_solve import converged_patch_solution

    path, meta_path = out / "reference.npz", out / "reference.json"
    meta = read_json_or_none(meta_path)
    if path.is_file() and meta and meta.get("patches") == int(atlas.count) and meta.get("solve_rays") == sc.solve_rays:
        try:
            with np.load(path, allow_pickle=False) as z:
                return z["L"].copy(), meta["info"]
        except (OSError, ValueError, KeyError) as e:  # a damaged archive: solve again
            warn(f"{path} cannot be read ({e}); solving the patch system again")
    solution, sinfo = converged_patch_solution(
        scene, atlas, rays_per_patch=sc.solve_rays, cache_dir=out, scene_file=SCENE, params=params
    )
    info = {k: v for k, v in sinfo.items() if not isinstance(v, np.ndarray)}
    atomic_write(path, lambda tmp: np.savez(tmp, L=solution))
    write_json(meta_path, {"patches": int(atlas.count), "solve_rays": sc.solve_rays, "info": info})
    return solution, info


def study(out: Path, sc: StrategiesScale | dict, progress: bool = True) -> list[Section]:
    """The study at the scale ``sc`` (see :func:`scale`), writing into ``out``."""
    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.cluster import SceneRef
    from si_mitsuba.study.references import load_scene
    from si_mitsuba.study.runner import run_pieces

    sc = _check_scale(sc)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = {"resx": sc.res, "resy": sc.res, "spp": sc.display_spp}
    scene = load_scene(SCENE, params)

    # ------------------------------------------------------------ the one reference: the patch solve of this atlas
    probe = make_integrator("directions", "pcg32", 1, sc)
    probe.step(scene, 1)
    areas = probe.patch_areas()
    solution, sinfo = _reference(out, scene, probe.atlas, sc, params)
    ref_err = float(sinfo["relative_error_estimate"])

    # ------------------------------------------------------------ the curves
    pieces, index, piece_settings = {}, {}, {}
    scene_ref = SceneRef(SCENE, params, scene)
    for strategy in STRATEGIES:
        for gen in sc.generators:
            for seed in seeds(gen, sc.seeds):
                key = f"{strategy}_{gen}_s{seed}"
                pieces[key] = _curve_piece(scene_ref, sc, strategy, gen, seed, solution, out)
                piece_settings[key] = {
                    "strategy": strategy,
                    "options": STRATEGY_OPTIONS,
                    "generator": gen,
                    "seed": seed,
                }
                index.setdefault((strategy, gen), []).append(key)
    t0 = time.perf_counter()
    results = run_pieces(
        out / "curves", pieces, desc="strategies curves", progress=progress, scale=sc, settings=piece_settings
    )
    curves = {k: [results[key] for key in keys] for k, keys in index.items()}
    for rs in curves.values():
        for r in rs:
            if r["patches"] != int(probe.atlas.count):
                raise StrategiesStudyError(
                    f"a saved curve has {r['patches']} patches, the atlas "
                    f"{probe.atlas.count}: delete {out / 'curves'} (other settings)"
                )

    # ------------------------------------------------------------ figures
    quick = "quick scale: " if sc.steps < 10000 else "the paper's scale: "
    scale_note = (
        f"{quick}{sc.steps} steps, {sc.lines}x{sc.lines} lines, {probe.atlas.count} patches, "
        f"{sc.seeds} seeds per seeded generator" + (" (the paper: 10^4 steps)" if sc.steps < 10000 else "")
    )
    fig = _plot(curves, sc, out / "strategies_error.png", scale_note)
    figures = []
    left, right = _fig8_name("rand", min(FIG8_STEPS, sc.steps)), _fig8_name("pcg32", sc.steps)
    if "rand" in sc.generators:
        figures.append(
            Figure(
                out / f"{left}.png",
                f"Fig. 8 (left): the Cornell box after "
                f"{min(FIG8_STEPS, sc.steps)} shooting steps with rand (seed 1), {scale_note}; "
                "the patches that no shooter has lit yet are still dark or blotchy.",
            )
        )
    if "pcg32" in sc.generators:
        figures.append(
            Figure(
                out / f"{right}.png",
                f"Fig. 8 (right): the converged image, shooting with pcg32 "
                f"after {sc.steps} steps ({scale_note}), displayed through render_mean.",
            )
        )
    rows = _verdicts(curves, sc, solution, areas, ref_err)
    by = {(r[0], r[1]): r for r in rows}
    good = [s for s in STRATEGIES if (s, "pcg32") in by]
    fig_caption = (
        f"Error of the mean against the patch solve (direct solve, {sc.solve_rays} rays per patch, "
        f"its own error about {ref_err:.2%}) for the three strategies (colour) and four generators "
        f"(line style), against iterations (left; band: min..max over seeds; dotted: pcg32's own "
        f"batch-means error estimate) and against the steps' wall time (right), {scale_note}."
    )
    if good:
        fig_caption += (
            " Final median errors with pcg32: " + ", ".join(f"{s} {by[(s, 'pcg32')][3]:.2%}" for s in good) + "."
        )
    figures.append(Figure(fig, fig_caption))

    # ------------------------------------------------------------ low discrepancy under shooting
    def describe(s, gen):
        r = by[(s, gen)]
        good = f", pcg32 {by[(s, 'pcg32')][3]:.2%}" if (s, "pcg32") in by else ""
        return f"{s} {r[3]:.2%} ({r[11]}, {r[7]:.1f}x explained, last-decade decay {r[9]:.2f}{good})"

    verdict_lines = [
        f"{gen}: " + ", ".join(describe(s, gen) for s in STRATEGIES)
        for gen in ("halton", "hammersley")
        if gen in sc.generators
    ]
    write_json(
        out / "summary.json",
        {
            "final": rows,
            "scale": sc.as_dict(),
            "strategy_options": STRATEGY_OPTIONS,
            "patch_solution": {k: v for k, v in sinfo.items() if not isinstance(v, np.ndarray)},
            "curves_seconds": time.perf_counter() - t0,
            "first_step_seconds_median": float(
                np.median([r["first_step_seconds"] for rs in curves.values() for r in rs])
            ),
            "combined_shots": {f"{g}": [r.get("shots") for r in curves[("combined", g)]] for g in sc.generators},
        },
    )
    text = (
        f"The Cornell box ({SCENE.name}, {sc.res}x{sc.res}), {scale_note}. Every strategy takes one "
        "bundle direction per step with a jittered offset (combined: shooting with probability 0.5), so all "
        "three have the same expected operator; the shooting operator's bound of G (bound 0.01) costs a "
        "few tenths of a percent of energy. Reference: the patch solve of the same atlas "
        f"({sc.solve_rays} rays per patch, estimated error {ref_err:.2%}). hammersley's m is the step count "
        f"({sc.steps}). Verdict rule (as in the Fig. 5 study): a final error more than {BIAS_FACTOR:g}x "
        "sqrt(self-estimate^2 + reference error^2) is a bias; the batch-means self-estimate assumes a "
        "stationary sequence, which halton and hammersley (whose first coordinate i/m sweeps once) are not, "
        "so for them the last-decade decay err(M)/err(M/10) is the better witness (0.32 for noise, 1 for a "
        "stalled error). Low-discrepancy sequences by strategy: "
        + ("; ".join(verdict_lines) if verdict_lines else "not run")
        + "."
    )
    table = Table(
        "Final errors (area-weighted patch L1 vs the patch solve) per strategy and generator",
        (
            "strategy",
            "generator",
            "runs",
            "median error",
            "min",
            "max",
            "self-estimate",
            "error / explained",
            "seed-mean error",
            "err(M) / err(M/10)",
            "step seconds (median)",
            "verdict",
        ),
        rows,
    )
    return [
        Section(
            "Strategies: Fig. 8, and shooting vs directions vs combined", text, figures, [table], findings=findings(by)
        )
    ]


def findings(by: dict) -> list[Finding]:
    """The claim that shooting inherits the low-discrepancy failure, judged
    from the final-error rows ``by[(strategy, generator)]``."""
    if ("shooting", "pcg32") not in by:
        return []
    lds = [g for g in ("halton", "hammersley") if ("shooting", g) in by]
    if not lds:
        return []
    # A stalled error: flagged a bias, or its last decade did not fall (noise falls to 0.32).
    stalled = [g for g in lds if by[("shooting", g)][11] == "bias" or by[("shooting", g)][9] > 0.6]
    measured = ", ".join(
        f"{g} {by[('shooting', g)][3]:.1%} (decay {by[('shooting', g)][9]:.2f})"
        for g in lds + ["pcg32"]
        if ("shooting", g) in by
    )
    verdict = "confirmed" if len(stalled) == len(lds) else ("not confirmed" if not stalled else "partly")
    return [
        Finding(
            "Shooting inherits the low-discrepancy failure of the directions operator "
            "(Halton and Hammersley stall; a good generator keeps falling)",
            measured,
            verdict,
        )
    ]


def run(out: Path, full: bool) -> list[Section]:
    return study(Path(out), scale(full))
