"""How the cost of a step grows: time and memory per step
of each transport strategy on the Sierpinski scene (scenes/sierpinski.xml)
as the patch count goes 10^3 .. 10^6 (Sierpinski levels 4 .. 9, patch
budget 4^L, so the mesh's 4^(L+1) triangles get one patch each and the room
the rest) and as the line count goes 64 .. 1024 (at one level), with the
growth exponents fitted as log-log slopes.

  time        seconds per step: the median over ``--rounds`` interleaved
              rounds of the mean of ``--reps`` steps, after two warm-up
              steps (which take the JIT compilation); synchronised. Rows of
              one level are interleaved; levels run one after another
  memory      Dr.Jit's allocation watermark: ``held`` the arrays alive
              between steps that the strategy adds (operator and iterate,
              the atlas and scene excluded: ``atlas`` is given apart),
              ``step`` the peak extra memory a step allocates
  depth       hits per line of the directions bundle (its mean over one
              bundle of the active lines): a line's walk costs its depth

Strategies: ``directions`` always; ``shooting`` and ``combined`` through
``si_mitsuba.transport.operators.build.make_operator`` where that module is there
(the output says when it is not). Shooting does not use lines, so the line
sweep runs directions and combined only. Times are noisy on a shared
machine: the slopes are what to read, not the absolute times.

    .venv/bin/python benchmarks/bench_cost.py --out out/bench_cost.json           # 10^3..10^6, 64..1024
    .venv/bin/python benchmarks/bench_cost.py --quick --out out/bench_cost.json   # 10^3..10^5, 64..256
    .venv/bin/python benchmarks/bench_cost.py --tiny    # levels 2, 3, lines 16, 32: a check that it runs
"""

from __future__ import annotations

import argparse
import gc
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
from scenes.sierpinski import ensure_ply  # noqa: E402
from si_mitsuba.study.output import write_json  # noqa: E402
from si_mitsuba.study.timing import timed  # noqa: E402
from si_mitsuba.transport.atlas.build import build_atlas  # noqa: E402
from si_mitsuba.transport.iteration.stochastic import StochasticIteration  # noqa: E402
from si_mitsuba.transport.operators.directions import RandomDirections  # noqa: E402

try:
    from si_mitsuba.transport.operators.build import make_operator

    MISSING = None
except ImportError as e:  # the shooting/combined operators are not in this checkout
    make_operator = None
    MISSING = f"si_mitsuba.transport.operators.build not importable ({e}): shooting and combined left out"

SCENE = ROOT / "scenes" / "sierpinski.xml"
SCALES = {
    "tiny": {"levels": (2, 3), "lines": (16, 32), "line_level": 2},
    "quick": {"levels": (4, 5, 6, 7), "lines": (64, 128, 256), "line_level": 5},
    "full": {"levels": (4, 5, 6, 7, 8, 9), "lines": (64, 128, 256, 512, 1024), "line_level": 6},
}
PATCH_SWEEP_LINES = 256


def strategies() -> tuple[str, ...]:
    return ("directions",) if make_operator is None else ("directions", "shooting", "combined")


def operator(strategy, scene, atlas, lines):
    if make_operator is None:
        return RandomDirections(scene, atlas, lines)
    return make_operator(strategy, scene, atlas, lines=lines)


def transport_sampler(seed=0):
    s = mi.load_dict({"type": "independent", "seed": seed})
    s.seed(0, 1)
    return s


def held_bytes() -> int:
    """Dr.Jit memory in use now (the watermark right after clearing it)."""
    gc.collect()
    dr.sync_thread()
    dr.flush_malloc_cache()
    dr.detail.malloc_clear_statistics()
    return int(dr.detail.malloc_watermark(dr.backend_v(mi.Float)))


def bundle_depth(scene, atlas, lines) -> float:
    """Mean hits per active line of one directions bundle."""
    op = RandomDirections(scene, atlas, lines)
    o, w, active = op.bundle(*op.draw(transport_sampler(1)))
    hits = np.asarray(op.hit_counts(o, w, active), dtype=np.int64)
    return float(hits.sum()) / max(int(np.asarray(active).sum()), 1)


