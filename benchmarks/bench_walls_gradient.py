"""The gradient at the truth in the inverse study's walls case (one view,
its quick scale: the Cornell box at 64^2, 4 spp, the image MSE against the
study's ``path`` target), ``prb`` (``max_depth`` -1) against stochastic
iteration at the optimisation pace: over ``--steps`` optimiser-like steps
(the 9 wall reflectances set to the truth times ``1 +- 1e-4`` in turn, so
that every step is a change of the parameters, a new round and a restart
of the mean, as in an optimisation; ``seed`` and ``seed_grad`` new each
step), per method the spread (standard deviation over the steps) and the
mean of each of the 9 derivatives, and the mean's distance from zero in
its standard errors (``z``). The spread is the gradient's noise per
optimiser step; a mean far from zero at the truth is a bias of the
gradient (prb's too: the target is itself a finite-sample image), which
moves the optimum the optimiser settles at. With ``--race``, also the
study's own runs of the case (from ``--views`` views; from several, also
stochastic iteration through ``render_views``, one derivative pass for the
views) (``experiments.inverse``'s run pieces, not
stored: ``prb`` and the pace, 150 Adam steps at the quick scale), each's
seconds a step, the step from which its parameter error stays below 2 %
and the time to it (``inverse.time_to``), its final error and its mean
error after step 60. With ``--seed-sets N`` the race runs N times, every
image's seed offset by 1000 a time: near the 2 % line the step from
which a run stays below moves more with the camera samples than between
the methods.

    python benchmarks/bench_walls_gradient.py [--steps 60] [--race] [--views 1] [--seed-sets 1] [--tiny]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import inverse as inv


def gradients(method: str, sc, case, ref, steps: int) -> np.ndarray:
    """``(steps, 9)``: the derivatives of the image MSE at the truth, one row a step."""
    scene = case.scene(sc)
    params = mi.traverse(scene)
    integrator = mi.load_dict(inv.integrator_dict(method, sc, None, "nee"))
    truth = {k: mi.Color3f(params[k]) for k in case.keys}
    rows = []
    for i in range(steps + 1):  # the first step (the atlas, JIT compilation) left out
        for k in case.keys:
            params[k] = truth[k] * (1 + (1e-4 if i % 2 else -1e-4))
            dr.enable_grad(params[k])
        params.update()
        image = mi.render(scene, params, integrator=integrator, spp=sc.spp, seed=i, seed_grad=inv.GRAD_SEED + i)
        dr.backward(dr.mean(dr.square(image - ref), axis=None))
        if i:
            rows.append(np.concatenate([np.asarray(dr.grad(params[k]), np.float64).ravel() for k in case.keys]))
    return np.array(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--race", action="store_true", help="also the study's runs of the case: time to 2 %%")
    ap.add_argument(
        "--views",
        type=int,
        default=1,
        help="the walls case from this many views (the race's; with 2 or more "
        "also SI through render_views); --steps 0 leaves out the spread at the truth",
    )
    ap.add_argument(
        "--seed-sets",
        type=int,
        default=1,
        help="the race over this many sets of camera samples (every image's seed offset by 1000 a set): "
        "the step from which a run stays below 2 %% moves with them",
    )
    ap.add_argument("--tiny", action="store_true", help="8 px, a 16 spp target, 3 steps, a race of 3 (the suite's)")
    args = ap.parse_args()
    sc = inv.QUICK
    if args.tiny:
        sc, args.steps, args.race = dataclasses.replace(sc, res=8, target_spp=16, iterations=3), 3, True
    if args.views != 1:
        sc = dataclasses.replace(sc, view_counts=tuple(sorted({*sc.view_counts, args.views})))
    case = next(c for c in inv.cases(sc) if c.objective == "image" and not c.textured and c.views == args.views)
    target = inv._target_piece(sc, case)("target", None)
    if args.steps:
        spread(sc, case, target, args.steps)
    if args.race:
        for k in range(args.seed_sets):
            race(sc, case, target, 1000 * k)


def spread(sc, case, target, steps: int) -> None:
    """The gradient's spread and mean at the truth, one view (:func:`gradients`)."""
    ref = mi.TensorXf(np.asarray(target["images"][0], np.float32))
    g = {m: gradients(m, sc, case, ref, steps) for m in ("prb", "si")}
    print(f"walls case, {sc.res}^2, {sc.spp} spp, gradient at the truth over {steps} steps")
    print(f"{'':>10} {'rms spread':>11} {'rms mean':>10} {'max |z|':>8}  mean / spread per derivative")
    for m, rows in g.items():
        mean, sd = rows.mean(axis=0), rows.std(axis=0, ddof=1)
        z = mean / np.maximum(sd / np.sqrt(len(rows)), np.finfo(float).tiny)
        name = "prb" if m == "prb" else "SI pace"
        rms_sd, rms_mean, worst = np.sqrt(np.mean(sd**2)), np.sqrt(np.mean(mean**2)), np.max(np.abs(z))
        ratios = " ".join(f"{a:+.2f}" for a in mean / np.maximum(sd, np.finfo(float).tiny))
        print(f"{name:>10} {rms_sd:>11.3e} {rms_mean:>10.3e} {worst:>8.1f}  {ratios}")
    spread = {m: np.sqrt(np.mean(rows.std(axis=0, ddof=1) ** 2)) for m, rows in g.items()}
    print(f"SI pace's spread over prb's: {spread['si'] / spread['prb']:.2f}")


def race(sc, case, target, seed_offset: int = 0) -> None:
    """The study's runs of the case, ``prb`` and the pace, in this process
    (:func:`inv._run_piece`), every image's seed offset by ``seed_offset``."""
    print(
        f"the walls case's runs from {case.views} view(s) ({case.iterations(sc)} Adam steps, camera seeds from "
        f"{seed_offset}): time to {inv.THRESHOLD:.0%}; 'speed-up': prb's time to it over this run's; "
        "'mean error': over the steps after the 60th"
    )
    print(
        f"{'':>16} {'s a step':>9} {'stays below from step':>22} {'after s':>8} {'speed-up':>8} {'final error':>12}"
        f" {'mean error':>11}"
    )
    runs = [("prb", "prb", False), ("SI pace", "si", False)]
    if case.views > 1:  # the helper: one derivative pass for the views
        runs.append(("SI render_views", "si", True))
    base = None
    for name, method, one_pass in runs:
        display = "nee" if method == "si" else None
        run = inv._run_piece(sc, case, target, method, None, display, one_pass=one_pass, seed_offset=seed_offset)(
            name, None
        )
        seconds, step = inv.time_to(inv.THRESHOLD, run)
        per = float(np.mean(run["step_seconds"][1:])) if len(run["step_seconds"]) > 1 else float("nan")
        base = seconds if base is None else base
        speed = base / seconds if step is not None and seconds > 0 else float("nan")
        late = float(np.mean(run["param_error"][60:])) if len(run["param_error"]) > 60 else float("nan")
        print(
            f"{name:>16} {per:>9.4f} {str(step):>22} {seconds:>8.2f} {speed:>8.2f} {run['param_error'][-1]:>12.2%}"
            f" {late:>11.2%}"
        )


if __name__ == "__main__":
    main()
