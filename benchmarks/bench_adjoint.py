"""Costs of live parameters and gradients on the Cornell box: the change
check against a step, and a primal step, an adjoint step and one optimiser
step (``mi.render`` with ``params`` and ``dr.backward``) against one ``prb``
forward + backward pass at the same image size and spp.

Reported: seconds (best of ``--repeat`` rounds: the machines are shared and
noisy, only ratios mean much) and the peak resident memory each phase
reached (``ru_maxrss``, a high-water mark of the process, so each phase only
shows what it added to the earlier ones').

    python benchmarks/bench_adjoint.py [--patches 4096] [--lines 128] [--res 64] [--spp 4] [--repeat 3] [--tiny]
"""

from __future__ import annotations

import argparse
import resource
from pathlib import Path

import drjit as dr
import mitsuba as mi

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba.study.scaffold import load_integrator
from si_mitsuba.study.timing import best
from si_mitsuba.transport.gradients.adjoint import LinearIteration, transposed_apply
from si_mitsuba.transport.live import SceneWatch

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
KEYS = ("red.reflectance.value", "green.reflectance.value", "white.reflectance.value")
TINY = {"patches": 256, "lines": 16, "res": 8, "spp": 1, "repeat": 1}  # --tiny: a check that it runs


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patches", type=int, default=4096)
    ap.add_argument("--lines", type=int, default=128)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)

    scene = mi.load_file(str(SCENE), resx=args.res, resy=args.res)
    integ = load_integrator(patches=args.patches, lines=args.lines, adjoint_steps=1)
    integ.step(scene, 5)
    results = {}

    # ------------------------------------------------------------ the change check
    watch = SceneWatch(scene)
    results["change check"] = best(watch.changes, args.repeat, 50)
    results["primal step"] = best(lambda: integ.step(scene, 1), args.repeat, 20)
    results["prepare (the check in a step)"] = best(lambda: integ.prepare(scene), args.repeat, 50)

    # ------------------------------------------------------------ the adjoint step
    it, op, sampler = LinearIteration(integ.atlas.count), integ.operator, integ.transport_sampler
    source = integ.iteration.mean32()
    it.solve(lambda x, s: transposed_apply(op, x, s), source, sampler, 2)
    results["adjoint step"] = best(
        lambda: it.solve(lambda x, s: transposed_apply(op, x, s), source, sampler, 1), args.repeat, 20
    )
    memory = {"after primal and adjoint steps": rss_mib()}

    # ------------------------------------------------------------ an optimiser step
    params = mi.traverse(scene)
    for key in KEYS:
        dr.enable_grad(params[key])
    params.update()

    def optimiser_step(integrator):
        image = mi.render(scene, params, integrator=integrator, spp=args.spp)
        dr.backward(dr.mean(image, axis=None))
        for key in KEYS:
            params[key] = dr.detach(params[key]) * 0.999 + 0.0005
            dr.enable_grad(params[key])
        params.update()

    optimiser_step(integ)
    results["optimiser step (1 primal + 1 adjoint step, refresh)"] = best(lambda: optimiser_step(integ), args.repeat, 5)
    memory["after stochastic_iteration optimiser steps"] = rss_mib()
    prb = mi.load_dict({"type": "prb", "max_depth": 8})
    optimiser_step(prb)
    results["prb forward + backward"] = best(lambda: optimiser_step(prb), args.repeat, 3)
    memory["after prb"] = rss_mib()

    ref = results["prb forward + backward"]
    print(
        f"Cornell box {args.res}^2 spp {args.spp}, patches {integ.atlas.count}, lines {args.lines}^2 x "
        f"{integ.operator.directions}"
    )
    for name, seconds in results.items():
        print(f"  {name:55s} {seconds * 1e3:9.3f} ms   {seconds / ref:7.3f} x prb")
    print(f"  change check / primal step: {results['change check'] / results['primal step']:.4f}")
    for name, mib in memory.items():
        print(f"  peak RSS {name:45s} {mib:8.1f} MiB")


if __name__ == "__main__":
    main()