def time_steps(builders, reps: int, rounds: int) -> list[dict]:
    """Time and memory of the configurations that ``builders`` make, each a
    function returning ``(operator, iteration, sampler)``. All are built
    (and stepped twice: the JIT compilation, and energy for shooting) first;
    then ``rounds`` rounds step each of them ``reps`` times in turn, so that
    load on the shared machine hits them alike. A configuration's time is
    the median over rounds of its mean step time (the mean: a combined step
    is one operator or the other). One entry per builder: ``op``, ``it``,
    ``seconds_per_step``, ``seconds_rounds``, ``seconds_first_two``,
    ``held_bytes`` (kept by the configuration), ``step_bytes`` (the peak a
    step adds), ``finite``."""
    entries = []
    for build in builders:
        before = held_bytes()
        op, it, s = build()
        _, warm = timed(lambda: it.step(op, s, 2))
        entries.append(
            {
                "op": op,
                "it": it,
                "sampler": s,
                "warm": warm,
                "held": held_bytes() - before,
                "step": 0,
                "means": [],
            }
        )
    for _ in range(rounds):
        for e in entries:
            base = held_bytes()
            times = [timed(lambda e=e: e["it"].step(e["op"], e["sampler"], 1))[1] for _ in range(reps)]
            e["step"] = max(e["step"], int(dr.detail.malloc_watermark(dr.backend_v(mi.Float))) - base)
            e["means"].append(float(np.mean(times)))
    return [
        {
            "op": e["op"],
            "it": e["it"],
            "seconds_per_step": float(np.median(e["means"])),
            "seconds_rounds": e["means"],
            "seconds_first_two": e["warm"],
            "held_bytes": e["held"],
            "step_bytes": e["step"],
            "finite": bool(np.isfinite(e["it"].mean_numpy()).all()),
        }
        for e in entries
    ]


def measure(scene, atlas, configs, reps, rounds) -> list[dict]:
    """Time and memory of each ``(strategy, lines)`` of ``configs`` on one
    scene (:func:`time_steps`)."""

    def builder(strategy, lines):
        return lambda: (
            operator(strategy, scene, atlas, lines),
            StochasticIteration(atlas.emission),
            transport_sampler(),
        )

    timed = time_steps([builder(*c) for c in configs], reps, rounds)
    rows = []
    for (strategy, lines), t in zip(configs, timed):
        t.pop("op"), t.pop("it")
        rows.append({"strategy": strategy, "lines": lines, **t})
    return rows


def load(level, mesh_dir, budget):
    mesh = ensure_ply(level, mesh_dir)
    scene = mi.load_file(str(SCENE), mesh=str(mesh.resolve()), transport="independent")
    before = held_bytes()
    with warnings.catch_warnings():
        # The budget is below the triangle count on purpose: one patch each.
        warnings.filterwarnings("ignore", message=".*more triangles than the budget")
        atlas = build_atlas(scene, patches=budget, first_shot=True)
    return scene, atlas, held_bytes() - before


def slope(x, y) -> float | None:
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def fits(rows) -> dict:
    """Log-log slopes over the whole sweep, and over its top three points
    (``upper``: where fixed per-step overheads matter least)."""
    out = {}

    def fit(name, x, y):
        out[name] = slope(x, y)
        if len(x) > 3:
            out[name + " (upper)"] = slope(x[-3:], y[-3:])

    for s in strategies():
        p = [r for r in rows if r["sweep"] == "patches" and r["strategy"] == s]
        if p:
            fit(f"{s}: time ~ patches^k", [r["patches"] for r in p], [r["seconds_per_step"] for r in p])
            fit(f"{s}: held memory ~ patches^k", [r["patches"] for r in p], [r["held_bytes"] for r in p])
        ln = [r for r in rows if r["sweep"] == "lines" and r["strategy"] == s]
        if ln:
            fit(f"{s}: time ~ lines^k", [r["lines"] for r in ln], [r["seconds_per_step"] for r in ln])
            fit(f"{s}: step memory ~ lines^k", [r["lines"] for r in ln], [r["step_bytes"] for r in ln])
    # Over the line sweep (one level): the bundle's work, lines^2 walks of
    # ``depth`` hits each. The depth itself does not change with the level:
    # by Cauchy's formula the mean hits per line is proportional to the
    # total surface area, which every level keeps.
    d = [r for r in rows if r["strategy"] == "directions" and r["sweep"] == "lines"]
    if d:
        fit(
            "directions: time ~ (lines^2 x depth)^k",
            [r["lines"] ** 2 * r["depth"] for r in d],
            [r["seconds_per_step"] for r in d],
        )
    return out


