"""Memory of many scene loads in one process: the Cornell box loaded with its
own ``<integrator type="stochastic_iteration">``, rendered a few steps and
dropped, ``--loads`` times. Before the solve held its scene through a link
(si_mitsuba.transport.lines.SceneLink), the scene and its integrator held
each other and no load was ever freed.

Reported: the resident memory (``/proc/self/statm``, the current size, not
the high-water mark) after each load, and the growth per load over the last
two thirds of the loads (the first ones fill Dr.Jit's caches), next to the
memory one live load holds.

    python benchmarks/bench_scene_loads.py [--loads 30] [--res 32]
"""

from __future__ import annotations

import argparse
import gc
import os
from pathlib import Path

import drjit as dr
import mitsuba as mi

import si_mitsuba  # noqa: F401  (libLLVM, variant)

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def one_load(res: int):
    scene = mi.load_file(str(SCENE), resx=res, resy=res)
    image = mi.render(scene, spp=1)
    dr.eval(image)
    dr.sync_thread()
    return scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loads", type=int, default=30)
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--tiny", action="store_true", help="3 loads at 8 px (the test suite's run)")
    args = ap.parse_args()
    if args.tiny:
        args.loads, args.res = 3, 8

    held_before = rss_mib()
    kept = one_load(args.res)
    held = rss_mib() - held_before
    del kept
    gc.collect()

    sizes = []
    for _ in range(args.loads):
        one_load(args.res)
        gc.collect()
        dr.flush_malloc_cache()
        sizes.append(rss_mib())
    tail = sizes[len(sizes) // 3 :]
    per_load = (tail[-1] - tail[0]) / max(len(tail) - 1, 1)
    print(f"{'load':>5} {'RSS MiB':>9}")
    for k, s in enumerate(sizes, 1):
        print(f"{k:>5} {s:>9.1f}")
    print(
        f"one live load holds {held:.1f} MiB; growth over loads {len(sizes) - len(tail) + 1}-{len(sizes)}: "
        f"{per_load:+.2f} MiB per load ({per_load / held if held > 0 else float('nan'):+.1%} of a load)"
    )


if __name__ == "__main__":
    main()
