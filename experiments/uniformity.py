"""k-uniformity of every generator's 1D stream: how evenly consecutive
k-tuples (k = 1..4) fill the unit cube (:mod:`si_mitsuba.generators.uniformity`).

Stochastic iteration feeds consecutive values to consecutive steps, so its
k-th order term integrates over consecutive k-tuples (paper, section II).
For each generator the study measures a chi-square of non-overlapping
k-tuples on a grid (ratio to its expectation and p-value), the share of
overlapping pairs near the diagonal (Halton's pairs avoid it, Hammersley's
lie on it), and the share of 2^16 fine bins the values hit (rand's 32768
levels fill at most half). ``pi_powers`` runs as far as its exact length
allows.

Data: ``uniformity.json`` (reused when the settings are unchanged).
Run alone: ``python -m experiments.uniformity [--full] [--out DIR]``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from si_mitsuba.study.scaffold import Scale

SEED = 1
KS = (1, 2, 3, 4)


@dataclass(frozen=True)
class UniformityScale(Scale):
    """The study's scale: values per generator, pi_powers' values (None: its
    whole exact length), points in the pair scatter plots."""

    n: int
    pi_n: int | None
    scatter: int


# quick: well under a minute on 2 cores; full: ten times the values (pi_powers: its whole length)
SCALES = {
    False: UniformityScale(n=200_000, pi_n=10_000, scatter=3000),
    True: UniformityScale(n=2_000_000, pi_n=None, scatter=5000),
}
SCATTER_NAMES = ("rand", "mt19937", "pcg32", "halton", "hammersley", "pi_powers")


def _settings(full: bool) -> dict:
    from si_mitsuba import generators as G

    sc = SCALES[full]
    return dict(
        n=sc.n,
        pi_n=sc.pi_n or G.PI_POWERS_MAX,
        seed=SEED,
        ks=list(KS),
        scatter=sc.scatter,
        names=G.names(),
        hammersley_m=G.HAMMERSLEY_M,
    )


def _compute(settings: dict) -> dict:
    from si_mitsuba.generators import uniformity as U

    results = {}
    for name in settings["names"]:
        n = settings["pi_n"] if name == "pi_powers" else settings["n"]
        results[name] = U.diagnose(name, n, ks=settings["ks"], seed=settings["seed"])
    return results


def _load_or_compute(out: Path, full: bool) -> dict:
    from si_mitsuba.study.output import read_json_if, write_json

    settings = _settings(full)
    path = out / "uniformity.json"
    old = read_json_if(path, settings)
    if old is not None:
        return old
    data = dict(settings=settings, results=_compute(settings))
    write_json(path, data)
    return data


def _scatter_figure(out: Path, count: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba import generators as G
    from si_mitsuba.study.output import save_figure

    fig, axes = plt.subplots(2, 3, figsize=(12, 8))
    for ax, name in zip(axes.flat, SCATTER_NAMES):
        x = G.create(name, SEED).uniform(count + 1)
        ax.plot(x[:-1], x[1:], ",", color="k", alpha=0.7)
        ax.plot([0, 1], [0, 1], color="tab:red", lw=0.6, alpha=0.5)
        ax.set_title(f"{name}: pairs (x_i, x_i+1), i = 1..{count}", fontsize=9)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    return save_figure(fig, out / "uniformity_pairs.png")


def _chi_figure(out: Path, results: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba.study.output import save_figure

    fig, ax = plt.subplots(figsize=(8, 5))
    for i, (name, r) in enumerate(results.items()):
        ks = [c["k"] for c in r["chi_square"]]
        ratio = [max(c["ratio"], 1e-4) for c in r["chi_square"]]
        ls = "--" if name in ("halton", "hammersley", "pi_powers") else "-"
        ax.semilogy(ks, ratio, ls, marker="o", label=f"{name} (n = {r['n']})", color=plt.get_cmap("tab10")(i % 10))
    ax.axhspan(0.7, 1.4, color="0.85", zorder=0, label="typical for a uniform stream")
    ax.set_xticks(list(KS))
    ax.set_xlabel("tuple dimension k (consecutive values)")
    ax.set_ylabel("chi-square / degrees of freedom")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8)
    return save_figure(fig, out / "uniformity_chi_square.png")


def run(out: Path, full: bool = False) -> list:
    from si_mitsuba.study.report import Figure, Section, Table

    out = Path(out)
    data = _load_or_compute(out, full)
    results = data["results"]
    s = data["settings"]
    pairs = _scatter_figure(out, s["scatter"])
    chi = _chi_figure(out, results)

    header = (
        ["generator", "values"]
        + [f"k={k}: chi2/dof (p)" for k in s["ks"]]
        + ["pairs near diagonal (expected)", "fine bins hit (expected)"]
    )
    rows = []
    for name, r in results.items():
        cells = [f"{c['ratio']:.3g} ({c['p_value']:.2g}) b={c['bins']}" for c in r["chi_square"]]
        d, h = r["diagonal"], r["bins_hit"]
        rows.append(
            [
                name,
                r["n"],
                *cells,
                f"{d['measured']:.4f} ({d['expected']:.4f})",
                f"{h['measured']:.4f} ({h['expected']:.4f})",
            ]
        )
    text = (
        "Stochastic iteration uses consecutive values of one stream in consecutive steps, so the k-th "
        "order term needs consecutive k-tuples to be uniform in [0,1]^k (k-uniformity). Each generator's "
        "1D stream (seed 1) is cut into non-overlapping k-tuples and counted on a grid of b^k cells; for a "
        "uniform stream the chi-square statistic divided by its b^k - 1 degrees of freedom is about 1 and "
        "the p-value is not tiny. Halton and Hammersley are far too even in 1D (chi2/dof near 0: "
        "low discrepancy) and fail from k = 2 on, as the paper says; pi_powers is tested over its exact "
        f"length ({s['pi_n']} values here). The fine-bin column shows rand's lattice: its values are "
        f"k/32767, so at most half of 2^16 bins can be hit. Hammersley with m = {s['hammersley_m']} repeats "
        f"after {s['hammersley_m']} values, which the fine-bin column also shows."
    )
    return [
        Section(
            "Generators: k-uniformity of consecutive tuples",
            text,
            figures=[
                Figure(
                    pairs,
                    "Consecutive pairs of each 1D stream: the random generators fill the square; "
                    "Halton's pairs lie on a few lines that leave a band around the diagonal empty, and "
                    "Hammersley's lie on the diagonal itself (its 1D stream i/m increases by 1/m).",
                ),
                Figure(
                    chi,
                    "Chi-square of non-overlapping k-tuples divided by its degrees of freedom, per "
                    "generator and k: about 1 means uniform; Halton and Hammersley are far below 1 at "
                    "k = 1 and thousands of times above it from k = 2 on (ratios below 1e-4, "
                    "Halton's exact 0 at k = 1, are drawn at 1e-4).",
                ),
            ],
            tables=[
                Table(
                    f"k-uniformity diagnostics (seed {s['seed']}); p: upper-tail p-value, b: cells per axis",
                    header,
                    rows,
                )
            ],
        )
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("out/uniformity"))
    args = ap.parse_args(argv)
    import si_mitsuba  # noqa: F401  (variant, plugins)

    for section in run(args.out, args.full):
        print(section.title)
        for t in section.tables:
            print(" | ".join(t.header))
            for row in t.rows:
                print(" | ".join(str(c) for c in row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
