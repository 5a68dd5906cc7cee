"""Study: the Sierpinski tetrahedron in a lit room (the paper's Fig. 6) and how
the cost of a step grows.

Part 1 renders scenes/sierpinski.xml (level 4 quick, level 6 full; the PLY
generated into this study's folder when it is not the committed level 4)
with the stochastic_iteration integrator, its transport driven by ``rand``
(the paper's Fig. 6) and, for contrast, by ``pcg32``; after each checkpoint
of steps the image of the mean is compared with a Mitsuba ``path``
reference of the same XML (relative L1 over pixels and channels). Mitsuba's
``path`` error against its own render time, at low spp and other seeds, is
the equal-time comparison. Step times exclude the image renders; the first
step includes the JIT compilation.

Part 2 runs benchmarks/bench_cost.py (quick: 10^3..10^5 patches, 64..256
lines; full: 10^3..10^6, 64..1024) in a subprocess, so its memory figures
are its own, and shows its table and fitted growth exponents.

Writes ``result.json`` (settings, per generator the error and time at each
checkpoint), ``path_curve.json``, ``cost.json``, the images (EXR and PNG) and
the figures; a second run reuses what is there.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study.output import digest, read_json, read_json_or_none, save_figure, write_json
from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.scaffold import Scale
from si_mitsuba.study.timing import timed

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "sierpinski.xml"
BENCH = ROOT / "benchmarks" / "bench_cost.py"
GENERATORS = ("rand", "pcg32")


@dataclass(frozen=True)
class SierpinskiScale(Scale):
    """The study's scale: the set's level, the patch budget, the step counts
    measured, the path reference's spp, path's curve (spp) and the step
    counts whose images are kept."""

    level: int
    patches: int
    checkpoints: tuple
    path_spp: int
    path_curve_spp: tuple
    images: tuple


QUICK = SierpinskiScale(
    level=4,
    patches=16384,
    checkpoints=(1, 3, 10, 30, 100, 300),
    path_spp=512,
    path_curve_spp=(1, 4, 16, 64),
    images=(100, 300),
)
FULL = SierpinskiScale(
    level=6,
    patches=65536,
    checkpoints=(1, 3, 10, 30, 100, 300, 1000, 3000),
    path_spp=16384,
    path_curve_spp=(1, 4, 16, 64, 256, 1024),
    images=(100, 3000),
)


def _config(full: bool) -> SierpinskiScale:
    return FULL if full else QUICK


def _mesh(level: int, out: Path) -> Path:
    committed = ROOT / "scenes" / f"sierpinski_{level}.ply"
    if committed.is_file():
        return committed
    sys.path.insert(0, str(ROOT))
    from scenes.sierpinski import ensure_ply

    return ensure_ply(level, out)


def _curve(gen: str, params: dict, cfg: SierpinskiScale, reference: np.ndarray, out: Path) -> dict:
    """One continuous run with ``gen`` as transport sampler: error against
    the path reference at each checkpoint, step seconds, images."""

    from si_mitsuba.study.images import write_exr, write_png
    from si_mitsuba.study.metrics import relative_l1
    from si_mitsuba.study.references import load_scene

    scene = load_scene(SCENE, {**params, "transport": gen})
    integ = scene.integrator()
    integ.display = "patch"  # the paper's display (each hit shows its patch's mean)
    rows, done, elapsed = [], 0, 0.0
    for c in cfg.checkpoints:
        elapsed += timed(lambda n=c - done: integ.step(scene, n))[1]
        done = c
        image = np.asarray(integ.render_mean(scene))
        rows.append({"steps": c, "seconds": elapsed, "relative_l1_vs_path": relative_l1(image, reference)})
        if c in cfg.images:
            write_exr(out / f"si_{gen}_{c}.exr", image)
            write_png(out / f"si_{gen}_{c}.png", image)
        print(
            f"   sierpinski {gen}: {c} steps, {elapsed:.1f} s, L1 vs path {rows[-1]['relative_l1_vs_path']:.4f}",
            flush=True,
        )
    return {
        "rows": rows,
        "patches": integ.atlas.count,
        "integrator": str(integ),
        "transport_sampler": str(integ.transport_sampler).splitlines()[0],
        "values_per_step": integ.values_per_step,
    }


def _error_figure(result: dict, path_curve: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for gen, curve in result["runs"].items():
        steps = [r["steps"] for r in curve["rows"]]
        err = [r["relative_l1_vs_path"] for r in curve["rows"]]
        sec = [r["seconds"] for r in curve["rows"]]
        a.loglog(steps, err, "o-", label=f"stochastic iteration, {gen}")
        b.loglog(sec, err, "o-", label=f"stochastic iteration, {gen}")
    b.loglog(
        path_curve["median_seconds"],
        path_curve["median_error"],
        "s--",
        color="k",
        label=f"Mitsuba path (median of {len(path_curve['seeds'])} seed(s))",
    )
    a.set_xlabel("steps")
    b.set_xlabel("wall time (s; first step includes JIT)")
    for ax in (a, b):
        ax.set_ylabel("relative L1 vs path reference")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, out / "error.png")


def _cost_figure(cost: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(14, 4))
    for s in cost["strategies"]:
        p = [r for r in cost["rows"] if r["sweep"] == "patches" and r["strategy"] == s]
        a.loglog([r["patches"] for r in p], [r["seconds_per_step"] * 1e3 for r in p], "o-", label=s)
        b.loglog([r["patches"] for r in p], [r["held_bytes"] / 2**20 for r in p], "o-", label=s)
        ln = [r for r in cost["rows"] if r["sweep"] == "lines" and r["strategy"] == s]
        if ln:
            c.loglog([r["lines"] for r in ln], [r["seconds_per_step"] * 1e3 for r in ln], "o-", label=s)
    a.set_xlabel("patches")
    a.set_ylabel(f"ms per step (lines = {cost['patch_sweep_lines']})")
    b.set_xlabel("patches")
    b.set_ylabel("MiB held by operator and iterate")
    c.set_xlabel("lines (bundle = lines x lines)")
    c.set_ylabel("ms per step")
    from matplotlib.ticker import NullFormatter

    for ax in (a, b, c):
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, out / "cost.png")


def _cost(full: bool, out: Path) -> dict:
    cost_file = out / "cost.json"
    scale = "full" if full else "quick"
    cached = read_json_or_none(cost_file)
    if isinstance(cached, dict) and cached.get("scale") == scale and "fits" in cached:
        return cached
    cmd = [sys.executable, str(BENCH), "--out", str(cost_file), "--mesh-dir", str(out / "meshes")]
    if not full:
        cmd.insert(2, "--quick")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmarks/bench_cost.py failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}")
    print(proc.stdout, flush=True)
    return read_json(cost_file)


def _tail_slope(x, y) -> float:
    """Log-log slope over the last three points."""
    return float(np.polyfit(np.log(x[-3:]), np.log(y[-3:]), 1)[0])


def _reading(runs: dict, path_curve: dict) -> str:
    """The note's reading, worded from the numbers."""
    steps = np.array([r["steps"] for r in runs["rand"]["rows"]], float)
    err = {g: np.array([r["relative_l1_vs_path"] for r in runs[g]["rows"]]) for g in runs}
    sec = {g: np.array([r["seconds"] for r in runs[g]["rows"]]) for g in runs}
    slope = {g: _tail_slope(steps, err[g]) for g in runs}
    ratio = err["rand"][-1] / err["pcg32"][-1]
    text = (
        f"Over the last checkpoints the error falls as steps^{slope['rand']:.2f} with rand and "
        f"steps^{slope['pcg32']:.2f} with pcg32 (-0.5 is the rate of a mean of independent iterates; a "
        "slope flattening towards 0 is the floor of the piecewise-constant patch solution, which the path "
        "tracer does not have). "
    )
    if abs(ratio - 1) < 0.2:
        text += (
            f"rand's error is {ratio:.2f} times pcg32's: the curves lie on each other, so the 15-bit LCG "
            "shows no bias on this scene at this error level, as the paper's Fig. 6 found. "
        )
    else:
        text += (
            f"rand's error is {ratio:.2f} times pcg32's at the last checkpoint: the curves differ "
            "beyond their noise here. "
        )
    # Path at the stochastic iteration's wall time (interpolated in log-log).
    ps, pe = np.array(path_curve["median_seconds"]), np.array(path_curve["median_error"])
    t = sec["rand"][-1]
    if ps.min() <= t <= ps.max():
        e_path = float(np.exp(np.interp(np.log(t), np.log(ps), np.log(pe))))
        text += (
            f"At equal wall time ({t:.0f} s) Mitsuba's path reaches {e_path:.3f}, "
            f"{err['rand'][-1] / e_path:.1f} times lower than stochastic iteration with rand."
        )
    else:
        text += (
            f"Mitsuba's path reaches {pe[-1]:.3f} in {ps[-1]:.1f} s (its longest point), against "
            f"{err['rand'][-1]:.3f} in {t:.1f} s for stochastic iteration with rand."
        )
    return text


