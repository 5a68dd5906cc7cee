"""The gap between stochastic iteration's gradient of an image loss and
``prb``'s on the same loss, against the patch count, on the Cornell box,
for each display (``nee``, the default; ``patch``; ``gather``), beside
the noise of both gradients.

The loss: the image MSE against a ``path``-traced target (the scene's own
colours, ``--target-spp``), at the reflectances of the BSDFs ``red``,
``green`` and ``white`` all set to grey 0.5 (the inverse study's start).
``prb``'s gradient: the mean over ``--prb-seeds`` passes at ``--prb-spp``;
its own noise is shown by the gap between the means of its even and odd
passes (halved: the standard error of the full mean is about half of it).
Stochastic iteration's: ``--si-seeds`` independent passes per patch budget
and display (the transport sampler seeded ``0, 1, ...``, the display's
pixel samples too), each after ``--steps`` primal steps with ``--steps``
adjoint steps. The gap: the relative L1 ``sum |a - b| / sum |b|`` over the
nine numbers. Per budget and display it prints the mean gap of one pass to
``prb``, one pass's own noise (the mean gap of a pass to the passes' mean,
times ``sqrt(n / (n - 1))``), the gap of the passes' mean to ``prb``, and
the noise that mean still has (one pass's over ``sqrt(n)``): a gap of the
mean well above its noise and ``prb``'s is a bias; one that falls with the
passes as ``1 / sqrt(n)`` was noise.

    python benchmarks/bench_gradient_gap.py [--patches 256 1024 4096] [--res 32] [--steps 1000] [--si-seeds 4] [--tiny]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba.study.scaffold import load_integrator, sampler
from si_mitsuba.study.timing import timed

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
KEYS = ("red.reflectance.value", "green.reflectance.value", "white.reflectance.value")
DISPLAYS = ("nee", "patch", "gather")
TINY = {  # --tiny: a check that it runs
    "patches": [64],
    "res": 8,
    "steps": 3,
    "lines": 8,
    "spp": 1,
    "si_seeds": 2,
    "prb_spp": 1,
    "prb_seeds": 2,
    "target_spp": 4,
}


def gradient(scene, params, integrator, target, spp: int, seed: int) -> np.ndarray:
    """The MSE's gradient with respect to the three colours, ``(3, 3)``."""
    image = mi.render(scene, params, integrator=integrator, spp=spp, seed=seed, seed_grad=(1 << 20) + seed)
    dr.backward(dr.mean(dr.square(image - target), axis=None))
    g = np.array([np.asarray(dr.grad(params[k]), np.float64).ravel() for k in KEYS])
    for k in KEYS:
        dr.set_grad(params[k], 0.0)
    return g


def gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).sum() / np.abs(b).sum())


def spread(passes: list, reference: np.ndarray) -> dict:
    """Of ``passes`` (independent gradients, at least two) against
    ``reference``: the mean gap of one pass, one pass's own noise (its gap
    to the passes' mean, corrected by ``sqrt(n / (n - 1))`` for the mean
    sharing it), the gap of the mean, and the mean's noise (one pass's over
    ``sqrt(n)``)."""
    n = len(passes)
    if n < 2:
        raise ValueError(f"spread: needs at least two passes to measure their noise, got {n}")
    mean = np.mean(passes, axis=0)
    one = float(np.mean([gap(p, mean) for p in passes])) * np.sqrt(n / (n - 1))
    return {
        "pass_gap": float(np.mean([gap(p, reference) for p in passes])),
        "pass_noise": one,
        "mean_gap": gap(mean, reference),
        "mean_noise": one / np.sqrt(n),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patches", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--displays", nargs="+", default=list(DISPLAYS), choices=DISPLAYS)
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--lines", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64, help="stochastic iteration's display spp")
    ap.add_argument("--si-seeds", type=int, default=4, help="independent stochastic-iteration passes (>= 2)")
    ap.add_argument("--prb-spp", type=int, default=256)
    ap.add_argument("--prb-seeds", type=int, default=8)
    ap.add_argument("--target-spp", type=int, default=4096)
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)
    if args.si_seeds < 2:
        ap.error(f"--si-seeds must be >= 2 (their spread is SI's noise), got {args.si_seeds}")
    if args.prb_seeds < 2:
        ap.error(f"--prb-seeds must be >= 2 (its even and odd halves are prb's noise), got {args.prb_seeds}")

    scene = mi.load_file(str(SCENE), resx=args.res, resy=args.res)
    target = mi.render(
        scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=args.target_spp, seed=1 << 16
    )
    params = mi.traverse(scene)
    for k in KEYS:
        params[k] = mi.Color3f(0.5)
        dr.enable_grad(params[k])
    params.update()

    prb = mi.load_dict({"type": "prb", "max_depth": -1})
    passes, prb_seconds = timed(
        lambda: [gradient(scene, params, prb, target, args.prb_spp, s) for s in range(args.prb_seeds)]
    )
    g_prb = np.mean(passes, axis=0)
    noise = gap(np.mean(passes[0::2], axis=0), np.mean(passes[1::2], axis=0)) / 2
    print(f"Cornell box {args.res}^2, MSE against path {args.target_spp} spp, colours at grey 0.5")
    print(
        f"prb: {args.prb_seeds} x {args.prb_spp} spp ({prb_seconds:.1f} s); its own noise "
        f"(even/odd halves, halved) {noise:.4f}"
    )
    print(f"  prb gradient {np.round(g_prb, 6).tolist()}")
    print(
        f"SI: {args.si_seeds} passes per row, {args.steps} primal and adjoint steps, {args.lines}^2 lines, "
        f"display {args.spp} spp; gaps relative L1 to prb's mean"
    )
    header = ("patches", "count", "display", "pass gap", "pass noise", "mean gap", "mean noise", "seconds")
    print(f"{header[0]:>8} {header[1]:>6} {header[2]:>8} " + " ".join(f"{h:>10}" for h in header[3:]))

    def si_pass(budget, display, seed):
        """``(patch count, gradient)`` of one stochastic-iteration pass."""
        integ = load_integrator(
            patches=budget, lines=args.lines, adjoint_steps=args.steps, display=display, sampler=sampler("pcg32", seed)
        )
        integ.step(scene, args.steps - 1)
        return int(integ.atlas.count), gradient(scene, params, integ, target, args.spp, seed)

    for budget in args.patches:
        for display in args.displays:
            runs, seconds = timed(lambda b=budget, d=display: [si_pass(b, d, s) for s in range(args.si_seeds)])
            s = spread([g for _, g in runs], g_prb)
            print(
                f"{budget:8d} {runs[-1][0]:6d} {display:>8} {s['pass_gap']:10.4f} {s['pass_noise']:10.4f} "
                f"{s['mean_gap']:10.4f} {s['mean_noise']:10.4f} {seconds:10.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
