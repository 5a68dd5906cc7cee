"""The first shot of area lights (``emitter_shot``, docs/design.md 5.4.2)
against the lines alone, at equal wall time, in one run.

Per scene, integrators with and without the shot (``emitter_shot`` true
and false, the defaults otherwise, so that "lines" is the previous default:
with the control variate where ``auto`` keeps it, the closed room;
the transport sampler ``pcg32``, two seeds each) run INTERLEAVED in slices
of wall time (:func:`~si_mitsuba.study.equal_time.run_interleaved`, steps
timed between ``dr.sync_thread()`` calls), and their patch radiance is read
when each one's step time passes each checkpoint. The error is measured
without a reference: for two runs ``a``, ``b`` of one configuration (seeds
1 and 2) the per-patch error of one run is estimated by ``relL1(a, b) /
sqrt(2)`` (area-weighted relative L1 over the patches that do not emit;
for independent unbiased runs ``E|a - b|`` is ``sqrt(2)`` times ``E|a -
L|`` where the errors are normal). That holds only for unbiased runs, so
the bias check beside it: the relative L1 between the two configurations'
seed means at the last checkpoint over what their noise alone gives
(``sqrt(e_shot^2 + e_lines^2) / sqrt(2)``, in the same normal model): about 1
when both have the same expectation, well above 1 when one is biased.
With ``--reference-seconds T`` a reference run (the shot, seed 99, ``T``
seconds of steps) gives the error against it too, start-up bias included
(the reference's own noise, its pair estimate scaled by the square root of
the step counts, is printed beside it).
Steps per second and the error at equal steps (the equal-time error
scaled by the square root of the step counts' ratio) give the per-step
cost apart from the load on the machine.

    .venv/bin/python benchmarks/bench_emitter_shot.py   # cornell, sierpinski, closed_room, open; 12 s
    .venv/bin/python benchmarks/bench_emitter_shot.py --scenes cornell --seconds 15 --marks 3.4 6 12 15
    .venv/bin/python benchmarks/bench_emitter_shot.py --tiny                # a check that it runs
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

import si_mitsuba  # noqa: E402,F401
from si_mitsuba.study.equal_time import run_interleaved, warm_integrator  # noqa: E402
from si_mitsuba.study.metrics import patch_relative_l1  # noqa: E402
from si_mitsuba.study.patch_solve import non_emitting  # noqa: E402
from si_mitsuba.study.scaffold import integrator_dict  # noqa: E402
from si_mitsuba.transport.operators.emitter_shot import EmitterShot  # noqa: E402

SCENES = ROOT / "scenes"
SEEDS = (1, 2)
CONFIGS = {"lines": {"emitter_shot": False}, "shot": {"emitter_shot": True}}


def _open_scene():
    """An open scene without a lamp: a box on a floor under a constant environment."""
    T = mi.ScalarTransform4f
    white = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.6}}
    return mi.load_dict(
        {
            "type": "scene",
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
            "floor": {"type": "rectangle", "to_world": T().scale(3.0), "bsdf": white},
            "box": {"type": "cube", "to_world": T().translate([0, 0, 0.5]).scale(0.5), "bsdf": white},
        }
    )


# name: (loader, patch budget)
SCENE_TABLE = {
    "cornell": (lambda: mi.load_file(str(SCENES / "cornell_box.xml")), 4608),
    "sierpinski": (lambda: mi.load_file(str(SCENES / "sierpinski.xml"), transport="pcg32"), 4096),
    "closed_room": (lambda: mi.load_file(str(SCENES / "closed_room.xml")), 4096),
    "open": (_open_scene, 1024),
}
TINY = {"scenes": ["cornell"], "seconds": 0.4, "marks": [0.2, 0.4], "slice": 0.1, "patches": 256}


def bench_scene(name, seconds, marks, slice_s, patches, log, reference_seconds=0.0):
    loader, budget = SCENE_TABLE[name]
    scene = loader()
    budget = patches or budget
    integs, labels = [], []
    for label, settings in CONFIGS.items():
        for seed in SEEDS:
            props = integrator_dict(patches=budget, sampler={"type": "pcg32", "seed": seed}, **settings)
            integs.append(warm_integrator(props, scene))
            labels.append(label)
    shot = integs[len(SEEDS)].operator
    lamps = shot.count if isinstance(shot, EmitterShot) else 0
    atlas = integs[0].atlas
    A = integs[0].patch_areas()
    keep = non_emitting(atlas)
    runs = run_interleaved(scene, integs, seconds, marks, lambda i: i.patch_radiance()[keep].copy(), slice_s)
    ref = None
    if reference_seconds > 0:
        props = integrator_dict(patches=budget, sampler={"type": "pcg32", "seed": 99}, emitter_shot=True)
        (r,) = run_interleaved(
            scene,
            [warm_integrator(props, scene)],
            reference_seconds,
            [reference_seconds],
            lambda i: i.patch_radiance()[keep].copy(),
            slice_s,
        )
        ref, ref_steps = r["values"][0], r["steps"]
    log(f"[{name}] {atlas.count} patches, lamp patches shot: {lamps}, pace {integs[0].pace}, seeds {list(SEEDS)}")
    result = {"patches": int(atlas.count), "lamp_patches": int(lamps), "marks": list(marks), "configs": {}}
    err = {}
    for label in CONFIGS:
        rs = [r for r, lab in zip(runs, labels) if lab == label]
        steps = float(np.mean([r["steps"] for r in rs]))
        rate = float(np.mean([r["steps"] / r["seconds"] for r in rs]))
        e = [patch_relative_l1(rs[0]["values"][k], rs[1]["values"][k], A[keep]) / np.sqrt(2) for k in range(len(marks))]
        at = [float(np.mean([r["at_steps"][k] for r in rs])) for k in range(len(marks))]
        if ref is not None:
            against = [
                patch_relative_l1(0.5 * (rs[0]["values"][k] + rs[1]["values"][k]), ref, A[keep])
                for k in range(len(marks))
            ]
            result["configs"][label] = {"error_against_reference_of_seed_mean": against}
            log(
                f"[{name}] {label:5s}: the two seeds' mean against the reference: "
                + ", ".join(f"{100 * v:.2f} %" for v in against)
            )
        err[label] = (e, at, rs)
        result["configs"].setdefault(label, {}).update(steps_per_s=rate, steps=steps, error=e, at_steps=at)
        log(
            f"[{name}] {label:5s}: {rate:6.2f} steps/s; per-patch error "
            + ", ".join(f"{100 * v:.2f} % at {t:g} s ({s:.0f} steps)" for v, t, s in zip(e, marks, at))
        )
    (el, al, rl), (es, as_, rs_) = err["lines"], err["shot"]
    ratio_t = [s / max(l_, 1e-30) for s, l_ in zip(es, el)]
    ratio_s = [r * np.sqrt(s / max(l_, 1e-30)) for r, s, l_ in zip(ratio_t, as_, al)]
    cost = result["configs"]["lines"]["steps_per_s"] / result["configs"]["shot"]["steps_per_s"]
    mean_l = (rl[0]["values"][-1] + rl[1]["values"][-1]) / 2
    mean_s = (rs_[0]["values"][-1] + rs_[1]["values"][-1]) / 2
    noise = float(np.sqrt(es[-1] ** 2 + el[-1] ** 2) / np.sqrt(2))
    bias = patch_relative_l1(mean_s, mean_l, A[keep]) / max(noise, 1e-30)
    if ref is not None:
        own = es[-1] * np.sqrt(as_[-1] / ref_steps)
        log(f"[{name}] reference: {ref_steps} steps of the shot, its own noise about {100 * own:.2f} %")
    result.update(error_ratio_equal_time=ratio_t, error_ratio_equal_steps=ratio_s, step_cost_ratio=cost, bias=bias)
    log(
        f"[{name}] shot / lines: error at equal time "
        + ", ".join(f"{r:.3f}" for r in ratio_t)
        + "; at equal steps "
        + ", ".join(f"{r:.3f}" for r in ratio_s)
        + f"; cost a step {cost:.3f}x; bias check relL1(means) / noise {bias:.2f} (about 1: same expectation)"
    )
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", default=list(SCENE_TABLE), choices=list(SCENE_TABLE))
    ap.add_argument("--seconds", type=float, default=12.0, help="step time per integrator (default 12)")
    ap.add_argument("--marks", nargs="*", type=float, default=[3.4, 6.0, 12.0], help="checkpoints (s)")
    ap.add_argument("--slice", type=float, default=0.25, help="interleaving slice in seconds (default 0.25)")
    ap.add_argument("--patches", type=int, default=None, help="patch budget (default: the scene's)")
    ap.add_argument("--reference-seconds", type=float, default=0.0, help="a reference run of the shot (s)")
    ap.add_argument("--tiny", action="store_true", help="the Cornell box, 256 patches, 0.4 s (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)
    marks = sorted(m for m in args.marks if m <= args.seconds)
    print(
        f"variant {mi.variant()}, mitsuba {mi.__version__}, drjit {dr.__version__}, {os.cpu_count()} cores, "
        f"load {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    for name in args.scenes:
        log = lambda m: print(m, flush=True)
        bench_scene(name, args.seconds, marks, args.slice, args.patches, log, args.reference_seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
