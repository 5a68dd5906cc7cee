"""Glossy scenes against Mitsuba's ``path`` (docs/design.md section 5.15):
the scheme's converged error and its error at equal time, measured in one
run per scene (``bench_mitsuba_scenes.measure``: our steps for
``--seconds``, the ``nee`` display's image at ``--spp``, against ``path``
at ``max_depth`` -1 and ``--ref-spp``; the mean's bias, the relative RMSE,
the reference's own noise and our RMSE over ``path``'s at equal time).

  cornell-rough   the Cornell box of ``scenes/`` with a rough-conductor and
                  a rough-plastic sphere instead of its boxes (``GLOSSY`` and
                  ``MIXED``)
  cornell-sheen   the Cornell box with its back wall a rough mirror (alpha
                  0.1) and its two boxes plastic

    .venv/bin/python benchmarks/bench_glossy.py [--seconds 30] [--res 64] [--ref-spp 4096] [--spp 256] [--tiny]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import mitsuba as mi
from bench_delta import GLOSSY
from bench_mitsuba_scenes import measure

import si_mitsuba  # noqa: F401

SCENES = Path(__file__).resolve().parents[1] / "scenes"
BACK = '<bsdf type="roughconductor"><float name="alpha" value="0.1"/></bsdf>'


def cornell_xml(res: int, kind: str) -> mi.Scene:
    """The Cornell box at ``res`` x ``res`` pixels: ``rough`` with the glossy spheres of
    ``bench_delta`` instead of its boxes, ``sheen`` with its back wall a rough mirror and its boxes plastic."""
    xml = (SCENES / "cornell_box.xml").read_text()
    if kind == "rough":
        xml = re.sub(r'<shape type="cube" id="(small|large)-box">.*?</shape>', "", xml, flags=re.S)
        xml = xml.replace("</scene>", GLOSSY + "</scene>")
    else:
        xml = re.sub(r'(<shape type="rectangle" id="back">.*?)<ref id="[^"]*"/>', r"\1" + BACK, xml, flags=re.S)
        for box in ("small-box", "large-box"):
            xml = re.sub(
                rf'(<shape type="cube" id="{box}">.*?)<ref id="[^"]*"/>', r'\1<bsdf type="plastic"/>', xml, flags=re.S
            )
    return mi.load_string(xml, resx=str(res), resy=str(res))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--ref-spp", type=int, default=4096)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--tiny", action="store_true", help="a second each, 16 pixels, 16 spp (the test suite's run)")
    args = ap.parse_args(argv)
    if args.tiny:
        args.seconds, args.res, args.ref_spp, args.spp = 0.5, 16, 16, 4
    scenes = ("rough", "sheen")
    print("| scene | patches | steps | mean bias | rel. RMSE | reference noise | equal-time RMSE ratio (path spp) |")
    for kind in scenes:
        name = f"cornell-{kind}"
        r = measure(cornell_xml(args.res, kind), args.seconds, args.ref_spp, args.spp)
        print(
            f"| {name} | {r['patches']} | {r['steps']} | {r['bias']:+.2%} | {r['rmse']:.2%} | {r['ref_noise']:.2%} "
            f"| {r['ratio']:.2f} ({r['path_spp']}) |",
            flush=True,
        )


if __name__ == "__main__":
    main()
