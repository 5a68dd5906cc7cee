"""The cost of stochastic iteration in a medium, on the
cloud (scenes/cloud.xml): time and memory per step against the number of
volume elements (8^3 .. 32^3 voxels, resampled from the cloud's grid) and
against ``media_directions`` (16 .. 128), against the phase function's
direction bins per voxel (isotropic, then Henyey-Greenstein), and the error
at equal time against Mitsuba's ``volpath``; everything measured in one run
and read as ratios (the machine is shared: absolute times are noise).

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
  phase    the phase sweep: the cloud in the sun (scenes/cloud_sun.xml) with
  sweep    g = 0 (isotropic: one value per voxel), and with
           Henyey-Greenstein g = 0.6 on ``n x n`` bins per cube face
           (``phase_bins`` n = 2, 3, 4, full also 6), at one grid (16^3
           voxels quick, 32^3 full) and one ``D`` (16 quick, 128 full).
           Columns: ``K`` the direction bins per voxel (``6 n^2``, 1 when
           isotropic); ``s/step``, ``held MiB``, ``step MiB`` as above;
           ``t/iso``, ``held/iso``, ``step/iso`` the ratios to the isotropic
           row. Fits over the HG rows: time and held memory against ``K``,
           and the same of the excess over the isotropic row, which leaves
           out the line walks (they do not grow with ``K``). The contraction
           costs ``V K^2`` and the state is ``V K``, so the exponents would
           be 2 and 1 where those dominate; the time's reads lower while the
           ``V K`` work (the iterate's updates, the bins' gathers) still
           weighs. Dr.Jit rounds every allocation up to a power of two, so
           the memory moves in factors of 2: K = 24, 54, 96, 216 hold about
           1 : 2 : 4 : 8, not 1 : 2.25 : 4 : 9
  equal    the cloud study's settings (32^3 voxels, ``--directions``): the
  time     error of the displayed mean (pcg32) against a volpath reference
           at each checkpoint's wall time (steps after the first plus one
           display), and volpath's error at that same time (its median over
           seeds, interpolated log-log): ``volpath / SI`` > 1 means
           stochastic iteration is ahead

    .venv/bin/python benchmarks/bench_media.py --out out/bench_media.json
    .venv/bin/python benchmarks/bench_media.py --quick
    .venv/bin/python benchmarks/bench_media.py --quick --only phase   # just the phase sweep
    .venv/bin/python benchmarks/bench_media.py --tiny    # 4^3 and 8^3 voxels, D = 4, 8: a check that it runs
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

import si_mitsuba  # noqa: E402,F401
from benchmarks.bench_cost import slope, time_steps  # noqa: E402
from experiments import cloud  # noqa: E402
from si_mitsuba.study.output import write_json  # noqa: E402
from si_mitsuba.study.references import load_scene  # noqa: E402
from si_mitsuba.study.runner import error_at_time  # noqa: E402
from si_mitsuba.transport.atlas.build import build_atlas  # noqa: E402
from si_mitsuba.transport.iteration.stochastic import StochasticIteration  # noqa: E402
from si_mitsuba.transport.media.phase import DEFAULT_PHASE_BINS  # noqa: E402
from si_mitsuba.transport.media.volume import VolumeElements  # noqa: E402
from si_mitsuba.transport.operators.media import MediaTransport  # noqa: E402

# The phase sweep's Henyey-Greenstein asymmetry: forward scattering, as in
# clouds, with a lobe (1 - g = 0.4) wider than the bins of every n swept.
PHASE_G = 0.6
TINY = {
    "phase_bins": (2, 3),
    "phase_resolution": 4,
    "phase_directions": 4,
    "voxel_sweep": (4, 8),
    "voxel_directions": 4,
    "direction_sweep": (4, 8),
    "direction_resolution": 4,
    "equal": dict(
        resolution=4,
        directions=4,
        steps=5,
        width=8,
        patches=16,
        ref_spp=16,
        volpath_spps=[1, 2],
        volpath_seeds=2,
    ),
}
QUICK = {
    "phase_bins": (2, 3, 4),
    "phase_resolution": 16,
    "phase_directions": 16,
    "voxel_sweep": (8, 16, 32),
    "voxel_directions": 16,
    "direction_sweep": (16, 32, 64, 128),
    "direction_resolution": 16,
    "equal": dict(
        resolution=32,
        directions=16,
        steps=200,
        width=32,
        patches=64,
        ref_spp=16384,
        volpath_spps=[2**k for k in range(13)],
        volpath_seeds=2,
    ),
}
FULL = {
    "phase_bins": (2, 3, 4, 6),
    "phase_resolution": 32,
    "phase_directions": 128,
    "voxel_sweep": (8, 16, 32),
    "voxel_directions": 128,
    "direction_sweep": (16, 32, 64, 128),
    "direction_resolution": 32,
    "equal": dict(
        resolution=32,
        directions=128,
        steps=500,
        width=64,
        patches=64,
        ref_spp=65536,
        volpath_spps=[2**k for k in range(15)],
        volpath_seeds=4,
    ),
}
SCALES = {"tiny": TINY, "quick": QUICK, "full": FULL}
SECTIONS = ("cost", "phase", "equal")


def builder(scene, atlas, resolution: int, directions: int, phase_bins: int = DEFAULT_PHASE_BINS):
    """A :func:`bench_cost.time_steps` builder: one media operator, its
    iteration and the pcg32 sampler."""

    def build():
        volume = VolumeElements(scene, resolution=resolution, phase_bins=phase_bins)
        op = MediaTransport(scene, atlas, volume, directions=directions)
        return op, StochasticIteration(op.emission()), cloud.make_sampler("pcg32")

    return build


def measure(configs, reps: int, rounds: int) -> list[dict]:
    """Time and memory of each ``(resolution, directions)``; the
    configurations are built first and stepped in interleaved rounds."""
    scene = load_scene(cloud.SCENE, {"width": 16})
    atlas = build_atlas(scene, patches=64)
    timed = time_steps([builder(scene, atlas, *c) for c in configs], reps, rounds)
    rows = []
    for (res, D), t in zip(configs, timed):
        op = t.pop("op")
        t.pop("it")
        rows.append(
            {"resolution": res, "voxels": op.volume.count, "directions": D, "lines_per_step": op.lines_per_step, **t}
        )
    return rows


def measure_phase(cfg: dict, reps: int, rounds: int) -> dict:
    """The phase sweep: the isotropic cloud and the HG cloud on
    ``cfg["phase_bins"]``, all interleaved in one :func:`time_steps` (the
    isotropic row is the same scene with g = 0, so only the phase differs).
    The scene is the cloud in the sun (scenes/cloud_sun.xml), whose phase
    function is a parameter; the sun costs a first shot when an operator is
    built, not in a step."""
    res, D = cfg["phase_resolution"], cfg["phase_directions"]
    isotropic = load_scene(cloud.SUN_SCENE, {"width": 16, "g": 0.0})
    hg = load_scene(cloud.SUN_SCENE, {"width": 16, "g": PHASE_G})
    iso_atlas, hg_atlas = build_atlas(isotropic, patches=64), build_atlas(hg, patches=64)
    configs = [("isotropic", None)] + [("hg", n) for n in cfg["phase_bins"]]
    builders = [
        builder(isotropic, iso_atlas, res, D) if phase == "isotropic" else builder(hg, hg_atlas, res, D, phase_bins=n)
        for phase, n in configs
    ]
    rows = []
    for (phase, n), t in zip(configs, time_steps(builders, reps, rounds)):
        op = t.pop("op")
        t.pop("it")
        rows.append(
            {
                "phase": phase,
                "g": 0.0 if phase == "isotropic" else PHASE_G,
                "phase_bins": n,
                "bins_per_voxel": op.phase.count,
                "resolution": res,
                "voxels": op.volume.count,
                "directions": D,
                "lines_per_step": op.lines_per_step,
                **t,
            }
        )
    iso = rows[0]

    def to_isotropic(r, key):  # a watermark can read 0 bytes: no ratio then
        return r[key] / iso[key] if iso[key] > 0 else None

    for r in rows:
        r["time_ratio"] = to_isotropic(r, "seconds_per_step")
        r["held_ratio"] = to_isotropic(r, "held_bytes")
        r["step_ratio"] = to_isotropic(r, "step_bytes")
    hg_rows = rows[1:]
    K = [r["bins_per_voxel"] for r in hg_rows]

    def excess(key):  # noise can put a row at or below isotropic: slope() then drops it
        return [r[key] - iso[key] for r in hg_rows]

    fits = {
        "time ~ K^k (HG rows)": slope(K, [r["seconds_per_step"] for r in hg_rows]),
        "held memory ~ K^k (HG rows)": slope(K, [r["held_bytes"] for r in hg_rows]),
        "time above isotropic ~ K^k (HG rows)": slope(K, excess("seconds_per_step")),
        "held memory above isotropic ~ K^k (HG rows)": slope(K, excess("held_bytes")),
    }
    return {
        "settings": {"resolution": res, "directions": D, "g": PHASE_G, "phase_bins": list(cfg["phase_bins"])},
        "rows": rows,
        "fits": fits,
    }


def log_fits(fits: dict, log) -> None:
    for k, v in fits.items():
        log(f"  {k}: k = {v:.2f}" if v is not None else f"  {k}: no fit")


def equal_time(sc: dict, folder: Path) -> dict:
    """SI (pcg32) and volpath at equal wall time on the cloud study's scene
    (``sc``: the entries of its :class:`~experiments.cloud.CloudScale`)."""
    scale = cloud.CloudScale.of(sc)
    reference, ref_seconds = cloud.volpath_reference(scale, folder)
    vcurve = cloud.volpath_curve(scale, reference, folder)
    rec = cloud.run_piece(scale, "pcg32", reference, folder)("bench", None)
    wall = cloud._wall(rec)
    rows = []
    for m, t, e in zip(rec["at"], wall, rec["error"]):
        vp = error_at_time(float(t), vcurve["median_seconds"], vcurve["median_error"])
        rows.append(
            {
                "steps": m,
                "seconds": float(t),
                "si_error": float(e),
                "volpath_error": vp,
                "volpath_over_si": vp / e if e > 0 and np.isfinite(vp) else None,
            }
        )
    return {
        "settings": sc,
        "reference_seconds": ref_seconds,
        "rows": rows,
        "volpath": {k: vcurve[k] for k in ("median_seconds", "median_error")},
    }


def run(scale: str, out: Path | None, reps: int, rounds: int, log=print, sections=SECTIONS) -> dict:
    cfg = SCALES[scale]
    result = {"scale": scale, "reps": reps, "rounds": rounds, "sections": list(sections)}
    if "cost" in sections:
        result.update(cost_sweeps(cfg, scale, reps, rounds, log))
    if "phase" in sections:
        result["phase_sweep"] = phase_sweep(cfg, scale, reps, rounds, log)
    if "equal" in sections:
        result["equal_time"] = equal_time_table(cfg, log)
    result.update(variant=mi.variant(), mitsuba=mi.__version__, drjit=dr.__version__, machine=platform.node())
    if out is not None:
        write_json(out, result)
    return result


def cost_sweeps(cfg: dict, scale: str, reps: int, rounds: int, log) -> dict:
    """The voxel and ``D`` sweeps: ``rows`` and ``fits`` of the JSON."""
    vox = [(r, cfg["voxel_directions"]) for r in cfg["voxel_sweep"]]
    dirs = [(cfg["direction_resolution"], D) for D in cfg["direction_sweep"]]
    configs = vox + [c for c in dirs if c not in vox]
    rows = measure(configs, reps, rounds)
    by = {(r["resolution"], r["directions"]): r for r in rows}
    log(f"time and memory per step ({scale}; {reps} steps x {rounds} rounds, median)")
    log(f"{'voxels':>8} {'D':>4} {'lines':>9} {'s/step':>8} {'ratio':>6} {'held MiB':>9} {'step MiB':>9}")
    for sweep in (vox, dirs):
        base = by[sweep[0]]["seconds_per_step"]
        for c in sweep:
            r = by[c]
            r.setdefault("time_ratio", {})[f"{sweep[0]}"] = r["seconds_per_step"] / base
            log(
                f"{r['voxels']:>8} {r['directions']:>4} {r['lines_per_step']:>9} {r['seconds_per_step']:8.4f} "
                f"{r['seconds_per_step'] / base:6.2f} {r['held_bytes'] / 2**20:9.2f} {r['step_bytes'] / 2**20:9.2f}"
            )
        log("")
    fits = {
        "time ~ voxels^k (fixed D)": slope([by[c]["voxels"] for c in vox], [by[c]["seconds_per_step"] for c in vox]),
        "step memory ~ voxels^k (fixed D)": slope([by[c]["voxels"] for c in vox], [by[c]["step_bytes"] for c in vox]),
        "time ~ D^k (fixed voxels)": slope([c[1] for c in dirs], [by[c]["seconds_per_step"] for c in dirs]),
        "step memory ~ D^k (fixed voxels)": slope([c[1] for c in dirs], [by[c]["step_bytes"] for c in dirs]),
    }
    log_fits(fits, log)
    return {"rows": rows, "fits": fits}


def phase_sweep(cfg: dict, scale: str, reps: int, rounds: int, log) -> dict:
    sweep = measure_phase(cfg, reps, rounds)
    st = sweep["settings"]
    log(
        f"\nphase sweep ({scale}; {st['resolution']}^3 voxels, D = {st['directions']}, HG g = {st['g']:g}; "
        f"{reps} steps x {rounds} rounds, median)"
    )
    log(
        f"{'phase':>9} {'n':>3} {'K':>4} {'s/step':>8} {'t/iso':>6} {'held MiB':>9} {'held/iso':>8} "
        f"{'step MiB':>9} {'step/iso':>8}"
    )

    def ratio(v, width):
        return f"{'-' if v is None else f'{v:.2f}':>{width}}"

    for r in sweep["rows"]:
        log(
            f"{r['phase']:>9} {r['phase_bins'] or '-':>3} {r['bins_per_voxel']:>4} {r['seconds_per_step']:8.4f} "
            f"{ratio(r['time_ratio'], 6)} {r['held_bytes'] / 2**20:9.2f} {ratio(r['held_ratio'], 8)} "
            f"{r['step_bytes'] / 2**20:9.2f} {ratio(r['step_ratio'], 8)}"
        )
    log_fits(sweep["fits"], log)
    return sweep


def equal_time_table(cfg: dict, log) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        eq = equal_time(dict(cfg["equal"]), Path(tmp))
    log(
        f"\nequal time, cloud ({eq['settings']['resolution']}^3 voxels, D = {eq['settings']['directions']}, "
        f"pcg32) against volpath {eq['settings']['ref_spp']} spp:"
    )
    log(f"{'steps':>6} {'wall s':>8} {'SI err':>8} {'volpath err':>12} {'volpath/SI':>11}")
    for r in eq["rows"]:
        ratio = "-" if r["volpath_over_si"] is None else f"{r['volpath_over_si']:.2f}"
        vp = "-" if not np.isfinite(r["volpath_error"]) else f"{r['volpath_error']:.4f}"
        log(f"{r['steps']:>6} {r['seconds']:8.3f} {r['si_error']:8.4f} {vp:>12} {ratio:>11}")
    return eq


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="D = 16 in the voxel sweep, the phase sweep (16^3 voxels, n <= 4) and the equal-time run",
    )
    ap.add_argument("--tiny", action="store_true", help="tiny grids, one rep and round (a check that it runs)")
    ap.add_argument("--out", type=Path, help="JSON file for the tables and the fits")
    ap.add_argument("--reps", type=int, default=3, help="timed steps per configuration and round (default 3)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds, median taken (default 3)")
    ap.add_argument(
        "--only",
        choices=SECTIONS,
        help="run one section: cost (voxel and D sweeps), phase (the phase sweep) or equal "
        "(equal time against volpath); default all",
    )
    args = ap.parse_args(argv)
    if args.reps < 1 or args.rounds < 1:
        ap.error(f"--reps and --rounds must be >= 1, got {args.reps} and {args.rounds}")
    if args.tiny:
        args.reps = args.rounds = 1
    scale = "tiny" if args.tiny else "quick" if args.quick else "full"
    run(scale, args.out, args.reps, args.rounds, sections=(args.only,) if args.only else SECTIONS)
    return 0


if __name__ == "__main__":
    sys.exit(main())
