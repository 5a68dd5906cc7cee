"""Study: the solver's pace. Per-patch error at equal wall time
on the Cornell box over a grid of bundle resolutions ``lines`` (multiples of
the pace rule's pick, so the grid follows the patch size) with
``directions = round(budget / lines^2)`` filling the same budget of lines
per step, beside the rule's own pick (``lines`` and ``directions`` unset:
``si_mitsuba.transport.operators.directions.pace``).

The cells run interleaved in slices of wall time
(:mod:`si_mitsuba.study.equal_time`), each with the integrator's defaults
but ``lines`` and ``directions``; the error is the area-weighted relative
L1 over the patches that do not emit, against the direct patch solve
(:func:`~si_mitsuba.study.patch_solve.converged_patch_solution`, cached).
The whole grid is one resumable piece per seed: its cells must share one
stretch of wall time to be compared.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study.output import save_figure, write_json
from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.scaffold import Scale, integrator_dict, sampler

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
# The grid's bundle resolutions, as multiples of the rule's.
FACTORS = (0.5, 0.75, 1.5, 2.0, 4.0)


@dataclass(frozen=True)
class PaceScale(Scale):
    """The study's scale: patch budget, step time per cell and checkpoints
    (fractions of it), seeds, and the reference's rays per patch."""

    patches: int
    seconds: float
    fractions: tuple
    seeds: int
    solve_rays: int


QUICK = PaceScale(patches=1024, seconds=2.0, fractions=(0.25, 0.5, 1.0), seeds=1, solve_rays=4096)
FULL = PaceScale(patches=4608, seconds=12.0, fractions=(1 / 12, 0.283, 0.5, 1.0), seeds=3, solve_rays=65536)


def _grid(rule_lines: int, budget: int) -> list[tuple[int, int]]:
    cells = {max(4, int(round(f * rule_lines))) for f in FACTORS} - {rule_lines}
    return [(n, max(1, round(budget / n**2))) for n in sorted(cells)]


def _piece(scene_ref, sc, seed, out: Path):
    from si_mitsuba.study.equal_time import run_interleaved, warm_integrator
    from si_mitsuba.study.metrics import patch_relative_l1
    from si_mitsuba.study.patch_solve import converged_patch_solution, non_emitting
    from si_mitsuba.transport.operators.directions import typical_patch_edge

    def compute(key, ckpt):
        scene = scene_ref.get()

        def props(**kw):
            return integrator_dict(patches=sc.patches, sampler=sampler("pcg32", seed), **kw)

        rule = warm_integrator(props(), scene)
        atlas, op = rule.atlas, rule.operator.bundles  # (the lines' operator, inside a control or the first shot)
        ref, info = converged_patch_solution(
            scene, atlas, rays_per_patch=sc.solve_rays, cache_dir=out, scene_file=SCENE
        )
        keep = non_emitting(atlas)
        A = rule.patch_areas()
        cells = _grid(op.lines, op.lines_per_step)
        integs = [warm_integrator(props(lines=n, directions=d), scene) for n, d in cells] + [rule]
        integs.append(warm_integrator(props(control="none", emitter_shot=False), scene))  # old defaults: lines alone
        marks = [f * sc.seconds for f in sc.fractions]
        runs = run_interleaved(
            scene, integs, sc.seconds, marks, lambda i: patch_relative_l1(i.patch_radiance()[keep], ref[keep], A[keep])
        )
        h, d = typical_patch_edge(atlas.area64), 2 * op.radius
        rows = [
            {
                "lines": n,
                "directions": dd,
                "rule": i >= len(cells),
                "old": i > len(cells),
                "k": n * h / d,
                "ms_per_step": 1e3 * r["seconds"] / r["steps"],
                "errors": r["values"],
                "steps": r["at_steps"],
            }
            for i, ((n, dd), r) in enumerate(zip(cells + [(op.lines, op.directions)] * 2, runs, strict=True))
        ]
        return {
            "rows": rows,
            "seconds": marks,
            "patches": int(atlas.count),
            "edge": h,
            "diameter": d,
            "reference_error": info.get("relative_error_estimate_non_emitting"),
            "integrator": str(rule),
            "seed": seed,
        }

    return compute


