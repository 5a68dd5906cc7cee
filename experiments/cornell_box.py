"""Study: the paper's Figs. 4 and 5 on the Cornell box (scenes/cornell_box.xml),
and stochastic iteration's error against wall time beside Mitsuba's ``path``.

Fig. 5: the relative L1 error of the mean against the number of steps for
every generator, (a) against the converged patch solution (the direct solve
of :mod:`si_mitsuba.study.patch_solve`, area-weighted over patches) and
(b) against the path-traced image (:func:`references.path_reference`), in
two settings: the paper's (one direction per step, fixed grid offset) and
the integrator's defaults. Seeded generators run several seeds (a band:
min..max, line: median); every curve also shows the error the run
estimates for itself from batch means of its iterates (dashed), so that a
true error far above the self-estimate marks a bias, and one that follows
it a variance. Fig. 4: the image after 100 steps with ``rand`` (paper
setting) and the converged one (pcg32, defaults, the longest run).

Each (setting, generator, seed) curve is one resumable piece
(:mod:`si_mitsuba.study.runner`): its JSON is written when it is done.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study.output import read_json_or_none, save_figure, write_json
from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.runner import error_at_time, signature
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
from si_mitsuba.study.timing import timed
from si_mitsuba.transport.settings import PAPER

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"

STUDIED = ("rand", "drand48", "halton", "hammersley", "pi_powers")  # the paper's Fig. 5
GENERATORS = STUDIED + ("mt19937", "mother", "pcg32", "truerandom")
# "paper" pins the paper's iteration (L_0 = Le, every iterate in the mean);
# "defaults" follows the integrator's (the ambient start, burn_in auto).
SETTINGS = {"paper": {"directions": 1, "offset": "fixed", **PAPER}, "defaults": {}}


@dataclass(frozen=True)
class CornellScale(Scale):
    """The study's scale: the integrator's lines and patch budget, steps,
    seeds per seeded generator, image side and display spp, the patch
    solve's rays per patch, the path reference's spp, path's curve."""

    lines: int
    patches: int
    steps: int
    seeds: int
    res: int
    display_spp: int
    solve_rays: int
    path_ref_spp: int
    path_spps: tuple
    path_seeds: int


QUICK = CornellScale(
    lines=64,
    patches=1024,
    steps=1000,
    seeds=8,
    res=64,
    display_spp=8,
    solve_rays=16384,
    path_ref_spp=4096,
    path_spps=tuple(2**k for k in range(11)),
    path_seeds=2,
)
FULL = CornellScale(
    lines=256,
    patches=16384,
    steps=10000,
    seeds=8,
    res=128,
    display_spp=16,
    solve_rays=65536,
    path_ref_spp=16384,
    path_spps=tuple(2**k for k in range(11)),
    path_seeds=4,
)


def scale(full: bool) -> CornellScale:
    return FULL if full else QUICK


def make_integrator(gen: str, seed: int, setting: str, sc: CornellScale):
    from si_mitsuba.transport.operators.build import values_per_step
    from si_mitsuba.transport.settings import IntegratorSettings

    # display: the paper's (each hit shows its patch's mean), which its Fig. 4 images show.
    opts = dict(SETTINGS[setting], lines=sc.lines, patches=sc.patches, display="patch")
    params = {}
    if gen == "pi_powers":  # one lane: a step's values are one block of the stream (the first shot's seed too)
        params["block"] = values_per_step(IntegratorSettings().replace(**opts))
    return load_integrator(sampler=sampler(gen, seed, **params), **opts)


