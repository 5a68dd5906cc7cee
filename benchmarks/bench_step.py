"""The cost of one optimiser iteration on the Cornell box, stochastic
iteration against ``prb`` (``max_depth`` -1), at several image sizes.

One iteration is what Mitsuba's tutorial loop does: ``mi.render(scene,
params, spp=4)``, the image MSE against a fixed target, ``dr.backward``,
then a new value of the parameter (the red wall's reflectance) and
``params.update()``. Stochastic iteration runs at its defaults, which with
gradients enabled are the optimisation pace (design 5.13: patches, lines
per step, render and adjoint steps from the film and ``spp``), at the
plain defaults the pace replaced (16384 patches, ``6 x 256^2`` lines a
step, 1 render step, 16 adjoint steps, set explicitly: the settings the
user sets win) and at the previous round's hand-picked setting
(``--patches`` 4096 and ``--adjoint-steps`` 4). The atlas is built once
per scene: the first call (timed apart) pays for it, every later iteration
refreshes the materials on the same patches (design 5.12). Interleaved
rounds, the best of each (the machines are shared); every clock read after
``dr.sync_thread()``.

    python benchmarks/bench_step.py [--res 64 128 256] [--rounds 3] [--reps 3] [--tiny]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import drjit as dr
import mitsuba as mi

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba.study.timing import interleaved, timed

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
KEY = "red.reflectance.value"


def iteration(scene, params, integrator, target, spp: int):
    state = {"i": 0}

    def run():
        state["i"] += 1
        image = mi.render(scene, params, integrator=integrator, spp=spp, seed=state["i"])
        dr.backward(dr.mean(dr.square(image - target), axis=None))
        grad = dr.grad(params[KEY])
        # an optimiser's update: new parameters each iteration
        params[KEY] = dr.detach(params[KEY]) * 0.999 + 0.0005
        dr.enable_grad(params[KEY])
        params.update()
        return grad

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--patches", type=int, default=4096, help="the optimisation setting's patch budget")
    ap.add_argument("--adjoint-steps", type=int, default=4, help="the optimisation setting's adjoint steps")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--tiny", action="store_true", help="8 px, 128 patches, one round (the test suite's run)")
    args = ap.parse_args()
    if args.tiny:
        args.res, args.patches, args.rounds, args.reps = [8], 128, 1, 1

    print(f"one optimiser iteration (render {args.spp} spp, image MSE, backward, params.update), Cornell box")
    header = ("res", "prb s", "SI pace s", "x prb", "SI plain s", "x prb", f"SI {args.patches}/{args.adjoint_steps} s")
    header += ("x prb", "first s", "pace")
    print(" ".join(f"{h:>{w}}" for h, w in zip(header, (5, 8, 10, 7, 11, 7, 14, 7, 8, 0))))
    for res in args.res:
        scene = mi.load_file(str(SCENE), resx=res, resy=res)
        params = mi.traverse(scene)
        dr.enable_grad(params[KEY])
        params.update()
        target = mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=4, seed=99)
        small = {"patches": args.patches, "lines": 32} if args.tiny else {}
        plain = {"patches": 16384, "line_budget": 6 * 256**2, "render_steps": 1, "adjoint_steps": 16}
        integrators = {
            "prb": mi.load_dict({"type": "prb", "max_depth": -1}),
            "SI pace": mi.load_dict({"type": "stochastic_iteration", **small}),
            "SI plain": mi.load_dict({"type": "stochastic_iteration", **plain, **small}),
            "SI hand": mi.load_dict(
                {"type": "stochastic_iteration", "patches": args.patches, "adjoint_steps": args.adjoint_steps, **small}
            ),
        }
        fns = {name: iteration(scene, params, integ, target, args.spp) for name, integ in integrators.items()}
        # the first call of the pace: the atlas and the JIT compilation
        _, first = timed(fns["SI pace"])
        times = interleaved(fns, args.rounds, args.reps, reduce=min)
        p = times["prb"]
        pace = integrators["SI pace"]
        solve = pace.solve
        what = (
            f"{pace.atlas.count} patches, {pace.pace['lines']}^2 x {pace.pace['directions']} lines, "
            f"{pace.iterations} render and {solve.adjoint_steps} adjoint steps"
        )
        print(
            f"{res:>5} {p:>8.3f} {times['SI pace']:>10.3f} {times['SI pace'] / p:>7.2f} "
            f"{times['SI plain']:>11.3f} {times['SI plain'] / p:>7.2f} "
            f"{times['SI hand']:>14.3f} {times['SI hand'] / p:>7.2f} {first:>8.2f} {what}"
        )


if __name__ == "__main__":
    main()
