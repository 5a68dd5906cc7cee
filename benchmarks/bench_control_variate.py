"""The control variate of the random-directions operator
(si_mitsuba.transport.operators.control) against the plain operator, one
table, every ratio measured in one run:

* per-step variance at a fixed radiance ``L`` (the mean of a plain run of
  ``--burn`` steps): of each patch's step value (area-weighted over the
  patches) and of the area mean (what drives the iterate's AR(1) swing in a
  stiff scene), over ``--steps`` steps of each operator;
* the cost of a step, the operators interleaved;

for the two modes of the control (``mean``: the area-mean control radiance;
``optimal``: the per-patch weight learned from the earlier steps, which the
``--steps`` steps here include from its first step).

Scenes: the closed furnace at rho 0.9, 0.99, 0.999, the closed room, the
Cornell box (open at the front), the Sierpinski scene and the two plates
(open: the control should do little there, or harm).

    python benchmarks/bench_control_variate.py [--patches 1024] [--lines 64] [--steps 100] [--tiny]
    python benchmarks/bench_control_variate.py --solve 400   # and the solver's error, old vs new defaults
"""

from __future__ import annotations

import argparse
from pathlib import Path

import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba.study.scaffold import load_integrator
from si_mitsuba.study.timing import interleaved
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.operators.control import ControlVariate
from si_mitsuba.transport.operators.directions import RandomDirections

SCENES = Path(__file__).resolve().parents[1] / "scenes"
CASES = [
    ("furnace rho 0.9", "furnace_cube.xml", {"rho": "0.9"}),
    ("furnace rho 0.99", "furnace_cube.xml", {"rho": "0.99"}),
    ("furnace rho 0.999", "furnace_cube.xml", {"rho": "0.999"}),
    ("closed room", "closed_room.xml", {}),
    ("Cornell box", "cornell_box.xml", {}),
    ("Sierpinski", "sierpinski.xml", {}),
    ("two plates (open)", "two_plates.xml", {}),
]


def sampler():
    s = mi.load_dict({"type": "independent"})
    s.seed(0, 1)
    return s


def step_values(op, L, steps):
    """numpy ``(steps, P)``: the red channel of ``op`` applied to ``L``, one draw a step."""
    s, out = sampler(), []
    for _ in range(steps):
        out.append(np.asarray(op.apply(L, s)[0], np.float64))
        s.advance()
    return np.array(out)


def one_step(op, L):
    """A step of ``op`` on ``L`` (its sampler advanced), for the timing."""
    s = sampler()

    def step():
        out = op.apply(L, s)
        s.advance()
        return out

    return step


def solve_errors(cases, patches, lines, steps, seeds, rays):
    """The solver's error at equal steps, the previous defaults (``control
    = none``) beside today's (``control = auto``), and the cost of their
    steps measured interleaved: the error at equal time follows from both
    (a mean's error falls like ``1 / sqrt(steps)`` once its start is
    forgotten, so a cost ratio ``r`` weighs as an error ratio ``sqrt(r)``).
    Per scene the area-weighted relative L1 of the patch mean over
    ``seeds`` pcg32 seeds (median) against the exact answer (furnace) or
    the direct patch solve with ``rays`` rays a patch."""
    from si_mitsuba.study.metrics import patch_relative_l1
    from si_mitsuba.study.patch_solve import converged_patch_solution
    from si_mitsuba.study.scaffold import sampler as named_sampler

    print(f"{'scene':<20} {'steps':>6} {'error old':>10} {'error new':>10} {'new / old':>10} {'cost new/old':>13}")
    for name, file, params in cases:
        scene = mi.load_file(str(SCENES / file), **params)
        errs, integs = {}, {}
        for control in ("none", "auto"):
            errs[control] = []
            for seed in seeds:
                integ = load_integrator(
                    patches=patches, lines=lines, control=control, sampler=named_sampler("pcg32", seed)
                )
                integ.step(scene, steps)
                L, A = integ.patch_radiance(), integ.patch_areas()
                if "rho" in params:
                    ref = np.full_like(L, 1.0 / (1.0 - float(np.float32(params["rho"]))))
                else:
                    ref, _ = converged_patch_solution(scene, integ.atlas, rays_per_patch=rays)
                errs[control].append(patch_relative_l1(L, ref, A))
                integs[control] = integ
        cost = interleaved({c: (lambda i=i: i.step(scene, 1)) for c, i in integs.items()}, rounds=3, reps=4, reduce=min)
        old, new = float(np.median(errs["none"])), float(np.median(errs["auto"]))
        print(
            f"{name:<20} {steps:>6} {old:>10.3%} {new:>10.3%} {new / old:>10.3f} {cost['auto'] / cost['none']:>13.2f}",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patches", type=int, default=1024)
    ap.add_argument("--lines", type=int, default=64)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--burn", type=int, default=200)
    ap.add_argument("--solve", type=int, default=0, help="also the solver's error after this many steps, old vs new")
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2], help="seeds of --solve")
    ap.add_argument("--rays", type=int, default=256, help="rays per patch of --solve's reference (a square)")
    ap.add_argument("--tiny", action="store_true", help="two scenes, a few steps (the test suite's run)")
    args = ap.parse_args()
    cases = CASES[:1] + CASES[-1:] if args.tiny else CASES
    if args.tiny:
        args.patches, args.lines, args.steps, args.burn = 64, 16, 8, 8
        args.solve, args.seeds, args.rays = 4, [1], 16

    modes = ("mean", "optimal")
    head = "".join(f" {'patch var ' + m:>18} {'mean var ' + m:>17} {'cost ' + m:>13}" for m in modes)
    print(f"{'scene':<20}{head}  (ratios to the plain operator; optimal: escape rays per step)")
    for name, file, params in cases:
        scene = mi.load_file(str(SCENES / file), **params)
        atlas = build_atlas(scene, args.patches)
        ops = {"plain": RandomDirections(scene, atlas, args.lines, 6)}
        for m in modes:
            ops[m] = ControlVariate(RandomDirections(scene, atlas, args.lines, 6), m)
        integ = load_integrator(patches=args.patches, lines=args.lines, directions=6, control="none")
        integ.step(scene, args.burn)
        Lnp = integ.patch_radiance().astype(np.float32)
        L = mi.Color3f(*(mi.Float(Lnp[:, k]) for k in range(3)))
        A = np.asarray(atlas.area64)
        var, mean_var = {}, {}
        for key, op in ops.items():
            values = step_values(op, L, args.steps)
            var[key] = float(A @ values.var(axis=0) / A.sum())
            mean_var[key] = float((values @ A / A.sum()).var())
        cost = interleaved(
            {key: one_step(op, L) for key, op in ops.items()},
            rounds=3,
            reps=max(2, args.steps // 10),
            reduce=min,
        )

        def ratio(d, key):
            return d[key] / d["plain"] if d["plain"] > 0 else float("nan")

        cells = "".join(f" {ratio(var, m):>18.3g} {ratio(mean_var, m):>17.3g} {ratio(cost, m):>13.2f}" for m in modes)
        print(f"{name:<20}{cells}  ({ops['optimal'].rays_per_step} rays of {atlas.count} patches)", flush=True)
    if args.solve:
        solve_errors(cases, args.patches, args.lines, args.solve, args.seeds, args.rays)


if __name__ == "__main__":
    main()
