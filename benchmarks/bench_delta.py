"""Benchmark of the delta surfaces' walk (si_mitsuba.transport.delta). Ratios
measured in one run, the steps interleaved and each clock read after
``dr.sync_thread()``:

  plain     one step on the Cornell box (no delta surface: the plain walk)
  null      the same box with a tiny ``null`` sphere in a corner: the same
            lines, walked by the delta walk (what the machinery itself costs)
  spheres   the box with a glass and a mirror sphere instead of its boxes
            (the classic scene; lines that turn at the spheres)
  glossy    the box with a rough-conductor and a rough-plastic sphere
            instead (the gathered walk: a chain by BSDF sampling from each
            glossy hit, docs/design.md section 5.15)

``plain`` runs the code of a scene without any non-diffuse surface: the
plain operator and walk, which the delta and glossy machinery leaves as it
was (the visitor's extra argument is a Python ``None`` there).

    .venv/bin/python benchmarks/bench_delta.py [--reps 7] [--steps 5] [--tiny]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401
from si_mitsuba.study.scaffold import load_integrator
from si_mitsuba.study.timing import interleaved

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

GLOSSY = (
    '<shape type="sphere" id="brushed"><point name="center" x="0.4" y="-0.65" z="0.3"/>'
    '<float name="radius" value="0.35"/><bsdf type="roughconductor"><float name="alpha" value="0.2"/></bsdf></shape>'
    '<shape type="sphere" id="varnish"><point name="center" x="-0.4" y="-0.65" z="-0.35"/>'
    '<float name="radius" value="0.35"/><bsdf type="roughplastic"/></shape>'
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
    ap.add_argument("--tiny", action="store_true", help="256 patches, 32 lines, one round (the test suite's run)")
    args = ap.parse_args(argv)
    scale = {"patches": 256, "lines": 32} if args.tiny else {}
    if args.tiny:
        args.reps, args.steps = 1, 1
    scenes = {
        "plain": cornell(),
        "null": cornell(NULL_SPHERE),
        "spheres": cornell(SPHERES, boxes=False),
        "glossy": cornell(GLOSSY, boxes=False),
    }
    jobs = {}
    for name, scene in scenes.items():
        integ = load_integrator(**scale) if args.tiny else scene.integrator()
        integ.step(scene, 2)  # (compiles)
        jobs[name] = (integ, scene)

    def steps(integ, scene):
        return lambda: integ.step(scene, args.steps)

    med = interleaved(
        {k: steps(integ, scene) for k, (integ, scene) in jobs.items()}, rounds=args.reps, reduce=np.median, warm=False
    )
    for k, (integ, _) in jobs.items():
        ratio = med[k] / med["plain"]
        per_step = med[k] / args.steps
        print(f"{k:8s} {per_step * 1e3:7.1f} ms/step  x{ratio:.2f}  {type(integ.operator).__name__} {integ.pace}")


if __name__ == "__main__":
    main()
