"""Benchmark of instances of shape groups (lines.ShapeSlots): what a hit on
an instance costs against the same scene written without instances. Ratios
measured in one run, the steps interleaved and each clock read after
``dr.sync_thread()``:

  instanced   a shape group (a floor tile, a ball and a box) instanced
              ``--grid`` x ``--grid`` times, each rotated and scaled, under
              a plain area light
  flattened   the same shapes written out, each with to_world = the
              instance's times its own

Printed: the patch counts, the atlas build's time, a step's time, and the
RMS relative difference between the two solutions' per-shape area means
after the same steps, against the same difference between two seeds of
the flattened scene (the patches are numbered in another order, so the
two scenes draw different random numbers per patch: a ratio near 1 is
agreement within noise).

    .venv/bin/python benchmarks/bench_instances.py [--grid 4] [--steps 20] [--reps 5] [--tiny]
"""

from __future__ import annotations

import argparse

import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401
from si_mitsuba.study.timing import interleaved, timed
from si_mitsuba.transport.atlas.build import build_atlas

T = mi.ScalarTransform4f


def _diffuse(rho):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}}


# The group's shapes: (name, plugin, their own to_world, reflectance).
PARTS = (
    ("tile", "rectangle", T().scale(0.45), 0.6),
    ("ball", "sphere", T().translate([0.1, 0.0, 0.2]) @ T().scale(0.2), 0.8),
    ("box", "cube", T().translate([-0.2, 0.2, 0.1]) @ T().scale(0.1), 0.4),
)


def placements(grid: int):
    """The instances' to_world: a grid, each turned and scaled differently."""
    out = []
    for i in range(grid):
        for j in range(grid):
            at = [i - (grid - 1) / 2, j - (grid - 1) / 2, 0.0]
            out.append(T().translate(at) @ T().rotate([0, 0, 1], 17.0 * (i * grid + j)) @ T().scale(0.8 + 0.1 * i))
    return out


def scene(grid: int, instanced: bool) -> mi.Scene:
    size = grid / 2 + 1
    d = {
        "type": "scene",
        "light": {
            "type": "rectangle",
            "to_world": T().translate([0, 0, 2.5]) @ T().rotate([1, 0, 0], 180) @ T().scale(size),
            "bsdf": _diffuse(0.0),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 2.0}},
        },
    }
    if instanced:
        d["thing"] = {"type": "shapegroup"}
        for name, plugin, own, rho in PARTS:
            d["thing"][name] = {"type": plugin, "to_world": own, "bsdf": _diffuse(rho)}
    for k, place in enumerate(placements(grid)):
        if instanced:
            d[f"i{k:02d}"] = {"type": "instance", "shapegroup": {"type": "ref", "id": "thing"}, "to_world": place}
        else:
            for name, plugin, own, rho in PARTS:
                d[f"i{k:02d}_{name}"] = {"type": plugin, "to_world": place @ own, "bsdf": _diffuse(rho)}
    return mi.load_dict(d, optimize=False)


def shape_means(integ) -> dict:
    """``{(instance, part): area mean of the patch radiance}``, keyed alike for both scenes."""
    L, A = integ.patch_radiance(), integ.patch_areas()
    out = {}
    for r in integ.atlas.shapes:
        key = tuple(r.name.replace(" / ", "_").split("_")) if r.name != "light" else ("light",)
        sl = slice(r.first, r.first + r.total)
        out[key] = np.sum(L[sl] * A[sl, None], axis=0) / np.sum(A[sl])
    return out


def gap(a: dict, b: dict) -> float:
    """The RMS relative difference of two :func:`shape_means` (shapes where ``b`` is positive)."""
    assert sorted(a) == sorted(b), (sorted(a)[:4], sorted(b)[:4])
    d = [a[k] / b[k] - 1 for k in a if np.all(b[k] > 0)]
    return float(np.sqrt(np.mean(np.square(d))))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--patches", type=int, default=16384)
    ap.add_argument("--tiny", action="store_true")
    args = ap.parse_args(argv)
    if args.tiny:
        args.grid, args.steps, args.reps, args.patches = 2, 3, 2, 1024

    scenes = {k: scene(args.grid, k == "instanced") for k in ("instanced", "flattened")}
    builds = {k: timed(lambda s=s: build_atlas(s, patches=args.patches))[1] for k, s in scenes.items()}
    integ = {
        k: mi.load_dict(
            {"type": "stochastic_iteration", "patches": args.patches, "sampler": {"type": "independent", "seed": 1}}
        )
        for k in scenes
    }
    step = interleaved({k: (lambda k=k: integ[k].step(scenes[k], 1)) for k in scenes}, rounds=args.reps, reduce=min)
    means = {}
    for k, seed in (("instanced", 1), ("flattened", 1), ("flattened", 2)):
        solver = mi.load_dict(
            {"type": "stochastic_iteration", "patches": args.patches, "sampler": {"type": "independent", "seed": seed}}
        )
        solver.step(scenes[k], args.steps)
        means[k, seed] = shape_means(solver)
    count = {k: integ[k].atlas.count for k in scenes}
    between = gap(means["instanced", 1], means["flattened", 1])
    seeds = gap(means["flattened", 2], means["flattened", 1])

    print(f"{args.grid}x{args.grid} instances of a group of {len(PARTS)} shapes, {args.patches} patches budget")
    print(f"  {'scene':10s} {'patches':>8s} {'atlas build s':>14s} {'step s':>8s}")
    for k in scenes:
        print(f"  {k:10s} {count[k]:8d} {builds[k]:14.3f} {step[k]:8.4f}")
    print(
        f"  instanced/flattened: build {builds['instanced'] / builds['flattened']:.2f}x, "
        f"step {step['instanced'] / step['flattened']:.2f}x"
    )
    print(
        f"  RMS per-shape mean difference after {args.steps} steps: instanced vs flattened {between:.2e}, "
        f"flattened seed 1 vs 2 {seeds:.2e} (ratio {between / seeds:.2f})"
    )


if __name__ == "__main__":
    main()
