"""The scalar model's error curves: the paper's Figs. 1-3, with spread.

For a = 0.9, 0.99 and 0.99969 (= 1 - 10/RAND_MAX) and every generator, the
stochastic iteration of ``L = Le + a L`` (:mod:`si_mitsuba.scalar`) is run
for many seeded trials side by side; the figures show the median relative
error against the number of iterations and against wall time, with the
10-90 % band over trials, one single-seed curve (as the paper shows), and the
error an ideal generator would have. The deterministic sequences (halton,
hammersley, pi_powers) have one stream each and run as far as their length
allows. A table gives the limit each generator converges to and whether its
final error is bias or variance.

Data go to ``data/a<a>/<generator>.json`` as each run finishes and are reused
when the study runs again with the same settings (resumption).

Run alone: ``python -m experiments.scalar_model [--full] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study.scaffold import Scale

A_VALUES = (0.9, 0.99, 0.99969)
SEED = 1  # trial t uses seed SEED + t
Z_BIAS = 3.0  # |bias| > Z_BIAS standard errors: the generator is biased


@dataclass(frozen=True)
class ScalarScale(Scale):
    """The study's scale: steps, trials per seeded generator, checkpoints
    per decade (:func:`si_mitsuba.scalar.default_checkpoints`)."""

    iterations: int
    trials: int
    per_decade: int


# quick: the whole study in about a minute on 2 cores; full: the paper's 10^7 steps
SCALES = {
    False: ScalarScale(iterations=10**6, trials=100, per_decade=8),
    True: ScalarScale(iterations=10**7, trials=200, per_decade=12),
}


def _settings(name: str, a: float, full: bool) -> dict:
    from si_mitsuba import generators as G
    from si_mitsuba import scalar

    sc = ScalarScale.of(SCALES[full])
    deterministic = G.is_deterministic(name)
    iterations = sc.iterations
    note = ""
    if deterministic:
        limit = scalar.sequence_length(name)
        if limit is not None and limit < iterations:
            iterations = limit
            note = f"{name} has {limit} values: run to its end"
    return dict(
        generator=name,
        a=a,
        iterations=iterations,
        trials=1 if deterministic else sc.trials,
        seed=SEED,
        Le=1.0,
        per_decade=sc.per_decade,
        note=note,
    )


def _run_one(path: Path, settings: dict) -> dict:
    """The data of one (a, generator) pair: read back if ``path`` holds the
    same settings, else computed and written."""
    from si_mitsuba import scalar
    from si_mitsuba.study.output import read_json_if, write_json

    old = read_json_if(path, settings)
    if old is not None:
        return old
    s = settings
    cps = scalar.default_checkpoints(s["iterations"], s["per_decade"])
    t0 = time.perf_counter()
    res = scalar.run(
        s["generator"], s["a"], s["iterations"], trials=s["trials"], seed=s["seed"], Le=s["Le"], checkpoints=cps
    )
    err = res.error()
    data = dict(
        settings=settings,
        checkpoints=res.checkpoints,
        seconds=res.seconds,
        exact=res.exact,
        estimate=res.estimate,
        final_sums=[str(int(x)) for x in res.sums[-1]],
        median_error=np.median(err, axis=1),
        q10_error=np.quantile(err, 0.1, axis=1),
        q90_error=np.quantile(err, 0.9, axis=1),
        single_seed_error=err[:, 0],
        run_seconds=time.perf_counter() - t0,
    )
    write_json(path, data)
    return data


def _limit_row(name: str, a: float, d: dict, ideal_mean: float, ideal_sd: float) -> list:
    """One row of the limit table: where the generator's estimate goes."""
    est = np.asarray(d["estimate"], dtype=np.float64)[-1]
    exact = d["exact"]
    T = est.size
    mean = float(np.mean(est))
    if T > 1:
        se = float(np.std(est, ddof=1) / math.sqrt(T))
        se_kind = "trials"
    else:
        se = ideal_sd  # one stream: compare with the spread an ideal generator would have
        se_kind = "ideal"
    z = (mean - ideal_mean) / se if se > 0 else math.inf * np.sign(mean - ideal_mean)
    verdict = "bias" if abs(z) > Z_BIAS else "variance"
    return [
        f"{a:g}",
        name,
        T,
        int(d["checkpoints"][-1]),
        mean / exact,
        se / exact,
        f"{se_kind}",
        (mean - exact) / exact,
        float(z),
        float(d["median_error"][-1]),
        verdict,
    ]


