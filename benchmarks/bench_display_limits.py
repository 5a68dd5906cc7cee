"""What limits the image of the ``nee`` display (issue 13): the noise of the
solution, the patch grid, and the display's own noise, each measured on its
own, on the Cornell box, against Mitsuba's ``path`` at high spp.

For each patch budget, two independent runs (chains ``A`` and ``B``: the
transport sampler seeded apart) take the same steps. At each checkpoint, with
``e(x, y)`` the relative L1 of image ``x`` against ``y``
(:func:`si_mitsuba.study.metrics.relative_l1`; for two independent noisy
images of one expectation ``e / sqrt 2`` is the noise of one of them):

  total     ``e(A at --spp, reference)``: what a user sees
  display   ``e(A at --spp seed 1, A at --spp seed 2) / sqrt 2``: the display's
            own noise at ``--spp``, the mean held fixed
  solution  ``e(A at --hi-spp, B at --hi-spp) / sqrt 2``, both displays on the same
            sensor samples (one seed), so that what differs is the mean
  floor     ``e((A + B) / 2 at --hi-spp, reference)``, less in quadrature the
            parts of it that are noise (the solution's / sqrt 2, the display's at
            --hi-spp, the reference's): the patch grid's bias (the display reads a
            piecewise-constant solution), the part no number of steps or spp removes

The reference's own noise is that of ``path`` at ``--ref-spp``, measured as the
display's is (two seeds at a lower spp, scaled by ``sqrt(spp / ref_spp)``).
Errors of independent parts add roughly in quadrature (pixel errors, not
their L1, add so exactly). Times are wall seconds after ``dr.sync_thread()``.

    python benchmarks/bench_display_limits.py [--res 128] [--patches 4096 16384 65536] [--steps 1000] [--tiny]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path

import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba.study.metrics import relative_l1
from si_mitsuba.study.references import load_scene, path_integrator, path_reference
from si_mitsuba.study.scaffold import checkpoints, load_integrator, sampler
from si_mitsuba.study.timing import timed

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
TINY = {"res": 8, "patches": [128], "lines": 8, "steps": 10, "spp": 1, "hi_spp": 4, "ref_spp": 16}  # --tiny


def image(integrator, scene, spp: int, seed: int) -> np.ndarray:
    return np.asarray(integrator.render_mean(scene, spp=spp, seed=seed), np.float64)


def quadrature_rest(total: float, *parts: float) -> float:
    """``sqrt(total^2 - sum parts^2)``, zero where the parts explain it all."""
    return math.sqrt(max(0.0, total**2 - sum(p**2 for p in parts)))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--patches", type=int, nargs="+", default=[4096, 16384, 65536])
    ap.add_argument("--lines", type=int, default=256)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--per-decade", type=int, default=1)
    ap.add_argument("--spp", type=int, default=16, help="the display's spp a user would take")
    ap.add_argument("--hi-spp", type=int, default=1024, help="the display's spp that removes most of its noise")
    ap.add_argument("--ref-spp", type=int, default=8192)
    ap.add_argument("--cache", type=Path, help="the reference's folder (default out/bench_display_limits)")
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or (Path(tmp) if args.tiny else Path("out/bench_display_limits"))
        table(args, cache)


def table(args, cache: Path) -> None:
    """Print the table of ``args`` (the reference's path image cached in ``cache``)."""

    params = {"resx": args.res, "resy": args.res}
    scene = load_scene(SCENE, params)
    ref = path_reference(SCENE, spp=args.ref_spp, seed=0, params=params, cache_dir=cache).image
    path = path_integrator()
    probe = 256
    a, b = (np.asarray(mi.render(scene, integrator=path, spp=probe, seed=s), np.float64) for s in (11, 12))
    ref_noise = relative_l1(a, b) / math.sqrt(2) * math.sqrt(probe / args.ref_spp)
    print(
        f"Cornell box {args.res}^2, {args.lines}^2 lines x 6 directions, reference path {args.ref_spp} spp "
        f"(its noise {ref_noise:.4f}); load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print(
        f"{'patches':>8} {'steps':>6} {'step s':>7} {'total':>7} {'display':>8} {'solution':>9} "
        f"{'floor':>7} {'hi-spp':>7}   (errors at {args.spp} spp; display's noise at {args.hi_spp} spp in 'hi-spp')"
    )
    for patches in args.patches:
        chains = [load_integrator(patches=patches, lines=args.lines, sampler=sampler("pcg32", s)) for s in (0, 1)]
        done, seconds = 0, 0.0
        for c in checkpoints(args.steps, args.per_decade):
            for chain in chains:
                _, dt = timed(lambda ch=chain, n=c - done: ch.step(scene, n) or ch.iteration.current)
                if chain is chains[0]:
                    seconds += dt
            done = c
            A = chains[0]
            low1, low2 = image(A, scene, args.spp, 1), image(A, scene, args.spp, 2)
            hi_a, hi_b = (image(ch, scene, args.hi_spp, 3) for ch in chains)
            hi_a2 = image(A, scene, args.hi_spp, 4)
            total = relative_l1(low1, ref)
            display = relative_l1(low1, low2) / math.sqrt(2)
            display_hi = relative_l1(hi_a, hi_a2) / math.sqrt(2)
            solution = relative_l1(hi_a, hi_b) / math.sqrt(2)
            both = relative_l1(0.5 * (hi_a + hi_b), ref)
            floor = quadrature_rest(both, solution / math.sqrt(2), display_hi, ref_noise)
            print(
                f"{A.atlas.count:>8} {c:>6} {seconds:>7.2f} {total:>7.4f} {display:>8.4f} {solution:>9.4f} "
                f"{floor:>7.4f} {display_hi:>7.4f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
