"""Study: the stiff closed furnace (scenes/furnace_cube.xml) at rho = 0.9,
0.99 and 0.999, where the exact radiance is ``Le / (1 - rho)`` everywhere.

Stochastic iteration's area-weighted relative L1 error of the patch mean
against the exact answer, against wall time, in the paper's setting (one
direction per step, fixed offset, ``L_0 = Le``, a plain mean), with the
integrator's defaults but the paper's start (``L_0 = Le``), the same with a
fixed burn-in (the first iterates, low because ``L_0 = Le``, left out of
the mean), and with the integrator's defaults (the ambient start and
``burn_in = auto``), beside Mitsuba's ``path`` on the same scene (its
image's relative L1 error at 1 .. 4096 spp, 1 .. 1024 at quick scale,
against its render time). ``path``'s Russian roulette caps the survival
probability at 0.95, so above an albedo of about 0.975 its estimator has
infinite variance: every comparison uses MEDIANS over seeds.

Each (rho, setting, seed) curve is one resumable piece
(:mod:`si_mitsuba.study.runner`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study.output import save_figure, write_json
from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.runner import error_at_time
from si_mitsuba.study.scaffold import BATCHES, Scale, checkpoints, load_integrator, sampler
from si_mitsuba.transport.settings import PAPER

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "furnace_cube.xml"
RHOS = (0.9, 0.99, 0.999)
PER_DECADE = 5  # checkpoints per decade of steps


@dataclass(frozen=True)
class FurnaceScale(Scale):
    """The study's scale: lines, patch budget, steps and seeds of
    stochastic iteration; path's spp and seeds."""

    lines: int
    patches: int
    steps: int
    seeds: int
    path_spps: tuple
    path_seeds: int


QUICK = FurnaceScale(lines=64, patches=600, steps=2000, seeds=2, path_spps=tuple(2**k for k in range(9)), path_seeds=4)
FULL = FurnaceScale(
    lines=128, patches=1536, steps=30000, seeds=8, path_spps=tuple(2**k for k in range(13)), path_seeds=8
)


def scale(full: bool) -> FurnaceScale:
    return FULL if full else QUICK


