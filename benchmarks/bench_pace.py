"""The solver's pace: per-patch error at equal wall time over a
grid of bundle resolutions ``lines`` and ``directions`` per step, on a few
scenes, and the pick of the pace rule (``si_mitsuba.transport.operators.directions.pace``).

Every cell of a scene casts about the same lines per step (``directions =
round(budget / lines^2)``), so a cell's steps cost about the same; what
differs is how the lines are spent. For each scene the direct patch solve
(``si_mitsuba.study.patch_solve.converged_patch_solution``, cached under
``--out``) is the reference, except for the closed furnace, whose answer
``Le / (1 - rho)`` is exact. Each cell is an integrator with the defaults
but ``lines`` and ``directions`` (the transport sampler ``pcg32``, its seed
the run's); the rule's own pick runs as one more cell with neither set.
The cells of one scene and seed run INTERLEAVED in slices of wall time
(``--slice`` seconds), so load on the shared machine hits them alike; each
step is timed between ``dr.sync_thread()`` calls and only the steps count
(preparing, JIT warm-up and error evaluation do not). The error is the
area-weighted relative L1 (``si_mitsuba.study.metrics.patch_relative_l1``)
over the patches that do not emit, read when a cell's step time first
passes each checkpoint.

    .venv/bin/python benchmarks/bench_pace.py --seconds 4 --out out/bench_pace
    .venv/bin/python benchmarks/bench_pace.py --scenes cornell --lines 32 64 128 --seconds 12 --seeds 1 2 3
    .venv/bin/python benchmarks/bench_pace.py --tiny   # the furnace, two cells, 0.2 s: a check that it runs
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

import si_mitsuba  # noqa: E402,F401
from si_mitsuba.study.equal_time import run_interleaved, warm_integrator  # noqa: E402
from si_mitsuba.study.metrics import patch_relative_l1  # noqa: E402
from si_mitsuba.study.output import write_json  # noqa: E402
from si_mitsuba.study.patch_solve import converged_patch_solution, non_emitting  # noqa: E402
from si_mitsuba.study.scaffold import integrator_dict  # noqa: E402
from si_mitsuba.study.timing import timed  # noqa: E402
from si_mitsuba.transport.operators.directions import (  # noqa: E402
    DEFAULT_LINE_BUDGET,
    RandomDirections,
    clamp_unit,
    typical_patch_edge,
)

SCENES = ROOT / "scenes"

# name: (scene file, load parameters, patch budget, exact uniform answer or None, reference rays or None)
SCENE_TABLE = {
    "cornell": ("cornell_box.xml", {}, 4608, None, None),
    "sierpinski": ("sierpinski.xml", {"transport": "pcg32"}, 4096, None, None),
    "closed_room": ("closed_room.xml", {}, 4096, None, None),
    "furnace99": ("furnace_cube.xml", {"rho": "0.99"}, 1536, 100.0, None),
    "cornell16k": ("cornell_box.xml", {}, 16384, None, 4096),
}
LINES = (32, 48, 64, 96, 128, 256)
CHECKPOINTS = (0.25, 0.5, 1.0)  # fractions of --seconds
TINY = {"scenes": ["furnace99"], "lines": [8, 16], "budget": 512, "seconds": 0.2, "slice": 0.05, "seeds": [1]}


def load(name: str):
    file, params, budget, exact, _ = SCENE_TABLE[name]
    return SCENES / file, params, mi.load_file(str(SCENES / file), **params), budget, exact


def reference(name, scene, integ, out: Path | None, rays: int):
    """The per-patch reference of ``name`` and the patches it counts (those
    that do not emit)."""
    file, params, _, exact, own_rays = SCENE_TABLE[name]
    rays = own_rays or rays
    atlas = integ.atlas
    keep = non_emitting(atlas)
    if exact is not None:
        return np.full((atlas.count, 3), exact), np.ones(atlas.count, bool), {"exact": exact}
    (L, info), seconds = timed(
        lambda: converged_patch_solution(
            scene, atlas, rays_per_patch=rays, cache_dir=out, scene_file=SCENES / file, params=params
        )
    )
    return (
        L,
        keep,
        {
            "relative_error_estimate": info.get("relative_error_estimate_non_emitting"),
            "seconds": seconds,
            "cached": info.get("cached"),
        },
    )


class IndependentDirections(RandomDirections):
    """The rule's operator with ``D`` INDEPENDENT uniform directions a step
    instead of the rotated well-spread set (part 2's comparison; benchmark
    only): the step's three rotation values seed a PCG32 of ``D`` lanes."""

    def draw(self, sampler):
        u = mi.Point2f(sampler.next_2d())
        u3 = mi.Float(sampler.next_1d())
        jitter = mi.Point2f(sampler.next_2d()) if self.offset == "jitter" else mi.Point2f(0.5, 0.5)
        sampler.schedule_state()
        dr.make_opaque(u, u3, jitter)
        seed = mi.UInt64(mi.UInt32(u.x * 2.0**32)) << 32 | mi.UInt64(mi.UInt32(u3 * 2.0**32))
        rng = mi.PCG32(self.directions, seed + mi.UInt64(mi.UInt32(u.y * 2.0**32)))
        dirs = mi.warp.square_to_uniform_sphere(mi.Point2f(rng.next_float32(), rng.next_float32()))
        dirs, jitter = mi.Vector3f(dirs), clamp_unit(jitter)
        dr.eval(dirs, jitter)
        return dirs, jitter


