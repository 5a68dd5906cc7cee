"""The gap between stochastic iteration's gradient of an image loss and
``prb``'s on the same loss, against the patch count, on the Cornell box.

The loss: the image MSE against a ``path``-traced target (the scene's own
colours, ``--target-spp``), at the reflectances of the BSDFs ``red``,
``green`` and ``white`` all set to grey 0.5 (the inverse study's start).
``prb``'s gradient: the mean over ``--prb-seeds`` passes at ``--prb-spp``;
its own noise is shown by the gap between the means of its even and odd
passes (halved: the standard error of the full mean is about half of it).
Stochastic iteration's: one pass after ``--steps`` primal steps with
``--steps`` adjoint steps, with and without the final-gather display. The
gap: the relative L1 ``sum |g_SI - g_prb| / sum |g_prb|`` over the nine
numbers.

    python benchmarks/bench_gradient_gap.py [--patches 256 1024 4096] [--res 32] [--steps 1000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
KEYS = ("red.reflectance.value", "green.reflectance.value", "white.reflectance.value")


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patches", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--lines", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64, help="stochastic iteration's display spp")
    ap.add_argument("--prb-spp", type=int, default=256)
    ap.add_argument("--prb-seeds", type=int, default=8)
    ap.add_argument("--target-spp", type=int, default=4096)
    args = ap.parse_args()

    scene = mi.load_file(str(SCENE), resx=args.res, resy=args.res)
    target = mi.render(
        scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=args.target_spp, seed=1 << 16
    )
    params = mi.traverse(scene)
    for k in KEYS:
        params[k] = mi.Color3f(0.5)
        dr.enable_grad(params[k])
    params.update()

    t = time.perf_counter()
    prb = mi.load_dict({"type": "prb", "max_depth": -1})
    passes = [gradient(scene, params, prb, target, args.prb_spp, s) for s in range(args.prb_seeds)]
    dr.sync_thread()
    g_prb = np.mean(passes, axis=0)
    noise = gap(np.mean(passes[0::2], axis=0), np.mean(passes[1::2], axis=0)) / 2
    print(f"Cornell box {args.res}^2, MSE against path {args.target_spp} spp, colours at grey 0.5")
    print(
        f"prb: {args.prb_seeds} x {args.prb_spp} spp ({time.perf_counter() - t:.1f} s); its own noise "
        f"(even/odd halves, halved) {noise:.4f}"
    )
    print(f"  prb gradient {np.round(g_prb, 6).tolist()}")
    print(f"{'patches':>8} {'count':>6} {'gap (gather)':>13} {'gap (no gather)':>16} {'seconds':>8}")
    for budget in args.patches:
        row = []
        t = time.perf_counter()
        for gather in (True, False):
            integ = mi.load_dict(
                {
                    "type": "stochastic_iteration",
                    "patches": budget,
                    "lines": args.lines,
                    "adjoint_steps": args.steps,
                    "gather": gather,
                }
            )
            integ.step(scene, args.steps - 1)
            row.append(gap(gradient(scene, params, integ, target, args.spp, 0), g_prb))
        dr.sync_thread()
        print(f"{budget:8d} {integ.atlas.count:6d} {row[0]:13.4f} {row[1]:16.4f} {time.perf_counter() - t:8.1f}")


if __name__ == "__main__":
    main()
