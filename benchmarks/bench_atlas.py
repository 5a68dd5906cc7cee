"""Patch atlas costs: ``lookup`` inside a compiled line walk, and the build.

Walk: an N x N bundle of parallel lines along a random direction (opaque, so
one kernel serves every step) through all hits of a scene, in one symbolic
``dr.while_loop``, three ways: bare (count hits), with ``atlas.lookup`` at
every hit, and with Mitsuba's ``compute_surface_interaction`` at every hit
(the alternative for finding a hit's local coordinates). Reported as ratios
against the bare walk measured in the same run, the modes interleaved, each
the best of ``--repeat`` rounds of ``--steps`` bundles (the machines are
shared and noisy: only ratios mean much). Build: seconds of ``build_atlas``
for growing budgets, with and without a point light (first-shot rays).

    python benchmarks/bench_atlas.py [--lines 256] [--steps 15] [--repeat 6] [--tiny]
"""

from __future__ import annotations

import argparse

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba.study.timing import timed
from si_mitsuba.transport.atlas.build import build_atlas

TINY = {"lines": 16, "steps": 1, "repeat": 1, "patches": 256, "budgets": [100, 1000]}  # --tiny: a check that it runs


@dr.syntax
def walk(scene, atlas, ray, mode: int):
    hits = mi.UInt32(0)  # hits along the line (valid patches)
    acc = mi.UInt32(0)  # a use of each hit's result
    active = mi.Bool(True)  # the line is still inside the scene
    while active:
        pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
        active &= pi.is_valid()
        if dr.hint(mode == 1, mode="scalar"):
            patch, valid = atlas.lookup(pi, ray, active)
            hits += dr.select(valid, 1, 0)
            acc += dr.select(valid, patch, 0)
        elif dr.hint(mode == 2, mode="scalar"):
            si = pi.compute_surface_interaction(ray, mi.RayFlags.Minimal, active)
            hits += dr.select(active, 1, 0)
            acc += dr.select(active, mi.UInt32(si.uv.x * 1e3 + si.uv.y), 0)
        else:
            hits += dr.select(active, 1, 0)
        ray.o = dr.select(active, ray(pi.t) + ray.d * 1e-4, ray.o)
    return hits, acc


def _bundle(scene, n, u):
    bs = scene.bbox().bounding_sphere()
    d = mi.warp.square_to_uniform_sphere(u)
    frame = mi.Frame3f(d)
    i, j = dr.meshgrid(dr.arange(mi.Float, n), dr.arange(mi.Float, n))
    x = (2 * (i + 0.5) / n - 1) * bs.radius
    y = (2 * (j + 0.5) / n - 1) * bs.radius
    o = bs.center + frame.to_world(mi.Vector3f(x, y, 0)) - d * (2 * bs.radius)
    return mi.Ray3f(o, dr.zeros(mi.Vector3f, n * n) + d)


def _time_walk(scene, atlas, mode, lines, steps, rng):
    times = []
    for _ in range(steps + 1):
        u = mi.Point2f(mi.Float(float(rng.uniform())), mi.Float(float(rng.uniform())))
        dr.make_opaque(u)
        times.append(timed(lambda u=u: walk(scene, atlas, _bundle(scene, lines, u), mode))[1])
    return min(times[1:])  # the first compiles


def _scenes():
    T = mi.ScalarTransform4f
    spheres = {f"s{i}": {"type": "sphere", "center": [i % 4, i // 4, 0], "radius": 0.4} for i in range(16)}
    return {
        "cornell box (meshes)": mi.load_dict(mi.cornell_box()),
        "16 spheres + floor": mi.load_dict(
            {
                "type": "scene",
                **spheres,
                "floor": {"type": "rectangle", "to_world": T().translate([1.5, 1.5, -0.5]).scale(3)},
                "lamp": {"type": "point", "position": [1.5, 1.5, 3]},
            }
        ),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lines", type=int, default=256, help="N of the N x N bundle")
    ap.add_argument("--steps", type=int, default=15, help="bundles per round")
    ap.add_argument("--repeat", type=int, default=6, help="interleaved rounds")
    ap.add_argument("--patches", type=int, default=16384)
    ap.add_argument("--budgets", type=int, nargs="+", default=[10**3, 10**4, 10**5, 10**6], help="build budgets")
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)

    rng = np.random.default_rng(0)
    print(f"walk of a {args.lines}^2 bundle through all hits, {args.patches} patches, variant {mi.variant()}")
    for name, scene in _scenes().items():
        atlas = build_atlas(scene, patches=args.patches)
        best = {0: float("inf"), 1: float("inf"), 2: float("inf")}
        for _ in range(args.repeat):
            for mode in best:
                best[mode] = min(best[mode], _time_walk(scene, atlas, mode, args.lines, args.steps, rng))
        bare = best[0]
        print(
            f"  {name}: bare {1e3 * bare:.2f} ms; lookup x{best[1] / bare:.2f}; "
            f"compute_surface_interaction x{best[2] / bare:.2f}"
        )

    print("build_atlas seconds (Cornell box; with a point light: first shot, 16 shadow rays per patch)")
    plain = mi.load_dict(mi.cornell_box())
    lit = mi.load_dict({**mi.cornell_box(), "lamp": {"type": "point", "position": [0, 0.5, 0]}})
    build_atlas(lit, patches=1024)  # compile once
    for patches in args.budgets:
        a, t_plain = timed(lambda n=patches: build_atlas(plain, patches=n))
        _, t_lit = timed(lambda n=patches: build_atlas(lit, patches=n))
        print(f"  {patches:>8} budget, {a.count:>8} patches: {t_plain:.2f} s, with first shot {t_lit:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
