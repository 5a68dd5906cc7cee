"""The cost of one optimiser iteration on the Cornell box, stochastic
iteration against ``prb`` (``max_depth`` -1), at several image sizes.

One iteration is what Mitsuba's tutorial loop does: ``mi.render(scene,
params, spp=4)``, the image MSE against a fixed target, ``dr.backward``,
then a new value of the parameter (the red wall's reflectance) and
``params.update()``. Stochastic iteration runs at its defaults (16384
patches, the pace rule's lines) and at the settings the inverse study uses
for optimisation (``--patches`` 4096 and ``--adjoint-steps`` 4 by
default). The atlas is built once per scene: the first call (timed apart)
pays for it, every later iteration refreshes the materials on the same
patches (design 5.12). Interleaved rounds, the best of each (the machines
are shared); every clock read after ``dr.sync_thread()``.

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
    header = ("res", "prb s", "SI default s", "x prb", "SI optimise s", "x prb", "first s")
    print(" ".join(f"{h:>{w}}" for h, w in zip(header, (5, 8, 13, 7, 14, 7, 8))))
    for res in args.res:
        scene = mi.load_file(str(SCENE), resx=res, resy=res)
        params = mi.traverse(scene)
        dr.enable_grad(params[KEY])
        params.update()
        target = mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=4, seed=99)
        small = {"patches": args.patches, "lines": 32} if args.tiny else {}
        integrators = {
            "prb": mi.load_dict({"type": "prb", "max_depth": -1}),
            "SI default": mi.load_dict({"type": "stochastic_iteration", **small}),
            "SI optimise": mi.load_dict(
                {"type": "stochastic_iteration", "patches": args.patches, "adjoint_steps": args.adjoint_steps, **small}
            ),
        }
        fns = {name: iteration(scene, params, integ, target, args.spp) for name, integ in integrators.items()}
        # the first call of the optimisation setting: the atlas and the JIT compilation
        _, first = timed(fns["SI optimise"])
        times = interleaved(fns, args.rounds, args.reps, reduce=min)
        p = times["prb"]
        print(
            f"{res:>5} {p:>8.3f} {times['SI default']:>13.3f} {times['SI default'] / p:>7.2f} "
            f"{times['SI optimise']:>14.3f} {times['SI optimise'] / p:>7.2f} {first:>8.2f}"
        )


if __name__ == "__main__":
    main()
