"""The cost of stochastic iteration in a medium (issue 6, item 5), on the
cloud (scenes/cloud.xml): time and memory per step against the number of
volume elements (8^3 .. 32^3 voxels, resampled from the cloud's grid) and
against ``media_directions`` (16 .. 128), and the error at equal time
against Mitsuba's ``volpath``; everything measured in one run and read as
ratios (the machine is shared: absolute times are noise).

  time     seconds per step: median over ``--rounds`` interleaved rounds of
           the mean of ``--reps`` steps, after two warm-up steps (the JIT
           compilation); synchronised
  memory   Dr.Jit's allocation watermark (:func:`bench_cost.held_bytes`):
           ``held`` the arrays a configuration keeps between steps
           (operator, voxels, iterate and its float64 sum), ``step`` the
           peak extra memory a step allocates (the line bundles)
  lines    lines per step, ``2 D N^2`` (``N`` so that the spacing is at most
           a voxel): the cost is the lines times their voxel steps, so time
           grows like ``voxels^(2/3 + 1/3) = voxels`` at fixed ``D``, and
           like ``D`` at fixed voxels
  equal    the cloud study's settings (32^3 voxels, ``--directions``): the
  time     error of the displayed mean (pcg32) against a volpath reference
           at each checkpoint's wall time (steps after the first plus one
           display), and volpath's error at that same time (its median over
           seeds, interpolated log-log): ``volpath / SI`` > 1 means
           stochastic iteration is ahead

    .venv/bin/python benchmarks/bench_media.py --out out/bench_media.json
    .venv/bin/python benchmarks/bench_media.py --quick
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import si_mitsuba  # noqa: E402,F401
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.bench_cost import slope, time_steps  # noqa: E402
from experiments import cloud  # noqa: E402
from si_mitsuba.study.output import write_json  # noqa: E402
from si_mitsuba.study.references import load_scene  # noqa: E402
from si_mitsuba.study.runner import error_at_time  # noqa: E402
from si_mitsuba.transport.atlas import build_atlas  # noqa: E402
from si_mitsuba.transport.iteration import StochasticIteration  # noqa: E402
from si_mitsuba.transport.media import MediaTransport, VolumeElements  # noqa: E402

QUICK = {"voxel_sweep": (8, 16, 32), "voxel_directions": 16, "direction_sweep": (16, 32, 64, 128),
         "direction_resolution": 16, "equal": dict(resolution=32, directions=16, steps=200, width=32, patches=64,
                                                   ref_spp=16384, volpath_spps=[2 ** k for k in range(13)],
                                                   volpath_seeds=2)}
FULL = {"voxel_sweep": (8, 16, 32), "voxel_directions": 128, "direction_sweep": (16, 32, 64, 128),
        "direction_resolution": 32, "equal": dict(resolution=32, directions=128, steps=500, width=64, patches=64,
                                                  ref_spp=65536, volpath_spps=[2 ** k for k in range(15)],
                                                  volpath_seeds=4)}


def measure(configs, reps: int, rounds: int) -> list[dict]:
    """Time and memory of each ``(resolution, directions)``; the
    configurations are built first and stepped in interleaved rounds."""
    scene = load_scene(cloud.SCENE, {"width": 16})
    atlas = build_atlas(scene, patches=64)

    def builder(res, D):
        def build():
            op = MediaTransport(scene, atlas, VolumeElements(scene, resolution=res), directions=D)
            return op, StochasticIteration(op.emission()), cloud.make_sampler("pcg32")
        return build

    timed = time_steps([builder(*c) for c in configs], reps, rounds)
    rows = []
    for (res, D), t in zip(configs, timed):
        op = t.pop("op")
        t.pop("it")
        rows.append({"resolution": res, "voxels": op.volume.count, "directions": D,
                     "lines_per_step": op.lines_per_step, **t})
    return rows


def equal_time(sc: dict, folder: Path) -> dict:
    """SI (pcg32) and volpath at equal wall time on the cloud study's scene."""
    reference, ref_seconds = cloud.volpath_reference(sc, folder)
    vcurve = cloud.volpath_curve(sc, reference, folder)
    rec = cloud.run_piece(sc, "pcg32", reference, folder)("bench", None)
    wall = cloud._wall(rec)
    rows = []
    for m, t, e in zip(rec["at"], wall, rec["error"]):
        vp = error_at_time(float(t), vcurve["median_seconds"], vcurve["median_error"])
        rows.append({"steps": m, "seconds": float(t), "si_error": float(e), "volpath_error": vp,
                     "volpath_over_si": vp / e if e > 0 and np.isfinite(vp) else None})
    return {"settings": sc, "reference_seconds": ref_seconds, "rows": rows,
            "volpath": {k: vcurve[k] for k in ("median_seconds", "median_error")}}