def make(scene, budget, lines, directions, seed, variant="rule", **settings):
    """A warm integrator of the defaults but ``lines``, ``directions`` (None:
    the rule's), ``settings`` and the variant: ``independent`` directions, or
    the ``halton`` transport sampler instead of ``pcg32``."""
    transport = {"type": "halton" if variant == "halton" else "pcg32", "seed": seed}
    props = integrator_dict(patches=budget, lines=lines, directions=directions, sampler=transport, **settings)

    def swap(integ):
        if variant == "independent":
            op = integ.operator.bundles
            integ._operator = IndependentDirections(scene, integ.atlas, op.lines, op.directions, op.offset)

    return warm_integrator(props, scene, swap)


def bench_scene(name, lines_set, seeds, seconds, slice_s, budget_lines, out, rays, log, variants=(), budgets=()):
    file, params, scene, budget, _ = load(name)
    rule = make(scene, budget, None, None, seeds[0])
    ref, keep, ref_info = reference(name, scene, rule, out, rays)
    A = rule.patch_areas()
    op = rule.operator.bundles  # (the lines' operator, inside a control or the first shot)
    h, d = typical_patch_edge(rule.atlas.area64), 2 * op.radius
    log(
        f"[scene] {name}: {rule.atlas.count} patches, edge h {h:.4f}, diameter d {d:.3f} (d/h {d / h:.1f}); "
        f"rule: lines {op.lines} x directions {op.directions}; reference {ref_info}"
    )

    def error(integ):
        return patch_relative_l1(integ.patch_radiance()[keep], ref[keep], A[keep])

    configs = [(n, max(1, round(budget_lines / n**2))) for n in lines_set]
    configs += [(op.lines, max(1, round(b / op.lines**2))) for b in budgets]
    rows = []
    for seed in seeds:
        cells = [
            {"lines": n, "directions": D, "rule": False, "integ": make(scene, budget, n, D, seed)} for n, D in configs
        ]
        cells.append(
            {
                "lines": op.lines,
                "directions": op.directions,
                "rule": True,
                "integ": make(scene, budget, None, None, seed),
            }
        )
        for v in variants:
            cells.append(
                {
                    "lines": op.lines,
                    "directions": op.directions,
                    "rule": v,
                    "integ": make(scene, budget, None, None, seed, v),
                }
            )
        marks = [f * seconds for f in CHECKPOINTS]
        runs = run_interleaved(scene, [c["integ"] for c in cells], seconds, marks, error, slice_s)
        for c, r in zip(cells, runs):
            rows.append(
                {
                    "scene": name,
                    "seed": seed,
                    "lines": c["lines"],
                    "directions": c["directions"],
                    "rule": c["rule"],
                    "k": c["lines"] * h / d,
                    "seconds": marks,
                    "errors": r["values"],
                    "steps": r["at_steps"],
                    "ms_per_step": 1e3 * r["seconds"] / r["steps"],
                }
            )
            del c["integ"]
    table(name, rows, marks, log)
    return {
        "scene": name,
        "patches": int(rule.atlas.count),
        "edge": h,
        "diameter": d,
        "rule": [op.lines, op.directions],
        "reference": ref_info,
        "rows": rows,
    }