def run(out: Path, full: bool) -> list[Section]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.cluster import SceneRef
    from si_mitsuba.study.references import load_scene
    from si_mitsuba.study.runner import run_pieces

    sc = FULL if full else QUICK
    out = Path(out)
    scene = load_scene(SCENE, {})
    scene_ref = SceneRef(SCENE, {}, scene)
    pieces = {f"grid_s{s}": _piece(scene_ref, sc, s, out) for s in range(1, 1 + sc.seeds)}
    res = run_pieces(out / "grids", pieces, desc="pace grid", scale=sc, settings={k: {"seed": k} for k in pieces})
    first = res["grid_s1"]
    marks = first["seconds"]
    # The rows: the grid, the rule's pick, and (rows marked "old") the rule with the old defaults (the lines alone:
    # no control variate, no first shot of area lights).
    old_rows = [i for i, r in enumerate(first["rows"]) if r.get("old")]
    keys = [(r["lines"], r["directions"], r["rule"]) for r in first["rows"] if not r.get("old")]
    med = {}
    for i, k in enumerate(keys):
        med[k] = np.median(np.array([res[p]["rows"][i]["errors"] for p in pieces]), axis=0)
    rule = [k for k in keys if k[2]][0]
    old = np.median(np.array([res[p]["rows"][old_rows[0]]["errors"] for p in pieces]), axis=0) if old_rows else None
    best = min((k for k in keys if not k[2]), key=lambda k: med[k][-1])
    rows = []
    for k in sorted(keys):
        r = next(x for x in first["rows"] if (x["lines"], x["directions"], x["rule"]) == k)
        rows.append(
            (
                k[0],
                k[1],
                "rule" if k[2] else "",
                round(r["k"], 2),
                round(r["ms_per_step"], 2),
                *[float(e) for e in med[k]],
            )
        )
    if old is not None:
        r = first["rows"][old_rows[0]]
        rows.append(
            (
                rule[0],
                rule[1],
                "rule, old defaults",
                round(r["k"], 2),
                round(r["ms_per_step"], 2),
                *[float(e) for e in old],
            )
        )
    fig, ax = plt.subplots(figsize=(6, 4))
    ks = sorted(keys, key=lambda k: k[0])
    kx = {k: next(x["k"] for x in first["rows"] if (x["lines"], x["directions"], x["rule"]) == k) for k in keys}
    ax.semilogy([kx[k] for k in ks if not k[2]], [med[k][-1] for k in ks if not k[2]], "o-", label="grid")
    ax.semilogy([kx[rule]], [med[rule][-1]], "r*", ms=12, label=f"rule ({rule[0]} x {rule[1]})")
    if old is not None:
        ax.semilogy([kx[rule]], [old[-1]], "kx", ms=10, label="rule, old defaults (the lines alone)")
    ax.set_xlabel("lines per patch edge k = lines h / d")
    ax.set_ylabel(f"relative L1 error after {marks[-1]:.1f} s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    f = save_figure(fig, out / "pace_grid.png")
    ratio = float(med[rule][-1] / med[best][-1])
    write_json(
        out / "summary.json",
        {
            "scale": sc.as_dict(),
            "rule": list(rule[:2]),
            "best": list(best[:2]),
            "ratio": ratio,
            "old_defaults": None if old is None else [float(e) for e in old],
            "rows": rows,
            "seconds": marks,
        },
    )
    text = (
        f"Cornell box, {first['patches']} patches (budget {sc.patches}), {sc.seeds} seed(s), "
        f"{sc.seconds:g} s of step time per cell, the cells interleaved; median over seeds. Reference: the "
        f"direct patch solve with {sc.solve_rays} rays per patch (its own estimated error "
        f"{100 * (first['reference_error'] or 0):.2f} %). Every cell casts about the same lines per step."
    )
    table = Table(
        "Error at equal time over the grid (lines x directions) and the rule's pick",
        ("lines", "directions", "", "k", "ms/step", *[f"error at {m:.2f} s" for m in marks]),
        rows,
    )
    finding = Finding(
        "Is the pace rule's default within 15 % of the best grid point's error at equal time?",
        f"rule {rule[0]} x {rule[1]}: {med[rule][-1]:.2%}; best grid {best[0]} x {best[1]}: "
        f"{med[best][-1]:.2%} after {marks[-1]:.1f} s",
        f"x{ratio:.2f} of the best ({'within' if ratio <= 1.15 else 'NOT within'} 15 %)",
    )
    findings = [finding]
    if old is not None:
        findings.append(
            Finding(
                "The defaults against the lines alone (no control variate, no first shot) at the rule's pick?",
                f"{med[rule][-1]:.2%} against {old[-1]:.2%} after {marks[-1]:.1f} s",
                f"x{med[rule][-1] / old[-1]:.2f} of the old defaults' error",
            )
        )
    return [
        Section(
            "Pace: bundle resolution and directions at equal time",
            text,
            [Figure(f, "Error after the last checkpoint against lines per patch edge; the star: the rule.")],
            [table],
            findings=findings,
        )
    ]