def _rand_levels_contraction(a: float) -> float:
    """P(r < a) for r uniform on rand()'s 32768 values j/32767: the contraction
    an ideal generator restricted to rand's levels would realise."""
    from si_mitsuba.generators import rand as R

    levels = np.arange(R.RAND_MAX + 1, dtype=np.float64) / float(R.RAND_MAX)
    return np.count_nonzero(levels < a) / levels.size


def _figure(a: float, results: dict, ideal: dict, out: Path):
    """Three panels: seeded generators against iterations (median, 10-90 % band,
    one single-seed curve), the deterministic sequences against iterations,
    and every generator's median against wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba.study.output import save_figure

    fig, axes = plt.subplots(1, 3, figsize=(18, 5.2), sharey=True)
    colors = {name: plt.get_cmap("tab10")(i % 10) for i, name in enumerate(results)}
    tiny = 1e-12  # log axes: an exact hit (error 0) is drawn at the bottom
    for ax in axes[:2]:
        ax.loglog(ideal["M"], ideal["q50"], color="k", lw=2.2, ls=":", label="ideal generator: median")
        ax.fill_between(
            ideal["M"], ideal["q10"], ideal["q90"], color="k", alpha=0.07, lw=0, label="ideal generator: 10-90 %"
        )
        ax.set_xlabel("number of iterations M")
    for name, d in results.items():
        c = colors[name]
        M = np.asarray(d["checkpoints"], dtype=np.float64)
        med = np.maximum(np.asarray(d["median_error"]), tiny)
        T = d["settings"]["trials"]
        if T > 1:
            ax = axes[0]
            ax.fill_between(
                M, np.maximum(d["q10_error"], tiny), np.maximum(d["q90_error"], tiny), color=c, alpha=0.10, lw=0
            )
            ax.loglog(M, med, color=c, lw=1.8, label=f"{name}: median of {T}")
            ax.loglog(M, np.maximum(d["single_seed_error"], tiny), color=c, lw=0.5, alpha=0.7)
            axes[2].loglog(np.asarray(d["seconds"]) / T, med, color=c, lw=1.6, label=name)
        else:
            axes[1].loglog(M, med, color=c, lw=1.8, ls="--", label=f"{name} (one stream)")
            axes[2].loglog(np.asarray(d["seconds"]), med, color=c, lw=1.6, ls="--", label=name)
    if "pcg32" in results:
        d = results["pcg32"]
        axes[1].loglog(
            d["checkpoints"],
            np.maximum(d["median_error"], tiny),
            color=colors["pcg32"],
            lw=1,
            label="pcg32: median (for comparison)",
        )
    axes[0].set_title("seeded generators (thin: one seed)")
    axes[1].set_title("deterministic sequences")
    axes[2].set_title("median error against wall time")
    axes[2].set_xlabel("wall time per trial (s) = lane-batch time / trials")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=7.5, loc="lower left")
    axes[0].set_ylabel("relative error |mean - exact| / exact")
    floor = min(
        float(np.asarray(d["q10_error"] if d["settings"]["trials"] > 1 else d["median_error"])[-1])
        for d in results.values()
    )
    axes[0].set_ylim(
        max(1e-7, 0.2 * floor) if floor > 0 else 1e-7,
        3 * max(1.0, max(float(np.max(d["median_error"])) for d in results.values())),
    )
    fig.suptitle(f"Scalar model L = Le + a L, a = {a}: error of stochastic iteration")
    return save_figure(fig, out / f"scalar_error_a{a}.png")


def run(out: Path, full: bool) -> list:
    from si_mitsuba import generators as G
    from si_mitsuba import scalar
    from si_mitsuba.study.report import Figure, Section, Table

    out = Path(out)
    names = G.names()
    figures, rows, notes = [], [], []
    summary = {}
    for a in A_VALUES:
        results = {}
        for name in names:
            s = _settings(name, a, full)
            if s["note"] and s["note"] not in notes:
                notes.append(s["note"])
            t0 = time.perf_counter()
            results[name] = _run_one(out / "data" / f"a{a}" / f"{name}.json", s)
            print(
                f"   scalar a={a} {name}: M={s['iterations']} x {s['trials']} trials, "
                f"median error {results[name]['median_error'][-1]:.3g} ({time.perf_counter() - t0:.1f} s)",
                flush=True,
            )
        M_all = np.unique(np.concatenate([np.asarray(d["checkpoints"]) for d in results.values()]))
        q = scalar.ideal_error_quantiles(a, M_all)
        ideal = dict(M=M_all, q10=q[0], q50=q[1], q90=q[2])
        path = _figure(a, results, ideal, out)
        a_eff = _rand_levels_contraction(a)
        rq = (1.0 - a) / (1.0 - a_eff)  # limit of i.i.d. draws on rand's levels / exact
        figures.append(
            Figure(
                path,
                (
                    f"a = {a}: relative error against iterations for the seeded generators (left: median over "
                    f"trials, 10-90 % band, thin single-seed curve, seed {SEED}) and the deterministic sequences "
                    f"(middle: their one stream), each with an ideal generator's median and 10-90 % band (dotted "
                    f"black: exact mean and variance of the estimate for i.i.d. uniform r, normal approximation); "
                    f"right: the medians against wall time per trial."
                ),
            )
        )
        for name, d in results.items():
            cps = np.asarray(d["checkpoints"])
            m, v = scalar.ideal_moments(a, [int(cps[-1])])
            rows.append(_limit_row(name, a, d, float(m[0]), float(math.sqrt(v[0]))))
        rand_check = {}
        if "rand" in results:
            # is rand's bias more than its 15-bit levels explain? compare with i.i.d. draws on them
            d = results["rand"]
            est = np.asarray(d["estimate"])[-1] / d["exact"]
            mq, _ = scalar.ideal_moments(a_eff, [int(d["checkpoints"][-1])], 1.0 - a)
            se = float(np.std(est, ddof=1) / math.sqrt(est.size))
            rand_check = dict(
                a_eff=a_eff,
                mean_over_exact=float(est.mean()),
                se=se,
                levels_ideal_over_exact=float(mq[0]),
                z=float((est.mean() - mq[0]) / se),
            )
        summary[str(a)] = dict(
            rand_quantized_limit_ratio=rq, rand_check=rand_check, ideal=dict(M=M_all, q10=q[0], q50=q[1], q90=q[2])
        )
    from si_mitsuba.study.output import write_json

    header = [
        "a",
        "generator",
        "trials",
        "M",
        "mean estimate / exact",
        "standard error / exact",
        "SE from",
        "relative bias",
        "z vs ideal",
        "median error",
        "verdict",
    ]
    write_json(out / "limits.json", dict(header=header, rows=rows, summary=summary, full=full))

    sc = ScalarScale.of(SCALES[full])
    rq_text = "; ".join(
        f"a = {a}: {100 * (summary[str(a)]['rand_quantized_limit_ratio'] - 1):+.3g} %" for a in A_VALUES
    )
    text = (
        f"The scalar model of section III: L = Le + a L solved by stochastic iteration, a*_m = 1 if r_m < a, "
        f"L_m = Le + a*_m L_(m-1), estimate = mean of L_1..L_M, exact solution Le/(1-a); Le = 1. Seeded "
        f"generators run {sc.trials} trials (seeds {SEED}..{SEED + sc.trials - 1}) for "
        f"{sc.iterations:.0e} steps as lanes of one compiled Dr.Jit loop; sums are exact integers."
        f"\n\nLimit table rule: 'bias' when the mean final estimate over trials differs from what an ideal "
        f"generator gives after the same M steps (its exact expectation, which includes the start-up bias "
        f"-a^2 (1-a^M) / (M (1-a)) of L_0 = Le) by more than {Z_BIAS:g} standard errors of that mean; "
        f"'variance' otherwise. A deterministic sequence has a single stream, so its standard error is the "
        f"ideal generator's standard deviation at that M."
        f"\n\nrand's uniform values are j/32767 (32768 levels), so even i.i.d. draws from its levels would "
        f"change the probability of r < a: the limit relative to the exact one would be {rq_text}. "
        f"A bias larger than that comes from the sequence's order (runs of consecutive values), which is the "
        f"paper's point about k-uniformity. Measured rand final estimate / exact against i.i.d. draws on its "
        f"levels after the same M (z = difference / standard error): "
        + "; ".join(
            f"a = {a}: {c['mean_over_exact']:.4f} +- {c['se']:.4f} vs {c['levels_ideal_over_exact']:.4f}, "
            f"z = {c['z']:+.2f}"
            for a in A_VALUES
            if (c := summary[str(a)]["rand_check"])
        )
        + "."
        + ("\n\n" + " ".join(notes) + "." if notes else "")
        + "\n\nEvery generator's values lie on a grid (rand: j/32767; pcg32: 2^-23, Mitsuba's next_float32; "
        "mt19937, mother, truerandom: 2^-32; drand48: 2^-48), so the model realises the contraction "
        "P(r < a) rather than a. Only rand's grid is coarse enough to matter at these a; near a = 1 the "
        "grids decide: at a = 1 - 1e-7 pcg32's values (at most 1 - 2^-23) never restart the iteration."
        + "\n\ntruerandom reads os.urandom (not reproducible between runs, not a physical source)."
        " Wall time is the lane batch's time divided by the trials (deterministic sequences run one lane),"
        " measured on 2 shared cores and including the first kernel compilation."
    )
    table = Table(
        "Where each generator converges: final estimate over trials (relative to the exact solution), "
        "its standard error, relative bias, z-score against an ideal generator, verdict",
        header,
        rows,
    )
    return [
        Section("Scalar model: error curves of the paper's Figs. 1-3", text, figures, [table], findings=findings(rows))
    ]


# Generators the paper calls good enough for the scalar model.
GOOD = ("drand48", "mt19937", "mother", "truerandom", "pcg32")


def findings(rows) -> list:
    """The scalar model's claims, judged from the limit table's ``rows``
    (a, generator, trials, M, mean/exact, se/exact, se from, bias, z,
    median error, verdict)."""
    from si_mitsuba.study.report import Finding

    by = {(r[0], r[1]): r for r in rows}
    out = []
    a_max = f"{max(A_VALUES):g}"
    if (a_max, "rand") in by:
        r = by[(a_max, "rand")]
        out.append(
            Finding(
                f"Scalar model at a = {a_max}: rand converges to a wrong value (a bias)",
                f"mean / exact {r[4]:.4f}, z = {r[8]:+.1f} after {r[3]:.0e} steps ({r[2]} trials)",
                "confirmed" if r[10] == "bias" else "not confirmed",
            )
        )
    good = [by[(a_max, g)] for g in GOOD if (a_max, g) in by]
    if good:
        biased = [r[1] for r in good if r[10] == "bias"]
        out.append(
            Finding(
                f"Scalar model at a = {a_max}: the good generators show only variance",
                f"median errors {min(r[9] for r in good):.3g}-{max(r[9] for r in good):.3g}"
                + (f"; bias: {', '.join(biased)}" if biased else ""),
                "confirmed" if not biased else "not confirmed",
            )
        )
    ld = [r for r in rows if r[1] in ("halton", "hammersley")]
    if ld:
        wrong = [r for r in ld if r[10] == "bias"]
        out.append(
            Finding(
                "Scalar model: Halton and Hammersley converge to wrong values at every a",
                "; ".join(f"{r[1]} a = {r[0]}: {r[4]:.3g} x exact" for r in ld),
                "confirmed" if len(wrong) == len(ld) else ("not confirmed" if not wrong else "partly"),
            )
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("out/scalar_model"))
    args = ap.parse_args(argv)
    import si_mitsuba  # noqa: F401  (variant and libLLVM)

    t0 = time.perf_counter()
    sections = run(args.out, args.full)
    for row in sections[0].tables[0].rows:
        print("  ".join(f"{c:.4g}" if isinstance(c, float) else str(c) for c in row))
    print(f"scalar_model: {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
