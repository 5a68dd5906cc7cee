"""Lighting design on the Cornell box: recover the lamp's radiance (RGB) from
a target on the floor, several ways, timed in lockstep in one process.

* ours: the surface objective (``si_mitsuba.surface_radiance``): the
  area-weighted MSE of the floor's patch radiance against the floor's patch
  solution at the true radiance (a long run of the same integrator with the
  first shot of area lights, whose floor is the least noisy); no camera.
  The lamp is the scene's one source of light, so the gradient is ``(g .
  L) / Le`` from the gradient chain's mean (design 5.13, "One source of
  light"), and the primal and chain means go on scaled across the lamp's
  changes (design 5.12).
* shot: the same with the first shot of area lights (``emitter_shot``:
  the lamp's light by one shadow ray a patch every step, design 5.4.2).
* adjoint: shot with its gradient by the adjoint iteration
  (``adjoint_steps`` fresh steps a round, as for any other parameter), the
  means still carried.
* restart: shot with its means restarting at every change of the radiance
  (from the warm start), as before a change that only scales the light's
  sources carried them on.
* ``prb`` (``max_depth`` -1), as its user would do it: an orthographic
  sensor looking down at the floor from just below the lamp, the image MSE
  against ``path`` (``max_depth`` -1) through the same sensor.

All start at the same wrong radiance, take ``mi.ad.Adam`` steps of the
same learning-rate schedule (the inverse study's decay), one iteration of
each in turn (so the load of a shared machine hits all alike; every clock
read after ``dr.sync_thread()``), over ``--seeds`` sets of random numbers
(the transport samplers' seeds and prb's camera seeds). Reported: the
parameter error ``|theta - theta*| / |theta*|`` over time (the first set),
the time until it stays below 2 % and the final error per set, and the
ratio of the median times to 2 %.

    python benchmarks/bench_surface.py [--iterations 80] [--res 64] [--spp 4] [--patches 1024]
        [--lines 32] [--render-steps 1] [--adjoint-steps 2] [--seeds 1]
        [--methods ours shot adjoint restart prb] [--lr 1.5] [--tiny]
"""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # (run as a script: the checkout's experiments)
from experiments.inverse import orthographic_floor
from si_mitsuba import surface_radiance
from si_mitsuba.study.metrics import stays_below
from si_mitsuba.study.timing import timed

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
KEY = "light.emitter.radiance.value"
START = 0.6  # the first guess: this fraction of the true radiance
THRESHOLD = 0.02


@contextmanager
def _patched(name: str):
    """``restart``: every change of the sources restarts the means (``Solve._carries`` answers no);
    ``adjoint``: the one source's identity never applies (``one_source`` answers no), the adjoint iteration
    serves; any other name: as it is."""
    from si_mitsuba.transport.gradients import adjoint
    from si_mitsuba.transport.solve import Solve

    owner, attribute, value = {
        "restart": (Solve, "_carries", lambda self, *args: False),
        "adjoint": (adjoint, "one_source", lambda *args: False),
    }.get(name, (None, None, None))
    if owner is None:
        yield
        return
    found = getattr(owner, attribute)
    setattr(owner, attribute, value)
    try:
        yield
    finally:
        setattr(owner, attribute, found)


