"""Benchmark of the delta surfaces' walk (si_mitsuba.transport.delta). Ratios
measured in one run, the steps interleaved and each clock read after
``dr.sync_thread()``:

  plain     one step on the Cornell box (no delta surface: the plain walk)
  null      the same box with a tiny ``null`` sphere in a corner: the same
            lines, walked by the delta walk (what the machinery itself costs)
  spheres   the box with a glass and a mirror sphere instead of its boxes
            (the classic scene; lines that turn at the spheres)

    .venv/bin/python benchmarks/bench_delta.py [--reps 7] [--steps 5]
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401

SCENES = Path(__file__).resolve().parents[1] / "scenes"
NULL_SPHERE = (
    '<shape type="sphere" id="speck"><point name="center" x="0.9" y="0.9" z="-0.9"/>'
    '<float name="radius" value="0.01"/><bsdf type="null"/></shape>'
)
SPHERES = (
    '<shape type="sphere" id="glass"><point name="center" x="0.4" y="-0.65" z="0.3"/>'
    '<float name="radius" value="0.35"/><bsdf type="dielectric"/></shape>'
    '<shape type="sphere" id="metal"><point name="center" x="-0.4" y="-0.65" z="-0.35"/>'
    '<float name="radius" value="0.35"/><bsdf type="conductor"/></shape>'
)


def cornell(extra: str = "", boxes: bool = True) -> mi.Scene:
    """The Cornell box of ``scenes/``, with ``extra`` shapes (XML) and with or without its two boxes."""
    xml = (SCENES / "cornell_box.xml").read_text()
    if not boxes:
        xml = re.sub(r'<shape type="cube" id="(small|large)-box">.*?</shape>', "", xml, flags=re.S)
    return mi.load_string(xml.replace("</scene>", extra + "</scene>"))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args(argv)
    scenes = {"plain": cornell(), "null": cornell(NULL_SPHERE), "spheres": cornell(SPHERES, boxes=False)}
    jobs = {}
    for name, scene in scenes.items():
        integ = scene.integrator()
        integ.step(scene, 2)  # (compiles)
        jobs[name] = (integ, scene)
    times = {k: [] for k in jobs}
    for _ in range(args.reps):
        for k, (integ, scene) in jobs.items():
            dr.sync_thread()
            t0 = time.perf_counter()
            integ.step(scene, args.steps)
            dr.sync_thread()
            times[k].append((time.perf_counter() - t0) / args.steps)
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k, (integ, _) in jobs.items():
        ratio = med[k] / med["plain"]
        print(f"{k:8s} {med[k] * 1e3:7.1f} ms/step  x{ratio:.2f}  {type(integ.operator).__name__} {integ.pace}")


if __name__ == "__main__":
    main()
