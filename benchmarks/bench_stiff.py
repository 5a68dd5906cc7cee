"""Equal-time errors of the iteration's starts and burn-ins on stiff and
open scenes (docs/design.md section 5.8), in one run.

Per (scene, setting): steps of ``stochastic_iteration`` (``lines`` 64, the
default patch budget unless ``--patches``, pcg32 seed 1) until ``seconds`` of
wall time (first step and JIT excluded), then the area-weighted relative L1
error of the patch mean against the exact answer (the furnace:
``Le / (1 - rho)``) or the converged patch solution
(:func:`si_mitsuba.study.patch_solve.converged_patch_solution`; the closed
room, the open Cornell box). Beside it, Mitsuba's ``path`` (max_depth -1) on
the furnace for the same time: its image-mean and median-pixel relative
errors. One seed per cell: the numbers carry their noise.

    .venv/bin/python benchmarks/bench_stiff.py [--seconds 10] [--long 60] [--patches 16384] [--only room cornell]
    .venv/bin/python benchmarks/bench_stiff.py --defaults   # the old and the new defaults only
    .venv/bin/python benchmarks/bench_stiff.py --tiny   # 0.01 s a cell, 64 patches: a check that it runs
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TINY = {"seconds": 0.01, "long": 0.01, "patches": 64, "lines": 8}  # --tiny: a check that it runs
SETTINGS = {
    "paper (emission, burn_in 0)": {"start": "emission", "burn_in": 0, "control": "none"},
    "emission, burn_in auto": {"start": "emission", "burn_in": "auto", "control": "none"},
    "ambient, burn_in 0": {"start": "ambient", "burn_in": 0, "control": "none"},
    "old default (ambient, auto)": {"start": "ambient", "burn_in": "auto", "control": "none"},
    "default (+ control auto)": {"start": "ambient", "burn_in": "auto", "control": "auto"},
}
DEFAULTS = ("old default (ambient, auto)", "default (+ control auto)")
"""The settings ``--defaults`` runs: the previous round's defaults and today's."""


def fixed(rho: float) -> dict:
    """Fixed burn-ins of 3 and 6 memories 1/(1-rho) from the paper's start."""
    tau = 1.0 / (1.0 - rho)
    return {
        f"emission, burn_in {int(k * tau)}": {"start": "emission", "burn_in": int(k * tau), "control": "none"}
        for k in (3, 6)
    }


def si_error(scene, reference, opts, seconds, lines, patches):
    from si_mitsuba.study.metrics import patch_relative_l1
    from si_mitsuba.study.scaffold import load_integrator, sampler
    from si_mitsuba.study.timing import timed

    integ = load_integrator(lines=lines, patches=patches, sampler=sampler("pcg32", 1), **opts)
    integ.step(scene, 1)
    spent = 0.0
    while spent < seconds:
        spent += timed(lambda: integ.step(scene, 8))[1]
    L, A = integ.patch_radiance(), integ.patch_areas()
    ref = reference(integ) if callable(reference) else np.full_like(L, reference)
    return patch_relative_l1(L, ref, A), integ.iterations, integ.iteration.auto_state


def path_errors(scene, exact, seconds):
    import mitsuba as mi

    from si_mitsuba.study.references import path_integrator
    from si_mitsuba.study.timing import timed

    integ, images, spent, spp = path_integrator(-1), [], 0.0, 0
    mi.render(scene, integrator=integ, spp=1, seed=0)  # JIT
    while spent < seconds:
        image, dt = timed(lambda: mi.render(scene, integrator=integ, spp=16, seed=1 + len(images)))
        images.append(np.asarray(image))
        spent += dt
        spp += 16
    img = np.mean(images, axis=0)
    return abs(img.mean() / exact - 1), float(np.median(np.abs(img / exact - 1))), spp


def patch_reference(scene, xml, params):
    """A callable: the converged patch solution for an integrator's atlas."""
    from si_mitsuba.study.patch_solve import converged_patch_solution

    cache = {}

    def ref(integ):
        if "L" not in cache:
            cache["L"], _ = converged_patch_solution(
                scene, integ.atlas, rays_per_patch=1024, scene_file=xml, params=params
            )
        return cache["L"]

    return ref


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--long", type=float, default=60.0, help="seconds for the furnace at rho 0.999")
    ap.add_argument("--patches", type=int, default=16384)
    ap.add_argument("--lines", type=int, default=64)
    ap.add_argument(
        "--only", nargs="*", choices=("furnace", "room", "cornell"), help="run only these scenes (default: all)"
    )
    ap.add_argument("--defaults", action="store_true", help="only the old and the new defaults, no path")
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    a = ap.parse_args(argv)
    if a.tiny:
        vars(a).update(TINY)
    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.references import load_scene

    furnace, room, cornell = (ROOT / "scenes" / f for f in ("furnace_cube.xml", "closed_room.xml", "cornell_box.xml"))
    cases = [
        ("furnace rho 0.99", furnace, {"rho": 0.99}, a.seconds, {**SETTINGS, **fixed(0.99)}),
        ("furnace rho 0.999", furnace, {"rho": 0.999}, a.long, {**SETTINGS, **fixed(0.999)}),
        ("closed room rho 0.85", room, {"rho": 0.85}, a.seconds, {**SETTINGS, **fixed(0.85)}),
        ("open Cornell box", cornell, {}, a.seconds, SETTINGS),
    ]
    print(f"lines {a.lines}, patches {a.patches}, pcg32 seed 1, one run per cell")
    print(f"{'scene':24s} {'setting':32s} {'s':>5s} {'steps':>7s} {'error':>9s}  auto")
    keys = {"furnace": "furnace", "closed": "room", "open": "cornell"}
    for name, xml, params, seconds, sets in cases:
        if a.only and keys[name.split()[0]] not in a.only:
            continue
        scene = load_scene(xml, params)
        if "furnace" in name:
            reference = float(1.0 / (1.0 - np.float32(params["rho"])))
        else:
            reference = patch_reference(scene, xml, params)
        if a.defaults:
            sets = {k: SETTINGS[k] for k in DEFAULTS}
        for label, opts in sets.items():
            err, steps, auto = si_error(scene, reference, opts, seconds, a.lines, a.patches)
            rule = "" if auto is None else f"{auto['decision']} restart={auto['restart']} at {auto['decided_at']}"
            print(f"{name:24s} {label:32s} {seconds:5.0f} {steps:7d} {err:9.3%}  {rule}", flush=True)
        if "furnace" in name and not a.defaults:
            mean_err, median_err, spp = path_errors(scene, 1.0 / (1.0 - params["rho"]), a.seconds)
            print(
                f"{name:24s} {'path (max_depth -1)':32s} {a.seconds:5.0f} {spp:7d} {mean_err:9.3%}  "
                f"image mean; median pixel {median_err:.3%}",
                flush=True,
            )


if __name__ == "__main__":
    main()
