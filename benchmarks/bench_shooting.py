"""Benchmark of the shooting operator and the combined strategy. Every
figure is measured in one run (the machine is shared and noisy):

  step      per-step time of shooting and combined against directions on the
            Cornell box at the integrator's defaults (16384 patches, 256 x 256
            lines, 6 directions), interleaved, with the ratio
  choose    the shooter's inverse-CDF search on the device (prefix sum and
            dr.binary_search, no sync) against a host-side np.searchsorted
            on the same weights (one sync per step)
  bound     the bias of the G bound in the closed cube furnace against
            Le / (1 - rho), for several bound constants c

    .venv/bin/python benchmarks/bench_shooting.py [--only step choose bound] [--quick]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.iteration.stochastic import StochasticIteration
from si_mitsuba.transport.operators.build import make_operator
from si_mitsuba.transport.operators.shooting import Shooting, bound_loss

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _sampler(seed=1):
    s = mi.load_dict({"type": "pcg32", "seed": seed})
    s.seed(0, 1)
    return s


def bench_step(quick):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas = build_atlas(scene, patches=16384)
    runs = {}
    for strategy in ("directions", "shooting", "combined"):
        op = make_operator(strategy, scene, atlas, lines=256)
        it = StochasticIteration(atlas.emission)
        s = _sampler()
        it.step(op, s, 5)  # compile (both kernels of combined)
        dr.sync_thread()
        runs[strategy] = (op, it, s, [])
    steps = 10 if quick else 40
    for _ in range(steps):  # interleaved: the same machine load for all
        for op, it, s, times in runs.values():
            t = time.perf_counter()
            it.step(op, s)
            dr.sync_thread()  # LLVM kernels run asynchronously
            times.append(time.perf_counter() - t)
    base = np.mean(runs["directions"][3])
    print(
        f"step  Cornell box, {atlas.count} patches, 256^2 lines x 6 directions, {steps} steps each "
        f"(mean; a combined step is one or the other, so its median means little):"
    )
    for strategy, (_, _, _, times) in runs.items():
        t = np.mean(times)
        print(f"  {strategy:10s} {1e3 * t:8.2f} ms/step   {t / base:6.3f} x directions")


def bench_choose(quick):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas = build_atlas(scene, patches=16384)
    op = Shooting(scene, atlas)
    L = atlas.emission + mi.Color3f(0.1)
    dr.eval(L)
    n = 50 if quick else 300
    u = mi.Float(0.37)
    dr.make_opaque(u)
    j, _ = op.choose(L, u)
    dr.eval(j)
    t = time.perf_counter()
    for k in range(n):
        u = mi.Float((k * 0.618) % 1.0)
        dr.make_opaque(u)
        j, total = op.choose(L, u)
        dr.eval(j, total)
    dr.sync_thread()
    device = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for k in range(n):
        w = np.asarray(mi.luminance(L) * atlas.area, dtype=np.float64)
        cdf = np.cumsum(w)
        jh = int(np.searchsorted(cdf, ((k * 0.618) % 1.0) * cdf[-1], side="right"))
        jj = mi.UInt32(jh)
        dr.eval(jj)
    host = (time.perf_counter() - t) / n
    print(
        f"choose  {atlas.count} patches: device {1e6 * device:.0f} us, host searchsorted {1e6 * host:.0f} us"
        f" ({host / device:.2f} x device)"
    )


def bench_bound(quick):
    rho, patches = 0.5, 1000
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=rho)
    atlas = build_atlas(scene, patches=patches)
    a = atlas.area64
    bounds = (1.0, 0.25, 0.05, 0.01, 0.001)
    steps = 500 if quick else 4000
    unbounded, loss, err = bound_loss(scene, atlas, bounds, steps, _sampler)
    print(
        f"bound  furnace cube, {atlas.count} patches, uniform L, {steps} paired steps: unbounded factor {unbounded:.4f}"
    )
    for c, d, e in zip(bounds, loss, err):
        print(f"  c = {c:6.3f}: loss per bounce {100 * d:.3f} +- {100 * e:.3f} %")
    steps = 3000 if quick else 20000
    print(f"bound  furnace cube, rho = {rho}, {atlas.count} patches, {steps} steps, seeds 1 and 2:")
    for c in bounds:
        rel = []
        for seed in (1, 2):
            it = StochasticIteration(atlas.emission, burn_in=50)
            it.step(Shooting(scene, atlas, bound=c), _sampler(seed), steps)
            m = it.mean_numpy()
            rel.append((m[:, 0] * a).sum() / a.sum() * (1 - rho) - 1)
        print(f"  c = {c:6.3f}: relative error {100 * rel[0]:+.2f} % / {100 * rel[1]:+.2f} %")


BENCHES = {"step": bench_step, "choose": bench_choose, "bound": bench_bound}

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", choices=list(BENCHES), default=list(BENCHES))
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    for name in args.only:
        BENCHES[name](args.quick)