def run(quick: bool, out: Path | None, reps: int, rounds: int, log=print) -> dict:
    cfg = QUICK if quick else FULL
    vox = [(r, cfg["voxel_directions"]) for r in cfg["voxel_sweep"]]
    dirs = [(cfg["direction_resolution"], D) for D in cfg["direction_sweep"]]
    configs = vox + [c for c in dirs if c not in vox]
    rows = measure(configs, reps, rounds)
    by = {(r["resolution"], r["directions"]): r for r in rows}
    log(f"time and memory per step ({'quick' if quick else 'full'}; {reps} steps x {rounds} rounds, median)")
    log(f"{'voxels':>8} {'D':>4} {'lines':>9} {'s/step':>8} {'ratio':>6} {'held MiB':>9} {'step MiB':>9}")
    for sweep in (vox, dirs):
        base = by[sweep[0]]["seconds_per_step"]
        for c in sweep:
            r = by[c]
            r.setdefault("time_ratio", {})[f"{sweep[0]}"] = r["seconds_per_step"] / base
            log(f"{r['voxels']:>8} {r['directions']:>4} {r['lines_per_step']:>9} {r['seconds_per_step']:8.4f} "
                f"{r['seconds_per_step'] / base:6.2f} {r['held_bytes'] / 2**20:9.2f} {r['step_bytes'] / 2**20:9.2f}")
        log("")
    fits = {"time ~ voxels^k (fixed D)": slope([by[c]["voxels"] for c in vox], [by[c]["seconds_per_step"] for c in vox]),
            "step memory ~ voxels^k (fixed D)": slope([by[c]["voxels"] for c in vox], [by[c]["step_bytes"] for c in vox]),
            "time ~ D^k (fixed voxels)": slope([c[1] for c in dirs], [by[c]["seconds_per_step"] for c in dirs]),
            "step memory ~ D^k (fixed voxels)": slope([c[1] for c in dirs], [by[c]["step_bytes"] for c in dirs])}
    for k, v in fits.items():
        log(f"  {k}: k = {v:.2f}" if v is not None else f"  {k}: no fit")

    with tempfile.TemporaryDirectory() as tmp:
        eq = equal_time(dict(cfg["equal"]), Path(tmp))
    log(f"\nequal time, cloud ({eq['settings']['resolution']}^3 voxels, D = {eq['settings']['directions']}, "
        f"pcg32) against volpath {eq['settings']['ref_spp']} spp:")
    log(f"{'steps':>6} {'wall s':>8} {'SI err':>8} {'volpath err':>12} {'volpath/SI':>11}")
    for r in eq["rows"]:
        ratio = "-" if r["volpath_over_si"] is None else f"{r['volpath_over_si']:.2f}"
        vp = "-" if not np.isfinite(r["volpath_error"]) else f"{r['volpath_error']:.4f}"
        log(f"{r['steps']:>6} {r['seconds']:8.3f} {r['si_error']:8.4f} {vp:>12} {ratio:>11}")
    result = {"scale": "quick" if quick else "full", "reps": reps, "rounds": rounds, "rows": rows, "fits": fits,
              "equal_time": eq, "variant": mi.variant(), "mitsuba": mi.__version__, "drjit": dr.__version__,
              "machine": platform.node()}
    if out is not None:
        write_json(out, result)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="D = 16 in the voxel sweep and the equal-time run")
    ap.add_argument("--out", type=Path, help="JSON file for the tables and the fits")
    ap.add_argument("--reps", type=int, default=3, help="timed steps per configuration and round (default 3)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds, median taken (default 3)")
    args = ap.parse_args(argv)
    if args.reps < 1 or args.rounds < 1:
        ap.error(f"--reps and --rounds must be >= 1, got {args.reps} and {args.rounds}")
    run(args.quick, args.out, args.reps, args.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