def _curve_piece(scene_ref, sc, gen, seed, setting, solution, path_image, out):
    from si_mitsuba.study.images import write_exr, write_png
    from si_mitsuba.study.metrics import expected_relative_l1, patch_relative_l1, relative_l1
    from si_mitsuba.study.runner import iteration_curve

    def compute(key, ckpt):
        scene = scene_ref.get()  # a piece carries the scene by reference (it may run on a Dask worker)
        integ = make_integrator(gen, seed, setting, sc)

        def measure(it, bm):
            L, A = it.patch_radiance(), it.patch_areas()
            img, render_seconds = timed(lambda: it.render_mean(scene, seed=0, spp=sc.display_spp))
            img = np.asarray(img)
            rec = {
                "patch_error": patch_relative_l1(L, solution, A),
                "image_error": relative_l1(img, path_image),
                "render_seconds": render_seconds,
                "self_error": None,
            }
            if bm.complete >= bm.batches:
                rec["self_error"] = expected_relative_l1(bm.mean(), bm.stderr(), A)
            m = it.iterations
            if (gen, setting, seed, m) == ("rand", "paper", 1, 100) or (gen, setting, seed, m) == (
                "pcg32",
                "defaults",
                1,
                sc.steps,
            ):
                name = f"fig4_{gen}_{setting}_{m}"
                write_exr(
                    out / f"{name}.exr",
                    img,
                    {"si_mitsuba.generator": gen, "si_mitsuba.steps": m, "si_mitsuba.setting": setting},
                )
                write_png(out / f"{name}.png", img)
            return rec

        steps = sc.steps
        if gen == "pi_powers":  # the exact stream is PI_POWERS_MAX values long: the study's limit
            from si_mitsuba.generators import PI_POWERS_MAX

            steps = min(steps, PI_POWERS_MAX // integ.values_per_step - 2)
        rec = iteration_curve(
            integ, scene, steps, checkpoints(steps), measure, checkpoint=ckpt, checkpoint_seconds=30.0, batches=BATCHES
        )
        rec.update(
            generator=gen,
            seed=seed,
            setting=setting,
            patches=int(integ.atlas.count),
            integrator=str(integ),
            radiance=integ.patch_radiance().astype(np.float32),
        )
        return rec

    return compute


def _plot_fig5(curves, setting, field, ylabel, title, path, sc):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharey=True)
    for ax, group in zip(axes, (STUDIED, ("mt19937", "mother", "pcg32", "truerandom"))):
        for gen in group:
            runs = curves[(setting, gen)]
            at, m = series(runs, field)
            c = COLORS[gen]
            ax.loglog(at, np.median(m, axis=0), color=c, label=f"{gen} ({len(runs)} run{'s' * (len(runs) > 1)})")
            if len(runs) > 1:
                ax.fill_between(at, m.min(axis=0), m.max(axis=0), color=c, alpha=0.2)
            if field == "patch_error":
                _, s = series(runs, "self_error")
                with warnings.catch_warnings():  # checkpoints before enough batches: nan
                    warnings.simplefilter("ignore", RuntimeWarning)
                    ax.loglog(at, np.nanmedian(s, axis=0), color=c, ls="--", lw=1)
        ax.set_xlabel("iterations (steps)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel(ylabel)
    axes[0].set_title("the paper's generators")
    axes[1].set_title("beside them")
    fig.suptitle(title)
    return save_figure(fig, path)


def _time_plot(curves, path_curve, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for (setting, gen), ls in (
        (("defaults", "pcg32"), "-"),
        (("paper", "pcg32"), "--"),
        (("defaults", "rand"), "-"),
        (("paper", "rand"), "--"),
        (("defaults", "halton"), "-"),
    ):
        runs = curves[(setting, gen)]
        at, m = series(runs, "image_error")
        t = np.median(
            [np.asarray(r["seconds"]) + np.asarray([x["render_seconds"] for x in r["records"]]) for r in runs], axis=0
        )
        ax.loglog(t, np.median(m, axis=0), ls=ls, color=COLORS[gen], marker=".", label=f"SI {gen}, {setting}")
    ax.loglog(path_curve["median_seconds"], path_curve["median_error"], "k-o", label="Mitsuba path (median)")
    ax.set_xlabel("wall time, s (steps + one display render; JIT compile excluded)")
    ax.set_ylabel("relative L1 error of the image vs path reference")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def run(out: Path, full: bool) -> list[Section]:
    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.cluster import SceneRef
    from si_mitsuba.study.patch_solve import converged_patch_solution
    from si_mitsuba.study.references import load_scene, path_error_curve, path_reference
    from si_mitsuba.study.runner import run_pieces
    from si_mitsuba.study.state import export_textures

    sc = scale(full)
    out = Path(out)
    params = {"resx": sc.res, "resy": sc.res, "spp": sc.display_spp}
    scene = load_scene(SCENE, params)

    # ------------------------------------------------------------ references: the patch solution and path
    probe = make_integrator("pcg32", 1, "defaults", sc)
    probe.step(scene, 1)
    solution, sinfo = converged_patch_solution(
        scene, probe.atlas, rays_per_patch=sc.solve_rays, cache_dir=out, scene_file=SCENE, params=params
    )
    ref = path_reference(SCENE, spp=sc.path_ref_spp, seed=0, params=params, cache_dir=out)
    path_curve = path_error_curve(
        SCENE,
        spps=sc.path_spps,
        seeds=range(1, 1 + sc.path_seeds),
        reference=ref,
        params=params,
        out=out / "path_curve.json",
    )

    # ------------------------------------------------------------ Fig. 5 pieces
    pieces, index, piece_settings = {}, {}, {}
    scene_ref = SceneRef(SCENE, params, scene)
    for setting in SETTINGS:
        for gen in GENERATORS:
            for seed in seeds(gen, sc.seeds):
                key = f"{setting}_{gen}_s{seed}"
                pieces[key] = _curve_piece(scene_ref, sc, gen, seed, setting, solution, ref.image, out)
                piece_settings[key] = {"setting": setting, "options": SETTINGS[setting], "generator": gen, "seed": seed}
                index.setdefault((setting, gen), []).append(key)
    results = run_pieces(out / "curves", pieces, desc="Cornell box curves", scale=sc, settings=piece_settings)
    curves = {k: [results[key] for key in keys] for k, keys in index.items()}

    # ------------------------------------------------------------ the converged solution as textures
    tex = out / "textures"
    tex_sig = signature(sc, {"textures": "pcg32, defaults, seed 1", "steps": min(sc.steps, 200)})
    done = read_json_or_none(tex / "signature.json")
    if not (tex / "solution.npz").is_file() or not done or done.get("signature") != tex_sig:
        integ = make_integrator("pcg32", 1, "defaults", sc)
        integ.step(scene, min(sc.steps, 200))
        export_textures(integ, scene, tex)
        write_json(tex / "signature.json", {"signature": tex_sig})

    # ------------------------------------------------------------ figures
    scale_note = ("quick scale" if not full else "the paper's scale") + (
        f": {sc.steps} steps, {sc.lines}x{sc.lines} lines, {probe.atlas.count} patches, "
        f"{sc.seeds} seeds per seeded generator" + (" (the paper: 10^4 steps, >= 8 seeds)" if not full else "")
    )
    figs = []
    for setting, what in (
        ("paper", "the paper's setting (1 direction per step, fixed offset)"),
        ("defaults", "the integrator's defaults"),
    ):
        f = _plot_fig5(
            curves,
            setting,
            "patch_error",
            "relative L1 error (area-weighted patches)",
            f"Fig. 5, {what}: against the patch solution",
            out / f"fig5_{setting}_patch.png",
            sc,
        )
        figs.append(
            Figure(
                f,
                f"Fig. 5 in {what}, {scale_note}: the mean's error against the converged patch "
                f"solution (direct solve, {sc.solve_rays} rays per patch, its own error about "
                f"{sinfo['relative_error_estimate']:.2%}); solid: median over seeds, band: min..max, "
                "dashed: the run's own batch-means estimate of its error.",
            )
        )
        f = _plot_fig5(
            curves,
            setting,
            "image_error",
            "relative L1 error of the image vs path",
            f"Fig. 5, {what}: against the path-traced image",
            out / f"fig5_{setting}_path.png",
            sc,
        )
        figs.append(
            Figure(
                f,
                f"Fig. 5 in {what}, {scale_note}: the displayed mean's error against Mitsuba's path "
                f"tracer at {sc.path_ref_spp} spp; it levels off where the piecewise-constant "
                "patches and the display's pixel noise dominate.",
            )
        )
    f4 = [
        Figure(
            out / "fig4_rand_paper_100.png",
            "Fig. 4 (left): the image after 100 steps with rand, paper "
            "setting (one direction per step, fixed offset), seed 1.",
        ),
        Figure(
            out / f"fig4_pcg32_defaults_{sc.steps}.png",
            f"Fig. 4 (right): the converged image, pcg32 with the defaults after {sc.steps} steps.",
        ),
    ]
    ft = _time_plot(curves, path_curve, out / "error_vs_time.png")
    figs_time = [
        Figure(
            ft,
            "Error of the image against wall time: stochastic iteration (median over seeds; "
            "step time plus one display render, JIT compile excluded) beside Mitsuba's path at "
            f"{sc.path_spps[0]}..{sc.path_spps[-1]} spp (median over {sc.path_seeds} seeds), "
            "both against the same path reference.",
        )
    ]

    # ------------------------------------------------------------ tables: final errors, bias vs variance
    ref_err = float(sinfo["relative_error_estimate"])
    rows = []
    areas = probe.patch_areas()
    for setting in SETTINGS:
        for gen in GENERATORS:
            runs = curves[(setting, gen)]
            err = final_values(runs, "patch_error")
            self_e = float(np.nanmedian(final_values(runs, "self_error")))
            ratio, verdict = bias_or_variance(float(np.median(err)), self_e, ref_err)
            rows.append(
                (
                    setting,
                    gen,
                    len(runs),
                    float(np.median(err)),
                    float(err.min()),
                    float(err.max()),
                    self_e,
                    ratio,
                    seed_mean_error(runs, solution, areas),
                    float(np.median(final_values(runs, "image_error"))),
                    verdict,
                )
            )
    t_rows = []
    path_t_max = path_curve["median_seconds"][-1]
    for setting, gen in (
        ("defaults", "pcg32"),
        ("paper", "pcg32"),
        ("defaults", "rand"),
        ("paper", "rand"),
        ("defaults", "halton"),
    ):
        runs = curves[(setting, gen)]
        t = np.median([np.asarray(r["seconds"]) + [x["render_seconds"] for x in r["records"]] for r in runs], axis=0)
        e = np.median([[x["image_error"] for x in r["records"]] for r in runs], axis=0)
        T = float(min(t[-1], path_t_max))  # the longest common wall time
        si_T = error_at_time(T, t, e)
        path_T = error_at_time(T, path_curve["median_seconds"], path_curve["median_error"])
        t_rows.append(
            (
                f"{gen}, {setting}",
                float(t[-1]),
                float(e[-1]),
                T,
                si_T,
                path_T,
                "SI" if si_T < path_T else ("path" if path_T < si_T else "-"),
            )
        )
    first = float(np.median([r["first_step_seconds"] for rs in curves.values() for r in rs]))
    write_json(
        out / "summary.json",
        {
            "final": rows,
            "equal_time": t_rows,
            "scale": sc.as_dict(),
            "patch_solution": {k: v for k, v in sinfo.items() if not isinstance(v, np.ndarray)},
            "first_step_seconds_median": first,
            "path_compile_seconds": path_curve["compile_seconds"],
        },
    )

    text = (
        f"The Cornell box ({SCENE.name}, {sc.res}x{sc.res}, display {sc.display_spp} spp), "
        f"{scale_note}. Reference 1: the converged patch solution of the same atlas (a direct solve, "
        f"{sc.solve_rays} rays per patch; estimated error {ref_err:.2%}); it is the expectation of the "
        "jittered operator, so the paper's fixed grid offset shows its grid bias against it too. "
        f"Reference 2: Mitsuba's path at {sc.path_ref_spp} spp, full depth. "
        f"Verdict rule: a final error more than {BIAS_FACTOR:g}x sqrt(self-estimate^2 + reference error^2) "
        "is a bias; seed-mean error: the error of the mean over seeds (a variance shrinks like "
        "1/sqrt(seeds), a bias does not). The first step (atlas build, JIT compile) takes "
        f"{first:.2f} s (median), reported apart from the time axis; path's warm-up render "
        f"{path_curve['compile_seconds']:.2f} s. pi_powers is exact only for its first 50000 values "
        "(PI_POWERS_MAX), so its run stops at 50000 / (values per step) steps where that is shorter. "
        "Self-estimates are shown for the patch error only (batch means of patch iterates). "
        "Patch solution exported as per-shape EXR textures in textures/."
    )
    tables = [
        Table(
            "Final errors per generator (area-weighted patch L1 vs the patch solution; image L1 vs path)",
            (
                "setting",
                "generator",
                "runs",
                "median error",
                "min",
                "max",
                "self-estimate",
                "error / explained",
                "seed-mean error",
                "image error vs path",
                "verdict",
            ),
            rows,
        ),
        Table(
            "Equal time: image error (median over seeds) of stochastic iteration and path at the equal "
            "time T (the shorter run's wall time; curves interpolated log-log)",
            ("SI run", "SI seconds", "SI final image error", "T (s)", "SI at T", "path at T", "wins at T"),
            t_rows,
        ),
    ]
    return [
        Section(
            "Cornell box: Figs. 4 and 5, and error against time",
            text,
            f4 + figs + figs_time,
            tables,
            findings=findings(rows, t_rows),
        )
    ]


def findings(rows, t_rows) -> list[Finding]:
    """The paper's claims on the Cornell box, judged from the final-error
    table's ``rows`` and the equal-time table's ``t_rows``."""
    by = {(r[0], r[1]): r for r in rows}

    def say(setting, gen):
        r = by[(setting, gen)]
        return f"{gen} {r[3]:.1%} ({r[10]})"

    out = []
    fail, fine = ("halton", "hammersley"), ("rand", "pi_powers", "pcg32")
    if all(("paper", g) in by for g in fail + fine):
        ok_fail = sum(by[("paper", g)][10] == "bias" for g in fail)
        ok_fine = sum(by[("paper", g)][10] == "variance" for g in fine)
        verdict = (
            "confirmed"
            if ok_fail == len(fail) and ok_fine == len(fine)
            else "not confirmed"
            if ok_fail == 0
            else "partly"
        )
        out.append(
            Finding(
                "Fig. 5, the paper's setting (one direction, fixed offset): the low-discrepancy "
                "sequences do not converge to the solution; rand, pi_powers and a good generator do",
                ", ".join(say("paper", g) for g in fail + fine),
                verdict,
            )
        )
    defaults = [r for r in rows if r[0] == "defaults"]
    if defaults:
        biased = [r[1] for r in defaults if r[10] == "bias"]
        out.append(
            Finding(
                "Random directions and jitter per step (the integrator's defaults) make every generator converge",
                f"{len(defaults) - len(biased)} of {len(defaults)} generators show variance only"
                + (f"; bias: {', '.join(biased)}" if biased else "")
                + f" (final errors {min(r[3] for r in defaults):.1%}-{max(r[3] for r in defaults):.1%})",
                "confirmed" if not biased else "not confirmed",
            )
        )
    best = next((r for r in t_rows if r[0] == "pcg32, defaults"), None)
    if best is not None:
        winner = best[6]
        out.append(
            Finding(
                "At equal time on the open Cornell box, which method has the lower image error "
                "(stochastic iteration or Mitsuba's path)?",
                f"at {best[3]:.1f} s: SI {best[4]:.1%}, path {best[5]:.1%}",
                {"SI": "SI ahead", "path": "path ahead"}.get(winner, "even"),
            )
        )
    return out
