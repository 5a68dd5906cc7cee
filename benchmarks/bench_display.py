"""Benchmark of the displays (si_mitsuba.transport.display.displays). Every figure is
a ratio measured in one run (the machine is shared and noisy), the timings
interleaved and each clock read after ``dr.sync_thread()``:

  per spp   the image of the mean per sample per pixel, for each display
            (``nee``, the default; ``patch``; ``gather``; ``smooth``),
            against Mitsuba's ``path`` (full depth) and ``path`` with
            ``max_depth = 2`` (direct light only) per spp, on the same sensor
  step      one step of the transport against one spp of each display
  direct    the cost of the ``smooth`` display's direct-part accumulator:
            one step that carries the area emission apart along the same
            lines (and sums it in float64) against one step without it

``nee``, ``patch`` and ``gather`` keep no accumulator of their own (they
read the mean the iteration keeps already); ``smooth`` makes the iteration
keep its direct part too, which is the step ratio printed.

    .venv/bin/python benchmarks/bench_display.py [--res 256] [--spp 16] [--reps 5] [--tiny]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401
from si_mitsuba.study.scaffold import load_integrator
from si_mitsuba.study.timing import interleaved

SCENES = Path(__file__).resolve().parents[1] / "scenes"
TINY = {"res": 16, "spp": 1, "reps": 1, "patches": 256, "lines": 16}  # --tiny: a check that it runs


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args(argv)
    size = {}  # the integrators' defaults
    if args.tiny:
        vars(args).update(TINY)
        size = {"patches": args.patches, "lines": args.lines}

    scene = mi.load_file(str(SCENES / "cornell_box.xml"), resx=str(args.res), resy=str(args.res))
    displays = ("nee", "patch", "gather", "smooth")
    integs = {d: load_integrator(display=d, **size) for d in displays}
    for integ in integs.values():
        integ.step(scene, 5)
    path = mi.load_dict({"type": "path", "max_depth": -1})
    direct = mi.load_dict({"type": "path", "max_depth": 2})
    spp = args.spp
    jobs = {d: (lambda i=i: i.render_mean(scene, spp=spp)) for d, i in integs.items()}
    jobs["path"] = lambda: mi.render(scene, integrator=path, spp=spp)
    jobs["path2"] = lambda: mi.render(scene, integrator=direct, spp=spp)
    nee, smooth = integs["nee"], integs["smooth"]
    jobs["step"] = lambda: nee.step(scene, 1) or nee.iteration.current
    jobs["step_direct"] = lambda: smooth.step(scene, 1) or smooth.iteration.current
    t = interleaved(jobs, args.reps, reduce=np.median)
    per = {k: v / spp for k, v in t.items() if not k.startswith("step")}
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"Cornell box {args.res}^2, {spp} spp per render, median of {args.reps} (load average {load}):")
    for d in displays:
        print(
            f"[per spp] {d:>6}: {per[d] * 1e3:8.3f} ms/spp = x{per[d] / per['path']:.2f} of path "
            f"({per['path'] * 1e3:.3f} ms/spp), x{per[d] / per['path2']:.2f} of path max_depth 2 "
            f"({per['path2'] * 1e3:.3f} ms/spp)"
        )
    print(
        f"[step] one step {t['step'] * 1e3:.2f} ms = x{t['step'] / per['nee']:.2f} of one nee spp, "
        f"x{t['step'] / per['smooth']:.2f} of one smooth spp, x{t['step'] / per['path']:.2f} of one path spp"
    )
    print(
        f"[direct] one step with the direct-part accumulator (display smooth) {t['step_direct'] * 1e3:.2f} ms "
        f"= x{t['step_direct'] / t['step']:.2f} of one step without it (nee, patch, gather)"
    )


if __name__ == "__main__":
    main()