def table(name, rows, marks, log):
    """Per cell the median error over seeds at each checkpoint; the best
    grid cell at the last checkpoint, and the rule's ratio to it."""
    keys = sorted({(r["lines"], r["directions"], r["rule"]) for r in rows}, key=str)
    med = {}
    for k in keys:
        rs = [r for r in rows if (r["lines"], r["directions"], r["rule"]) == k]
        med[k] = np.median(np.array([r["errors"] for r in rs]), axis=0)
        ms = np.median([r["ms_per_step"] for r in rs])
        errs = " ".join(f"{100 * e:6.2f}%" for e in med[k])
        tag = {False: "", True: " (rule)"}.get(k[2], f" ({k[2]})")
        log(
            f"[grid] {name:11s} lines {k[0]:4d} x D {k[1]:4d}{tag:14s} "
            f"k {rs[0]['k']:.2f}  {ms:7.2f} ms/step  error at {', '.join(f'{m:.1f}' for m in marks)} s: {errs}"
        )
    grid = [k for k in keys if not k[2]]
    best = min(grid, key=lambda k: med[k][-1])
    rule = [k for k in keys if k[2] is True][0]
    for v in [k for k in keys if isinstance(k[2], str)]:
        log(f"[variant] {name}: {v[2]} / rule at {marks[-1]:.1f} s: x{med[v][-1] / med[rule][-1]:.2f}")
    log(
        f"[best] {name}: grid best lines {best[0]} x D {best[1]} at {100 * med[best][-1]:.2f}%; rule "
        f"{rule[0]} x {rule[1]} at {100 * med[rule][-1]:.2f}% = x{med[rule][-1] / med[best][-1]:.2f} of the best "
        f"(aim <= 1.15)"
    )


# The peer: RenderPark's non-hierarchical stochastic Jacobi radiosity at its best setting (bidirectional
# lines), one core, user CPU time, on the same pre-meshed Cornell box, against its own converged solution:
# per-patch error after each time (issue 25); and our aims on this machine's 2 cores, 6 s and 15 s being
# the peer's 12 s and 31 s per core-second.
PEER = ((3.5, 0.034), (12.0, 0.0138), (31.0, 0.0084))
AIMS = ((3.4, 0.03), (6.0, 0.014), (12.0, 0.01), (15.0, 0.0085))


# The defaults the peer comparison runs side by side: today's, and the previous round's (no first shot of area
# lights: the lines alone, the control variate's auto).
PEER_DEFAULTS = {"defaults": {}, "old defaults (emitter_shot false)": {"emitter_shot": False}}


def _peer_at(t: float) -> tuple:
    """The peer's measurement (one core) nearest to ``t`` seconds on this
    machine's cores, per core-second: ``(seconds, error)``."""
    return min(PEER, key=lambda p: abs(p[0] - t * (os.cpu_count() or 1)))