def run(out: Path, full: bool) -> list[Section]:
    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.images import write_png
    from si_mitsuba.study.references import path_error_curve, path_reference

    cfg = _config(full)
    mesh = _mesh(cfg.level, out)
    params = {"mesh": str(mesh.resolve()), "patches": cfg.patches}

    # ------------------------------------------------------------ Fig. 6
    ref = path_reference(SCENE, spp=cfg.path_spp, seed=0, params=params, cache_dir=out)
    write_png(out / "path.png", ref.image)
    result_file = out / "result.json"
    settings = {**cfg.as_dict(), "mesh": mesh.name}
    result = read_json_or_none(result_file) or {}
    if digest(result.get("settings")) != digest(settings):
        result = {"settings": settings, "runs": {}}
    for gen in GENERATORS:
        if gen not in result["runs"]:
            result["runs"][gen] = _curve(gen, params, cfg, ref.image, out)
            write_json(result_file, result)
    path_curve = path_error_curve(
        SCENE,
        spps=cfg.path_curve_spp,
        seeds=(1, 2) if full else (1,),
        reference=ref,
        params=params,
        out=out / "path_curve.json",
    )
    error_png = _error_figure(result, path_curve, out)

    last = cfg.checkpoints[-1]
    runs = result["runs"]
    err = {g: runs[g]["rows"][-1]["relative_l1_vs_path"] for g in runs}
    sec = {g: runs[g]["rows"][-1]["seconds"] for g in runs}
    rows = [
        (g, r["steps"], f"{r['seconds']:.2f}", f"{r['relative_l1_vs_path']:.4f}") for g in runs for r in runs[g]["rows"]
    ]
    rows += [
        ("path", f"{s} spp", f"{t:.2f}", f"{e:.4f}")
        for s, t, e in zip(path_curve["spp"], path_curve["median_seconds"], path_curve["median_error"])
    ]
    level = cfg.level
    text = (
        f"The Sierpinski tetrahedron of level {level} ({4 ** (level + 1):,} triangles, generated by "
        f"scenes/sierpinski.py) on the floor of the Cornell box's room (scenes/sierpinski.xml), "
        f"{runs['rand']['patches']:,} patches, rendered by stochastic iteration with the transport driven by "
        f"rand (the paper's Fig. 6) and by pcg32, against Mitsuba's path tracer at {cfg.path_spp} spp. "
        f"After {last} steps the image's relative L1 error against path is {err['rand']:.3f} with rand and "
        f"{err['pcg32']:.3f} with pcg32 ({sec['rand']:.0f} s and {sec['pcg32']:.0f} s of steps). "
        + _reading(runs, path_curve)
    )
    figures = [
        Figure(out / f"si_rand_{c}.png", f"Stochastic iteration with rand after {c} steps (sRGB, clamped).")
        for c in cfg.images
    ]
    figures.append(Figure(out / f"si_pcg32_{cfg.images[-1]}.png", f"The same with pcg32 after {cfg.images[-1]} steps."))
    figures.append(Figure(out / "path.png", f"Mitsuba's path tracer, {cfg.path_spp} spp, full depth (the reference)."))
    figures.append(
        Figure(
            error_png,
            "Relative L1 error of the image against the path reference, against "
            "steps (left) and wall time (right, with Mitsuba path at low spp).",
        )
    )
    fig6 = Section(
        "Sierpinski tetrahedron (Fig. 6): stochastic iteration with rand against path tracing",
        text,
        figures,
        [
            Table(
                "Relative L1 error against the path reference",
                ("method", "steps / spp", "seconds", "relative L1"),
                rows,
            )
        ],
    )

    # ------------------------------------------------------------ cost growth
    cost = _cost(full, out)
    cost_png = _cost_figure(cost, out)
    table = [
        (
            r["sweep"],
            r["level"],
            r["patches"],
            r["strategy"],
            r["lines"],
            f"{r['seconds_per_step'] * 1e3:.2f}",
            f"{r['held_bytes'] / 2**20:.2f}",
            f"{r['step_bytes'] / 2**20:.2f}",
            f"{r['atlas_bytes'] / 2**20:.2f}",
            f"{r['depth']:.2f}",
        )
        for r in cost["rows"]
    ]
    fits = [(k, "n/a" if v is None else f"{v:.2f}") for k, v in cost["fits"].items()]
    f = cost["fits"]

    def k(name):
        v = f.get(name)
        return "n/a" if v is None else f"{v:.2f}"

    text = (
        "Time and Dr.Jit memory per step of each strategy on the Sierpinski scene, the patch count set by "
        "the level (budget 4^L: one patch per triangle of the set, the room the rest), from "
        "benchmarks/bench_cost.py" + (" --quick" if not full else "") + ". "
        f"Directions: time grows with the patch count by an exponent of only {k('directions: time ~ patches^k')} "
        f"(the patch arrays' scatter), and with the line count by {k('directions: time ~ lines^k')} over the "
        "sweep"
        + (
            f" ({k('directions: time ~ lines^k (upper)')} at its top)"
            if "directions: time ~ lines^k (upper)" in f
            else ""
        )
        + ", below the lines^2 of the bundle where a fixed per-step cost still weighs; the depth (hits per "
        "line) is the same at every level, as Cauchy's "
        "formula says for a set whose total area every level keeps, so lines^2 x depth is lines^2 here. "
        f"Shooting: time grows with the patch count by {k('shooting: time ~ patches^k')} "
        f"({k('shooting: time ~ patches^k (upper)')} at the top: one shadow ray per patch) and does not use "
        "lines. Memory held grows linearly with the patches for every strategy; a directions step allocates "
        "no per-line memory (the bundle is one fused kernel)."
    )
    if cost.get("missing"):
        text += " " + cost["missing"] + "."
    cost_section = Section(
        "How the cost of a step grows (patches 10^3.., lines 64..)",
        text,
        [
            Figure(
                cost_png,
                "Time per step against patches (left), memory held against patches "
                "(middle), time per step against lines (right), log-log.",
            )
        ],
        [
            Table("Fitted log-log slopes k ((upper): the top three points)", ("fit", "k"), fits),
            Table(
                "Per configuration",
                (
                    "sweep",
                    "level",
                    "patches",
                    "strategy",
                    "lines",
                    "ms/step",
                    "held MiB",
                    "step MiB",
                    "atlas MiB",
                    "hits/line",
                ),
                table,
            ),
        ],
    )
    fig6.findings = findings(err)
    return [fig6, cost_section]


def findings(err: dict) -> list[Finding]:
    """Fig. 6's claim from the final image errors ``err[generator]``."""
    ratio = err["rand"] / err["pcg32"]
    return [
        Finding(
            "Fig. 6: on the Sierpinski scene rand's 15-bit LCG shows no bias (its error is a good generator's)",
            f"image error vs path: rand {err['rand']:.2%}, pcg32 {err['pcg32']:.2%} (ratio {ratio:.2f})",
            "confirmed" if abs(ratio - 1) < 0.2 else "not confirmed",
        )
    ]