def run(scale: str, out: Path | None, mesh_dir: Path, reps: int, rounds: int = 3, log=print) -> dict:
    cfg = SCALES[scale]
    rows = []
    levels = sorted(set(cfg["levels"]) | {cfg["line_level"]})
    for level in levels:
        budget = 4**level
        scene, atlas, atlas_bytes = load(level, mesh_dir, budget)
        depth = bundle_depth(scene, atlas, PATCH_SWEEP_LINES)
        sweeps = []
        if level in cfg["levels"]:
            sweeps += [("patches", s, PATCH_SWEEP_LINES) for s in strategies()]
        if level == cfg["line_level"]:
            sweeps += [("lines", s, n) for s in strategies() if s != "shooting" for n in cfg["lines"]]
        measured = measure(scene, atlas, [(s, n) for _, s, n in sweeps], reps, rounds)
        for (sweep, s, n), r in zip(sweeps, measured):
            r.update(
                sweep=sweep,
                level=level,
                triangles=4 ** (level + 1),
                budget=budget,
                patches=atlas.count,
                atlas_bytes=atlas_bytes,
                depth=depth,
            )
            rows.append(r)
            log(
                f"[{sweep:7s}] level {level} {atlas.count:>9,} patches  {s:10s} lines {n:>5}  "
                f"step {r['seconds_per_step'] * 1e3:9.2f} ms  held {r['held_bytes'] / 2**20:8.2f} MiB  "
                f"step peak +{r['step_bytes'] / 2**20:8.2f} MiB  atlas {atlas_bytes / 2**20:7.2f} MiB  "
                f"depth {depth:5.2f}{'' if r['finite'] else '  NON-FINITE MEAN'}"
            )
        if out is not None:
            write_json(out, result(rows, scale, reps, rounds))
        del scene, atlas
    res = result(rows, scale, reps, rounds)
    for k, v in res["fits"].items():
        log(f"[fit] {k:50s} k = {'n/a' if v is None else f'{v:.2f}'}")
    if MISSING:
        log(f"[note] {MISSING}")
    if out is not None:
        write_json(out, res)
    return res


def result(rows, scale, reps, rounds) -> dict:
    return {
        "scale": scale,
        "reps": reps,
        "rounds": rounds,
        "strategies": list(strategies()),
        "missing": MISSING,
        "patch_sweep_lines": PATCH_SWEEP_LINES,
        "rows": rows,
        "fits": fits(rows),
        "variant": mi.variant(),
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "machine": platform.node(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10^3..10^5 patches, 64..256 lines")
    ap.add_argument("--tiny", action="store_true", help="levels 2, 3, lines 16, 32, one rep (a check that it runs)")
    ap.add_argument("--out", type=Path, help="JSON file for the table and the fits")
    ap.add_argument(
        "--mesh-dir",
        type=Path,
        help="where the Sierpinski PLY files are generated (default out/sierpinski_meshes; --tiny: a temporary one)",
    )
    ap.add_argument("--reps", type=int, default=3, help="timed steps per configuration and round (default 3)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds, median taken (default 3)")
    args = ap.parse_args(argv)
    if args.reps < 1 or args.rounds < 1:
        ap.error(f"--reps and --rounds must be >= 1, got {args.reps} and {args.rounds}")
    scale = "tiny" if args.tiny else "quick" if args.quick else "full"
    if args.tiny:
        args.reps = args.rounds = 1
    with tempfile.TemporaryDirectory() as tmp:
        mesh_dir = args.mesh_dir or (Path(tmp) if args.tiny else ROOT / "out" / "sierpinski_meshes")
        run(scale, args.out, mesh_dir, args.reps, args.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