def bench_peer(seeds, out, rays, log, seconds=15.0):
    """The defaults (and the previous defaults, :data:`PEER_DEFAULTS`) on
    the Cornell box at the peer's patch count: every seed's integrators
    interleaved, the error at the aims' times."""
    file, params, scene, budget, _ = load("cornell")
    labels = list(PEER_DEFAULTS)
    integs = [make(scene, budget, None, None, seed, **PEER_DEFAULTS[k]) for k in labels for seed in seeds]
    ref, keep, ref_info = reference("cornell", scene, integs[0], out, rays)
    A = integs[0].patch_areas()
    marks = [t for t, _ in AIMS if t <= seconds]
    runs = run_interleaved(
        scene, integs, seconds, marks, lambda i: patch_relative_l1(i.patch_radiance()[keep], ref[keep], A[keep])
    )
    errors = np.array([r["values"] for r in runs]).reshape(len(labels), len(seeds), len(marks))
    log(
        f"[peer] Cornell box, {integs[0].atlas.count} patches, defaults ({integs[0].pace}), seeds {list(seeds)}, "
        f"interleaved; the reference's own error estimate {100 * (ref_info.get('relative_error_estimate') or 0):.2f} % "
        f"(measured against it, an error is about the root of the sum of the squares of its own and this)"
    )
    for li, label in enumerate(labels):
        for j, (t, aim) in enumerate(AIMS[: len(marks)]):
            med = float(np.median(errors[li, :, j]))
            peer = _peer_at(t)
            per_seed = ", ".join(f"{100 * e:.2f}" for e in errors[li, :, j])
            steps = np.median([r["at_steps"][j] for r in runs[li * len(seeds) : (li + 1) * len(seeds)]])
            log(
                f"[peer] {label}: after {t:5.1f} s: median {100 * med:.2f} % (seeds {per_seed}; {steps:.0f} "
                f"steps); aim <= {100 * aim:.2f} %: {'MET' if med <= aim else 'NOT met'}; peer {100 * peer[1]:.2f} % "
                f"after {peer[0]:g} s of one core"
            )
    return {
        "seeds": list(seeds),
        "labels": labels,
        "seconds": marks,
        "errors": errors.tolist(),
        "aims": AIMS,
        "peer": PEER,
        "pace": integs[0].pace,
        "reference": ref_info,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", default=list(SCENE_TABLE)[:4], choices=list(SCENE_TABLE))
    ap.add_argument("--lines", nargs="*", type=int, default=list(LINES), help="the grid's bundle resolutions")
    ap.add_argument("--budget", type=int, default=DEFAULT_LINE_BUDGET, help="lines per step of the grid cells")
    ap.add_argument(
        "--budgets",
        nargs="*",
        type=int,
        default=[],
        help="more cells: the rule's lines with directions filling each of these budgets",
    )
    ap.add_argument("--seconds", type=float, default=4.0, help="step time per cell (default 4)")
    ap.add_argument("--slice", type=float, default=0.25, help="interleaving slice in seconds (default 0.25)")
    ap.add_argument("--seeds", nargs="*", type=int, default=[1, 2])
    ap.add_argument("--rays", type=int, default=256, help="rays per patch of the reference's form factors")
    ap.add_argument("--out", type=Path, help="the references' and the table's folder (default out/bench_pace)")
    ap.add_argument(
        "--peer",
        action="store_true",
        help="only the defaults on the Cornell box against the peer's times (15 s per seed)",
    )
    ap.add_argument(
        "--variants",
        nargs="*",
        default=[],
        choices=["independent", "halton"],
        help="the rule's cell also with independent directions / the halton transport sampler",
    )
    ap.add_argument("--tiny", action="store_true", help="the furnace, two cells, 0.2 s (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)
    with tempfile.TemporaryDirectory() as tmp:
        args.out = args.out or (Path(tmp) if args.tiny else ROOT / "out" / "bench_pace")
        return run(args)


def run(args) -> int:
    """The benchmark of the parsed ``args``."""
    args.out.mkdir(parents=True, exist_ok=True)
    load_avg = os.getloadavg()

    def log(msg):
        print(msg, flush=True)

    log(
        f"variant {mi.variant()}, mitsuba {mi.__version__}, drjit {dr.__version__}, {os.cpu_count()} cores, "
        f"load {load_avg[0]:.2f} {load_avg[1]:.2f} {load_avg[2]:.2f}; {args.seconds} s per cell, seeds {args.seeds}"
    )
    results = []
    if args.peer:
        write_json(args.out / "bench_peer.json", bench_peer(args.seeds, args.out, args.rays, log))
        return 0
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*more triangles than the budget")
        for name in args.scenes:
            results.append(
                bench_scene(
                    name,
                    args.lines,
                    args.seeds,
                    args.seconds,
                    args.slice,
                    args.budget,
                    args.out,
                    args.rays,
                    log,
                    args.variants,
                    args.budgets,
                )
            )
            write_json(
                args.out / "bench_pace.json",
                {
                    "results": results,
                    "args": vars(args) | {"out": str(args.out)},
                    "load": load_avg,
                    "machine": platform.node(),
                },
            )
    log(f"load at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