def settings(rho: float, steps: int) -> dict:
    """The curves: the paper's setting (D = 1, fixed offset, ``L_0 = Le``, a
    plain mean), the defaults with the paper's iteration (``L_0 = Le``,
    burn_in 0), with a fixed burn-in, the previous round's defaults (the
    ambient start, burn_in auto, no control variate) and the integrator's
    defaults (those with the control variate, ``control = auto``)."""
    # The fixed burn-in: a few time constants 1/(1-rho) of the start-up, at
    # most a third of the run.
    burn = int(min(steps // 3, round(3.0 / (1.0 - rho))))
    return {
        "paper (D=1, fixed)": {"directions": 1, "offset": "fixed", **PAPER},
        "D=6, L_0 = Le": dict(PAPER),
        f"D=6, L_0 = Le, burn_in {burn}": {"start": "emission", "burn_in": burn, "control": "none"},
        "old defaults (no control)": {"control": "none"},
        "defaults": {},
    }


def _piece(scene_ref, sc, rho, opts, seed):
    from si_mitsuba.study.metrics import expected_relative_l1, patch_relative_l1
    from si_mitsuba.study.runner import iteration_curve

    exact = 1.0 / (1.0 - rho)

    def compute(key, ckpt):
        scene = scene_ref.get()  # a piece carries the scene by reference (it may run on a Dask worker)
        integ = load_integrator(lines=sc.lines, patches=sc.patches, sampler=sampler("pcg32", seed), **opts)

        def measure(it, bm):
            L, A = it.patch_radiance(), it.patch_areas()
            rec = {
                "error": patch_relative_l1(L, np.full_like(L, exact), A),
                "self_error": None,
                "mean": float(A @ L.mean(axis=1) / A.sum()),
            }
            if bm.complete >= bm.batches:
                rec["self_error"] = expected_relative_l1(bm.mean(), bm.stderr(), A)
            return rec

        rec = iteration_curve(
            integ,
            scene,
            sc.steps,
            checkpoints(sc.steps, PER_DECADE),
            measure,
            checkpoint=ckpt,
            checkpoint_seconds=30.0,
            batches=BATCHES,
        )
        rec.update(rho=rho, seed=seed, options=opts, integrator=str(integ), patches=int(integ.atlas.count))
        return rec

    return compute


def run(out: Path, full: bool) -> list[Section]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.cluster import SceneRef
    from si_mitsuba.study.references import load_scene, path_error_curve
    from si_mitsuba.study.runner import run_pieces

    sc = scale(full)
    out = Path(out)
    figures, rows, text_bits = [], [], []
    summary = {"scale": sc.as_dict(), "rho": {}}
    for rho in RHOS:
        exact = 1.0 / (1.0 - rho)
        scene = load_scene(SCENE, {"rho": rho})
        sets = settings(rho, sc.steps)
        pieces, index, piece_settings = {}, {}, {}
        scene_ref = SceneRef(SCENE, {"rho": rho}, scene)
        for name, opts in sets.items():
            for seed in range(1, 1 + sc.seeds):
                key = f"rho{rho}_{'_'.join(f'{k}{v}' for k, v in sorted(opts.items())) or 'defaults'}_s{seed}"
                pieces[key] = _piece(scene_ref, sc, rho, opts, seed)
                piece_settings[key] = {"rho": rho, "options": opts, "generator": "pcg32", "seed": seed}
                index.setdefault(name, []).append(key)
        res = run_pieces(out / "curves", pieces, desc=f"furnace rho={rho}", scale=sc, settings=piece_settings)
        # path: its image against the constant exact image (32 x 32 film)
        ref = np.full((32, 32, 3), exact, np.float32)
        path = path_error_curve(
            SCENE,
            spps=sc.path_spps,
            seeds=range(1, 1 + sc.path_seeds),
            reference=ref,
            params={"rho": rho},
            out=out / f"path_rho{rho}.json",
        )

        fig, ax = plt.subplots(figsize=(7, 5))
        per = {}
        for (name, keys), color in zip(index.items(), ("tab:red", "tab:orange", "tab:blue", "tab:green")):
            runs = [res[k] for k in keys]
            t = np.median([r["seconds"] for r in runs], axis=0)
            e = np.array([[x["error"] for x in r["records"]] for r in runs])
            med = np.median(e, axis=0)
            ok = t > 0
            ax.loglog(t[ok], med[ok], color=color, marker=".", label=f"SI {name} (median of {len(runs)})")
            ax.fill_between(t[ok], e.min(axis=0)[ok], e.max(axis=0)[ok], color=color, alpha=0.15)
            s = np.array([[np.nan if x["self_error"] is None else x["self_error"] for x in r["records"]] for r in runs])
            final_self = float(np.median(s[:, -1]))
            per[name] = {
                "curve_seconds": t.tolist(),
                "curve_error": med.tolist(),
                "seconds": float(t[-1]),
                "median_error": float(med[-1]),
                "min": float(e[:, -1].min()),
                "max": float(e[:, -1].max()),
                "self_error": final_self,
                "steps": sc.steps,
                "mean_final": float(np.median([r["records"][-1]["mean"] for r in runs])),
            }
        pe = np.asarray(path["error"])
        ax.loglog(path["median_seconds"], path["median_error"], "k-o", label=f"path (median of {pe.shape[1]})")
        ax.fill_between(path["median_seconds"], pe.min(axis=1), pe.max(axis=1), color="k", alpha=0.1)
        ax.set_xlabel("wall time, s (JIT compile and first step excluded)")
        ax.set_ylabel("relative L1 error vs exact Le/(1-rho)")
        ax.set_title(f"closed furnace, rho = {rho} (exact {exact:g})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        f = save_figure(fig, out / f"furnace_rho{rho}.png")
        figures.append(
            Figure(
                f,
                f"Closed furnace at rho = {rho}: median error over seeds (band: min..max) "
                "against wall time for stochastic iteration's settings and Mitsuba's path "
                f"({sc.path_spps[0]}..{sc.path_spps[-1]} spp); exact answer {exact:g}.",
            )
        )
        best_si = min(per, key=lambda n: per[n]["median_error"])
        i_last = len(path["spp"]) - 1
        for name, p in per.items():
            T = min(p["seconds"], path["median_seconds"][i_last])  # the longest common time
            si_T = error_at_time(T, p["curve_seconds"], p["curve_error"])
            path_T = error_at_time(T, path["median_seconds"], path["median_error"])
            p.update(equal_time=T, si_at_T=si_T, path_at_T=path_T)
            rows.append(
                (
                    rho,
                    name,
                    p["steps"],
                    p["seconds"],
                    p["median_error"],
                    p["min"],
                    p["max"],
                    p["self_error"],
                    p["mean_final"],
                    T,
                    si_T,
                    path_T,
                    "SI" if si_T < path_T else ("path" if path_T < si_T else "-"),
                )
            )
        rows.append(
            (
                rho,
                f"path {path['spp'][i_last]} spp",
                path["spp"][i_last],
                path["median_seconds"][i_last],
                path["median_error"][i_last],
                float(pe[i_last].min()),
                float(pe[i_last].max()),
                None,
                None,
                None,
                None,
                None,
                "",
            )
        )
        summary["rho"][str(rho)] = {
            "si": per,
            "path": {k: path[k] for k in ("spp", "median_error", "median_seconds", "compile_seconds")},
        }
        text_bits.append(
            f"rho = {rho}: best SI setting {best_si} ({per[best_si]['median_error']:.3g} after "
            f"{per[best_si]['seconds']:.2f} s); path {path['median_error'][i_last]:.3g} after "
            f"{path['median_seconds'][i_last]:.2f} s at {path['spp'][i_last]} spp."
        )
    write_json(out / "summary.json", summary)
    text = (
        "The closed furnace (inside of a cube, Le = 1, reflectance rho; exact L = 1/(1-rho) everywhere), "
        f"{'the full scale' if full else 'quick scale'}: {sc.steps} steps of stochastic iteration with "
        f"{sc.lines}x{sc.lines} lines, {sc.patches} patches budget, pcg32, {sc.seeds} seeds per "
        f"setting; path at {sc.path_spps[0]}..{sc.path_spps[-1]} spp over {sc.path_seeds} seeds "
        "(32x32 image, box filter). Errors: SI area-weighted patch L1, path image L1, both relative to the "
        "exact answer. Mitsuba's path caps its Russian-roulette survival at 0.95, so above an albedo of about "
        "0.975 its variance is infinite and its mean swings by large factors: all comparisons are MEDIANS over "
        "seeds. Equal time T: the longer of the two runs cut to the shorter one's wall time; each median "
        "curve is interpolated log-log at T. " + " ".join(text_bits)
    )
    table = Table(
        "Which wins where: final median errors (SI after all steps; path at its largest spp) and both "
        "median errors at the equal time T",
        (
            "rho",
            "method",
            "steps / spp",
            "seconds",
            "median error",
            "min",
            "max",
            "SI self-estimate",
            "SI median patch mean",
            "T (s)",
            "SI at T",
            "path at T",
            "wins at T",
        ),
        rows,
    )
    return [
        Section(
            "Stiff furnace: stochastic iteration against path at equal time",
            text,
            figures,
            [table],
            findings=findings(rows),
        )
    ]


def findings(rows) -> list[Finding]:
    """At equal time in the closed furnace, with the defaults: who wins at
    each albedo (from the table's ``rows``)."""
    picked = [r for r in rows if r[1] == "defaults" and r[10] is not None]
    if not picked:
        return []
    wins = [r for r in picked if r[12] == "SI"]
    measured = "; ".join(f"rho = {r[0]:g}: SI {r[10]:.1%}, path {r[11]:.1%} at {r[9]:.1f} s" for r in picked)
    verdict = (
        "SI ahead at every albedo"
        if len(wins) == len(picked)
        else "path ahead at every albedo"
        if not wins
        else f"SI ahead at rho = {', '.join(f'{r[0]:g}' for r in wins)}"
    )
    return [
        Finding(
            "At equal time in the closed stiff furnace, with the integrator's defaults, which method "
            "has the lower error?",
            measured,
            verdict,
        )
    ]
