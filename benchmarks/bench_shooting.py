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

    .venv/bin/python benchmarks/bench_shooting.py [--only step choose bound] [--quick | --tiny]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401
from si_mitsuba.study.timing import interleaved, timed
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.iteration.stochastic import StochasticIteration
from si_mitsuba.transport.operators.build import make_operator
from si_mitsuba.transport.operators.shooting import Shooting, bound_loss

SCENES = Path(__file__).resolve().parents[1] / "scenes"
SCALES = {  # steps: the step section's; choices: the choose section's; bound_steps: the bound section's two runs
    "tiny": dict(patches=256, lines=16, steps=2, choices=5, bound_patches=100, bound_steps=(10, 20)),
    "quick": dict(patches=16384, lines=256, steps=10, choices=50, bound_patches=1000, bound_steps=(500, 3000)),
    "full": dict(patches=16384, lines=256, steps=40, choices=300, bound_patches=1000, bound_steps=(4000, 20000)),
}


def _sampler(seed=1):
    s = mi.load_dict({"type": "pcg32", "seed": seed})
    s.seed(0, 1)
    return s


def bench_step(sc):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas = build_atlas(scene, patches=sc["patches"])
    steps = {}
    for strategy in ("directions", "shooting", "combined"):
        op = make_operator(strategy, scene, atlas, lines=sc["lines"])
        it = StochasticIteration(atlas.emission)
        s = _sampler()
        it.step(op, s, 5)  # compile (both kernels of combined)
        steps[strategy] = lambda it=it, op=op, s=s: it.step(op, s)
    times = interleaved(steps, sc["steps"], warm=False, reduce=np.mean)  # the same machine load for all
    base = times["directions"]
    print(
        f"step  Cornell box, {atlas.count} patches, {sc['lines']}^2 lines x 6 directions, {sc['steps']} steps each "
        f"(mean; a combined step is one or the other, so its median means little):"
    )
    for strategy, t in times.items():
        print(f"  {strategy:10s} {1e3 * t:8.2f} ms/step   {t / base:6.3f} x directions")


def bench_choose(sc):
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas = build_atlas(scene, patches=sc["patches"])
    op = Shooting(scene, atlas)
    L = atlas.emission + mi.Color3f(0.1)
    dr.eval(L)
    n = sc["choices"]
    u = mi.Float(0.37)
    dr.make_opaque(u)
    j, _ = op.choose(L, u)
    dr.eval(j)

    def device_choices():
        for k in range(n):
            u = mi.Float((k * 0.618) % 1.0)
            dr.make_opaque(u)
            dr.eval(*op.choose(L, u))

    def host_choices():
        for k in range(n):
            w = np.asarray(mi.luminance(L) * atlas.area, dtype=np.float64)
            cdf = np.cumsum(w)
            jh = int(np.searchsorted(cdf, ((k * 0.618) % 1.0) * cdf[-1], side="right"))
            dr.eval(mi.UInt32(jh))

    device = timed(device_choices)[1] / n
    host = timed(host_choices)[1] / n
    print(
        f"choose  {atlas.count} patches: device {1e6 * device:.0f} us, host searchsorted {1e6 * host:.0f} us"
        f" ({host / device:.2f} x device)"
    )


def bench_bound(sc):
    rho, patches = 0.5, sc["bound_patches"]
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=rho)
    atlas = build_atlas(scene, patches=patches)
    a = atlas.area64
    bounds = (1.0, 0.25, 0.05, 0.01, 0.001)
    steps = sc["bound_steps"][0]
    unbounded, loss, err = bound_loss(scene, atlas, bounds, steps, _sampler)
    print(
        f"bound  furnace cube, {atlas.count} patches, uniform L, {steps} paired steps: unbounded factor {unbounded:.4f}"
    )
    for c, d, e in zip(bounds, loss, err):
        print(f"  c = {c:6.3f}: loss per bounce {100 * d:.3f} +- {100 * e:.3f} %")
    steps = sc["bound_steps"][1]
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
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args()
    for name in args.only:
        BENCHES[name](SCALES["tiny" if args.tiny else "quick" if args.quick else "full"])