METHODS = ["ours", "shot", "adjoint", "restart", "prb"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=80)
    ap.add_argument("--res", type=int, default=64, help="prb's orthographic image, res x res")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--patches", type=int, default=1024)
    ap.add_argument("--lines", type=int, default=32)
    ap.add_argument("--adjoint-steps", type=int, default=2)
    ap.add_argument("--render-steps", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=1, help="sets of random numbers (transport and camera seeds)")
    ap.add_argument("--methods", nargs="+", default=METHODS, choices=METHODS)
    ap.add_argument("--reference-steps", type=int, default=2000)
    ap.add_argument("--reference-spp", type=int, default=1024)
    # a tenth of the lamp's largest value, the inverse study's (at 0.5 both methods only travelled)
    ap.add_argument("--lr", type=float, default=1.5)
    ap.add_argument("--lr-decay", type=float, default=0.1, help="the learning rate's factor over the run")
    ap.add_argument("--tiny", action="store_true", help="3 iterations at 8 px, 64 patches (the test suite's run)")
    args = ap.parse_args()
    if args.tiny:
        args.iterations, args.res, args.patches, args.lines = 3, 8, 64, 16
        args.reference_steps, args.reference_spp = 20, 16

    scene = mi.load_file(str(SCENE), resx=16, resy=16, optimize=False)
    sensor = mi.load_dict(orthographic_floor(args.res))
    params = mi.traverse(scene)
    truth = np.asarray(params[KEY], np.float64).ravel()
    settings = {"type": "stochastic_iteration", "patches": args.patches, "lines": args.lines, "directions": 6}
    steps = {"adjoint_steps": args.adjoint_steps, "render_steps": args.render_steps}

    # The targets at the true radiance: the floor's patch solution (ours), path's image (prb).
    # (with the first shot of area lights: the same solution, unbiased either way, with far less noise on the floor)
    reference = mi.load_dict({**settings, "emitter_shot": True})
    reference.step(scene, args.reference_steps)
    floor_target = surface_radiance(scene, None, ["floor"], integrator=reference).radiance
    floor_target = mi.Color3f(dr.detach(floor_target))
    path = mi.load_dict({"type": "path", "max_depth": -1})
    image_target = mi.render(scene, sensor=sensor, integrator=path, spp=args.reference_spp, seed=12345)
    prb = mi.load_dict({"type": "prb", "max_depth": -1})

    def optimiser():
        opt = mi.ad.Adam(lr=args.lr)
        opt[KEY] = mi.Color3f(*(float(START * v) for v in truth))
        return opt

    def run(seed: int) -> tuple:
        """One set of random numbers: every method's errors and clocks, in lockstep."""
        transport = {"sampler": {"type": "pcg32", "seed": seed}}
        ours = {  # (the pace would turn the first shot on)
            name: mi.load_dict({**settings, **steps, **transport, "emitter_shot": name != "ours"})
            for name in args.methods
            if name != "prb"
        }
        runs = {name: optimiser() for name in args.methods}
        errors = {name: [] for name in runs}
        clocks = {name: [0.0] for name in runs}

        def step_ours(i, name):
            params.update(runs[name])
            with _patched(name):
                floor = surface_radiance(scene, params, ["floor"], integrator=ours[name])
                loss = dr.sum(floor.area * dr.square(floor.radiance - floor_target), axis=None) / dr.sum(floor.area)
                dr.backward(loss)
            runs[name].set_learning_rate(args.lr * args.lr_decay ** (i / args.iterations))
            runs[name].step()
            return runs[name][KEY]

        def step_prb(i):
            params.update(runs["prb"])
            image = mi.render(scene, params, sensor=sensor, integrator=prb, spp=args.spp, seed=i + 100_000 * seed)
            dr.backward(dr.mean(dr.square(image - image_target), axis=None))
            runs["prb"].set_learning_rate(args.lr * args.lr_decay ** (i / args.iterations))
            runs["prb"].step()
            return runs["prb"][KEY]

        for i in range(args.iterations):
            for name in runs:
                value, seconds = timed(lambda: step_prb(i) if name == "prb" else step_ours(i, name))
                clocks[name].append(clocks[name][-1] + seconds)
                x = np.asarray(value, np.float64).ravel()
                errors[name].append(float(np.linalg.norm(x - truth) / np.linalg.norm(truth)))
        # leave the scene at its true radiance
        params[KEY] = mi.Color3f(*(float(v) for v in truth))
        params.update()
        return errors, clocks

    sets = [run(seed) for seed in range(args.seeds)]
    names = list(sets[0][0])

    print(f"lighting design on the Cornell box: the lamp's radiance from the floor, start {START} x the truth")
    print(
        f"ours, shot (the first shot of area lights), adjoint, restart: {args.patches} patches, "
        f"{args.lines}^2 lines x 6, {args.render_steps} primal step(s) per iteration (adjoint: "
        f"{args.adjoint_steps} adjoint steps); prb: max_depth -1, orthographic {args.res}^2 at {args.spp} spp; "
        f"Adam lr {args.lr} decayed by {args.lr_decay} over {args.iterations} iterations; {args.seeds} seed set(s)"
    )
    errors, clocks = sets[0]
    print(f"{'iteration':>9}" + "".join(f" {n + ' err':>11} {n + ' s':>9}" for n in names))
    for i in range(args.iterations):
        if i % max(1, args.iterations // 10) == 0 or i == args.iterations - 1:
            print(f"{i:>9}" + "".join(f" {errors[n][i]:>11.4f} {clocks[n][i + 1]:>9.2f}" for n in names))
    to = {name: [] for name in names}
    for seed, (errors, clocks) in enumerate(sets):
        for name in names:
            e, t = np.asarray(errors[name]), np.asarray(clocks[name][1:])
            below = stays_below(e, THRESHOLD)  # the step from which the error stays below the threshold
            to[name].append(float("nan") if below is None else float(t[below]))
            print(
                f"set {seed} {name:>7}: below {THRESHOLD:.0%} from step {below} after {to[name][-1]:.2f} s, "
                f"final error {e[-1]:.4f}, {t[-1] / len(e) * 1000:.1f} ms per iteration"
            )
    if "prb" not in to:
        return
    # a set that never stays below counts as the slowest (the median of nan-free times would hide it)
    median = {name: float(np.median([v if np.isfinite(v) else np.inf for v in to[name]])) for name in names}
    for name in (n for n in names if n != "prb"):
        ratio = median["prb"] / median[name] if 0 < median[name] < np.inf else float("nan")
        print(f"time to {THRESHOLD:.0%} (median over {args.seeds} set(s)): prb / {name} = {ratio:.2f}")


if __name__ == "__main__":
    main()
