"""Benchmark of the stochastic_iteration integrator. Every figure is a ratio
measured in one run (the machine is shared and noisy), printed as it comes:

  walk      a step's time against a bare walk of the same bundle through all
            its hits (no patches, no transport); ACCEPTANCE: at most 2x at
            the default patch budget (Cornell box)
  stepcost  a whole step of the integrator (``integ.step``: draw, walk,
            control variate, mean, burn-in, change watch) with one bundle
            (``directions = 1``, 256^2 lines, Cornell box) against the bare
            walk of the very lines the step casts, the walk that also finds
            each hit's patches (``walk + lookups``: what no step can skip)
            and the walk with the transport (``flux``); control ``none``
            and the default ``auto`` (off from the first step on this open
            box); the same in the closed furnace at rho 0.99, where the
            default control runs; aim 1.3x of the bare walk
  rays      line hits per second against Mitsuba's coherent
            ray_intersect_preliminary rays per second on the same bundle
  patches   a step's time and the integrator's memory against patches
            = 10^3 .. 10^6
  lines     a step's time against lines = 64 .. 1024
  display   the image of the mean (plain and with final gather) against a
            1-spp `path` render of the same sensor
  furnace   steps and seconds (also in units of one step's time) until the
            closed furnace at rho = 0.5 / 0.9 / 0.99 reaches 1 % / 3 % / 10 %
            with the defaults
  directions  the choice of the default `directions`: error on the stiff
            furnace against cost (step time measured interleaved)
  offset    the bias of the fixed grid offset on the two-plate form factor

    .venv/bin/python benchmarks/bench_integrator.py [--only walk rays ...] [--quick | --tiny] [--cpu]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401
from si_mitsuba.study.scaffold import load_integrator
from si_mitsuba.study.timing import best, interleaved, timed
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.lines import walk_lines
from si_mitsuba.transport.operators.control import ControlVariate
from si_mitsuba.transport.operators.directions import DEFAULT_DIRECTIONS, RandomDirections
from si_mitsuba.transport.operators.emitter_shot import EmitterShot

SCENES = Path(__file__).resolve().parents[1] / "scenes"
FORM_FACTOR_PLATES = 0.199825


SCALES = {
    # reps: timed calls per round; sweep_reps: per sweep point; size: the sized sections' integrators
    "tiny": {
        "reps": 1,
        "sweep_reps": 1,
        "bundle": {"patches": 256, "lines": 16},
        "patch_sweep": (10**2, 10**3),
        "line_sweep": (8, 16),
        "line_ref": 16,
        "size": {"patches": 256, "lines": 16},
        "furnace_caps": (10, 10, 10),
        "furnace_reps": 1,
        "directions_reps": 1,
        "directions_steps": (5, 5),
        "offset_lines": (8,),
        "offset_steps": 5,
    },
    "quick": {
        "reps": 5,
        "sweep_reps": 3,
        "bundle": {"patches": 16384, "lines": 256},
        "patch_sweep": (10**3, 10**4, 10**5),
        "line_sweep": (64, 128, 256, 512),
        "line_ref": 256,
        "size": {},
        "furnace_caps": (1000, 3000, 8000),
        "furnace_reps": 5,
        "directions_reps": 3,
        "directions_steps": (400, 800),
        "offset_lines": (8, 16, 64),
        "offset_steps": 300,
    },
}
SCALES["full"] = {
    **SCALES["quick"],
    "reps": 20,
    "sweep_reps": 10,
    "patch_sweep": (10**3, 10**4, 10**5, 10**6),
    "line_sweep": (64, 128, 256, 512, 1024),
    "directions_steps": (400, 2000),
    "offset_steps": 1500,
}


def step_seconds(integ, scene, reps: int) -> float:
    """Seconds per step of ``integ`` (stepped once first: the JIT compilation)."""
    return best(lambda: integ.step(scene, 1) or integ.iteration.current, 1, reps, warm=True)


def transport_sampler(seed=0):
    s = mi.load_dict({"type": "independent", "seed": seed})
    s.seed(0, 1)
    return s


def cornell(**kw):
    return mi.load_file(str(SCENES / "cornell_box.xml"), **{k: str(v) for k, v in kw.items()})


def furnace(rho):
    return mi.load_file(str(SCENES / "furnace_cube.xml"), rho=str(rho))


def fixed_bundle(scene, patches, lines, directions=DEFAULT_DIRECTIONS):
    atlas = build_atlas(scene, patches)
    op = RandomDirections(scene, atlas, lines, directions)
    o, w, active = op.bundle(*op.draw(transport_sampler()))
    dr.eval(o, w, active)
    return op, atlas, (o, w, active)


def step_fn(op, atlas, bundle):
    L = mi.Color3f(atlas.emission)

    def step():
        r = atlas.emission + op.gain * op.flux(L, *bundle)
        dr.eval(r)

    return step


# ------------------------------------------------------------ sections
def bench_walk(sc):
    op, atlas, bundle = fixed_bundle(cornell(), **sc["bundle"])
    t = interleaved(
        {"step": step_fn(op, atlas, bundle), "bare": lambda: op.hit_counts(*bundle)}, 5, sc["reps"], np.median
    )
    ratio = t["step"] / t["bare"]
    print(
        f"[walk] Cornell box, {atlas.count} patches, {op.directions} x {op.lines}^2 lines: step "
        f"{t['step'] * 1e3:.2f} ms, bare walk {t['bare'] * 1e3:.2f} ms: step / bare = {ratio:.2f} "
        f"({'PASS' if ratio <= 2 else 'FAIL'}: acceptance <= 2)"
    )


def bench_stepcost(sc):
    """A whole step against walks of the very lines the step casts: every timed
    callable walks, at its k-th call, the bundle of the k-th draw of one
    sampler sequence (the integrators' samplers start at the same position,
    and the walks take their bundles from a clone of it), so the ratios hold
    no difference of directions between them. On the open Cornell box the
    default control is off from the first step; in the closed furnace it
    runs (its escape rays, its mean, its kernels), settled after its
    decision."""
    for name, scene in (("Cornell box", cornell()), ("closed furnace rho 0.99", furnace(0.99))):
        _stepcost(sc, name, scene)


def _stepcost(sc, name, scene):
    size = {"patches": sc["bundle"]["patches"], "lines": sc["bundle"]["lines"], "directions": 1}
    integs = {c: load_integrator(control=c, **size) for c in ("none", "auto")}
    for integ in integs.values():
        integ.step(scene, 72)  # past the control's decision (at 64 learned steps) where it runs
    if isinstance(integs["auto"].operator, EmitterShot) and integs["auto"].operator.count:
        # The default's first shot of area lights casts rays of its own: the step without it beside.
        integs["auto, no shot"] = load_integrator(control="auto", emitter_shot=False, **size)
        integs["auto, no shot"].step(scene, 72)
    op = integs["none"].operator.bundles
    # Wall clock: 5 rounds of 4 reps calls in a row, the median round. CPU time (--cpu): every
    # call timed alone, the 20th percentile (the calls least disturbed by other processes).
    rounds, reps, reduce = (12 * sc["reps"], 1, _p20) if sc["cpu"] else (5, 4 * sc["reps"], np.median)
    calls = 1 + rounds * reps  # what interleaved() below makes of each callable
    twin = integs["none"].transport_sampler.clone()
    draws = []
    for _ in range(calls):
        draws.append(op.draw(twin))
        twin.advance()
    emission = mi.Color3f(integs["none"].atlas.emission)
    walks = {
        "walk + lookups": lambda b: patch_walk(op, *b),
        "flux": lambda b: op.gain * op.flux(emission, *b),
        "bare": lambda b: op.hit_counts(*b),
    }
    fns = {f"step ({c})": (lambda i=i: i.step(scene, 1)) for c, i in integs.items()}
    fns.update({k: _in_turn(fn, op, draws) for k, fn in walks.items()})
    fns.update(_own_rays(integs["auto"], calls))
    clock = time.thread_time if sc["cpu"] else time.perf_counter
    t = interleaved(fns, rounds, reps, reduce, clock=clock)
    cells = ", ".join(f"{k} {t[k] * 1e3:.2f} ms = x{t[k] / t['bare']:.2f}" for k in fns if k != "bare")
    lookups = ", ".join(f"{k} x{t[k] / t['walk + lookups']:.2f}" for k in fns if k.startswith("step"))
    control = "on" if getattr(integs["auto"].operator, "off", True) is False else "off"
    kernels, host = _host_share(integs["auto"], scene, 4 * sc["reps"])
    print(
        f"[stepcost{' cpu' if sc['cpu'] else ''}] {name}, {integs['none'].atlas.count} patches, 1 x {op.lines}^2 "
        f"lines, control auto {control}: "
        f"bare walk {t['bare'] * 1e3:.2f} ms; {cells} (aim: step <= 1.3x); against the walk with the patch "
        f"lookups: {lookups}; step (auto), wall clock: in its kernels {kernels * 1e3:.2f} ms, on the host "
        f"(tracing, launches) {host * 1e3:.2f} ms",
        flush=True,
    )


def _own_rays(integ, calls):
    """What a step casts beside its lines, timed alone: the first shot's
    shadow rays (``shot``: their weights and the gather of the iterate at
    their lamps' patches) or the control's escape estimate (``escape``, of
    consecutive steps: one kernel casts the rays of a block of steps, whose
    cost the 20th percentile of ``--cpu`` leaves out)."""
    operator, L = integ.operator, integ.iteration.current
    if isinstance(operator, EmitterShot) and operator.count:
        seeds = iter([dr.opaque(mi.Float, (k + 0.5) / calls) for k in range(calls)])

        def shot():
            j, weight = operator._rays(next(seeds))
            return operator.atlas.rho * (weight * dr.gather(mi.Color3f, L, j))

        return {"shot": shot}
    if isinstance(operator, ControlVariate) and not operator.off:
        # A control of its own (the same rays): the step's keeps its block of rays.
        twin = ControlVariate(operator.inner, operator.mode, operator.rays, operator.seed)
        steps = iter(range(operator.steps, operator.steps + calls))
        return {"escape": lambda: twin.escape_fractions(next(steps))}
    return {}


def _host_share(integ, scene, steps):
    """``(kernels, host)``: seconds a step spends in its kernels (Dr.Jit's
    kernel history) and beside them (tracing the step, compiling-or-finding
    its kernels, launching them), the mean over ``steps`` steps, both by the
    wall clock (the history's: CPU time would count less than the kernels'
    wall time on a loaded machine)."""
    integ.step(scene, 1)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        _, total = timed(lambda: integ.step(scene, steps))
        kernels = sum(k.get("execution_time", 0.0) for k in dr.kernel_history()) * 1e-3
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    return kernels / steps, max(total - kernels, 0.0) / steps


def _p20(values):
    return float(np.percentile(values, 20))


def _in_turn(walk, op, draws):
    """``walk(bundle)`` of the bundle of ``draws[k]`` at the k-th call."""
    calls = iter(draws)
    return lambda: walk(op.bundle(*next(calls)))


def patch_walk(op, o, w, active):
    """The bare walk plus what every step must find at each hit: the patch on
    either side (``atlas.lookup_sides``); the patch numbers summed per line
    (no transport)."""
    atlas = op.atlas

    def visit(ray, pi, hit, total):
        arrive, arrive_ok, ahead, ahead_ok = atlas.lookup_sides(pi, ray, hit)
        return total + dr.select(arrive_ok, arrive, 0) + dr.select(ahead_ok, ahead, 0)

    return walk_lines(op.scene, o, w, active, op.eps, visit, mi.UInt32(0))


def bench_rays(sc):
    scene = cornell()
    op, atlas, (o, w, active) = fixed_bundle(scene, **sc["bundle"])
    hits = int(dr.sum(op.hit_counts(o, w, active))[0])
    ray = mi.Ray3f(o, w)
    t = interleaved(
        {
            "step": step_fn(op, atlas, (o, w, active)),
            "bare": lambda: op.hit_counts(o, w, active),
            "rays": lambda: scene.ray_intersect_preliminary(ray, coherent=True, active=active).t,
        },
        5,
        sc["reps"],
        np.median,
    )
    n_rays = int(dr.count(active)[0])
    hits_s, bare_s, rays_s = hits / t["step"], hits / t["bare"], n_rays / t["rays"]
    print(
        f"[rays] {hits} line hits per step: {hits_s / 1e6:.1f} M hits/s in a step, {bare_s / 1e6:.1f} M in the "
        f"bare walk; coherent ray_intersect_preliminary on the bundle's {n_rays} first segments: "
        f"{rays_s / 1e6:.1f} M rays/s; step hits / rays = {hits_s / rays_s:.3f}, bare walk hits / rays = "
        f"{bare_s / rays_s:.3f}"
    )


def integrator_bytes(integ):
    """Bytes of the integrator's per-patch Dr.Jit arrays (atlas tables
    excluded, which the atlas benchmark covers) and the atlas's."""
    P = integ.atlas.count
    # iterate L (3 x f32), float64 sum (3 x f64), emission (3 x f32), gain
    # (3 x f32), display mean (3 x f32), per-step Phi (3 x f32)
    own = P * (12 + 24 + 12 + 12 + 12 + 12)
    atlas = 0
    for v in vars(integ.atlas).values():
        if isinstance(v, dr.ArrayBase) or (isinstance(v, list) and v and isinstance(v[0], dr.ArrayBase)):
            for a in v if isinstance(v, list) else [v]:
                atlas += np.asarray(a).nbytes
    return own, atlas


def bench_patches(sc):
    scene = cornell()
    rows = []
    for P in sc["patch_sweep"]:
        integ = load_integrator(patches=P)
        integ.step(scene, 1)
        t = step_seconds(integ, scene, sc["sweep_reps"])
        own, atlas = integrator_bytes(integ)
        rows.append((P, integ.atlas.count, t, own, atlas))
    t0, m0 = rows[0][2], rows[0][3]
    for P, count, t, own, atlas in rows:
        print(
            f"[patches] budget {P:>8}: {count:>8} patches, step {t * 1e3:7.2f} ms (x{t / t0:.2f} of {rows[0][0]}), "
            f"integrator arrays {own / 2**20:7.2f} MiB (x{own / m0:.0f}), atlas tables {atlas / 2**20:7.2f} MiB"
        )


def bench_lines(sc):
    scene = cornell()
    rows = []
    for n in sc["line_sweep"]:
        integ = load_integrator(lines=n, **{k: v for k, v in sc["size"].items() if k != "lines"})
        integ.step(scene, 1)
        rows.append((n, step_seconds(integ, scene, sc["sweep_reps"])))
    ref = sc["line_ref"]
    t_ref = dict(rows)[ref]
    for n, t in rows:
        print(
            f"[lines] lines {n:>5}: step {t * 1e3:8.2f} ms = x{t / t_ref:.2f} of lines={ref}; "
            f"per line x{(t / n**2) / (t_ref / ref**2):.2f}"
        )


def bench_display(sc):
    scene = cornell()
    sensor = scene.sensors()[0]
    plain = load_integrator(display="patch", **sc["size"])
    gather = load_integrator(display="gather", **sc["size"])
    path = mi.load_dict({"type": "path", "max_depth": -1})
    plain.step(scene, 5)
    gather.step(scene, 5)
    t = interleaved(
        {
            "plain": lambda: plain.render_mean(scene, sensor, spp=1),
            "gather": lambda: gather.render_mean(scene, sensor, spp=1),
            "path": lambda: mi.render(scene, sensor=sensor, integrator=path, spp=1),
            "step": lambda: plain.step(scene, 1) or plain.iteration.current,
        },
        5,
        sc["sweep_reps"],
        np.median,
    )
    print(
        f"[display] 256x256 at 1 spp: image of the mean {t['plain'] * 1e3:.2f} ms = x{t['plain'] / t['path']:.2f} "
        f"of a 1-spp path render ({t['path'] * 1e3:.2f} ms); with final gather x{t['gather'] / t['path']:.2f}; "
        f"one step = x{t['step'] / t['path']:.2f}"
    )


def relative_l1(integ, exact):
    L, A = integ.patch_radiance(), integ.patch_areas()
    return float(np.sum(A[:, None] * np.abs(L - exact)) / (3 * np.sum(A) * exact))


def bench_furnace(sc):
    for (rho, tol), cap in zip(((0.5, 0.01), (0.9, 0.03), (0.99, 0.10)), sc["furnace_caps"]):
        scene = furnace(rho)
        integ = load_integrator(**sc["size"])  # the scene's: the defaults
        integ.step(scene, 1)
        t_step = step_seconds(integ, scene, sc["furnace_reps"])
        integ.reset()
        exact, m, chunk, elapsed, err = 1 / (1 - rho), 0, min(10, cap), 0.0, 1.0
        while m < cap:
            elapsed += timed(lambda: integ.step(scene, chunk))[1]
            m += chunk
            err = relative_l1(integ, exact)
            if err < tol:
                break
        status = f"reached {err:.4f} < {tol}" if err < tol else f"NOT reached ({err:.4f}) within {cap} steps"
        print(
            f"[furnace] rho {rho}: {status} after {m} steps, {elapsed:.1f} s "
            f"(= {elapsed / t_step:.0f} times one step's {t_step * 1e3:.1f} ms)"
        )


def bench_directions(sc):
    """Error on the stiff cube furnace after equal cost, for D per step: the
    step times are measured interleaved, the error after the number of
    steps that this cost buys."""
    D_set = (1, 3, 4, 6)
    for rho, budget_steps_of_D3 in zip((0.9, 0.99), sc["directions_steps"]):
        scene = furnace(rho)
        integs = {D: load_integrator(directions=D, **sc["size"]) for D in D_set}
        for i in integs.values():
            i.step(scene, 1)
        t = interleaved(
            {D: (lambda i=i: i.step(scene, 1) or i.iteration.current) for D, i in integs.items()},
            sc["directions_reps"],
            sc["directions_reps"],
            np.median,
        )
        line = []
        for D in integs:
            errs = []
            for seed in (1, 2):
                integ = load_integrator(directions=D, sampler={"type": "independent", "seed": seed}, **sc["size"])
                steps = max(int(budget_steps_of_D3 * t[3] / t[D]), 1)
                integ.step(scene, steps)
                errs.append(relative_l1(integ, 1 / (1 - rho)))
            line.append(f"D={D}: cost x{t[D] / t[3]:.2f}, {steps} steps, L1 error {errs[0]:.3f} / {errs[1]:.3f}")
        print(
            f"[directions] rho {rho}, equal cost of {budget_steps_of_D3} steps of D=3: " + "; ".join(line), flush=True
        )


def bench_offset(sc):
    for lines in sc["offset_lines"]:
        out = []
        for offset in ("jitter", "fixed"):
            scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
            integ = load_integrator(lines=lines, offset=offset, directions=16)
            integ.step(scene, sc["offset_steps"])
            L, A = integ.patch_radiance(), integ.patch_areas()
            recv = integ.atlas.patch_shape() == [s.id() for s in scene.shapes()].index("receiver")
            F = np.sum(L[recv, 0] * A[recv]) / np.sum(A[recv]) / 0.5
            out.append(f"{offset} {F / FORM_FACTOR_PLATES - 1:+.4f}")
        print(f"[offset] two plates, lines {lines}: form factor relative error " + ", ".join(out), flush=True)


SECTIONS = {
    "walk": bench_walk,
    "stepcost": bench_stepcost,
    "rays": bench_rays,
    "patches": bench_patches,
    "lines": bench_lines,
    "display": bench_display,
    "furnace": bench_furnace,
    "directions": bench_directions,
    "offset": bench_offset,
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", choices=list(SECTIONS), help="run only these sections")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, smaller sizes")
    ap.add_argument("--tiny", action="store_true", help="one repetition, tiny sizes (a check that it runs)")
    ap.add_argument(
        "--cpu",
        action="store_true",
        help="stepcost: CPU time of the one thread that does all the work (Dr.Jit's thread pool emptied), "
        "each call alone, instead of the wall clock: on a loaded machine it counts the work, not the wait",
    )
    args = ap.parse_args(argv)
    sc = {**SCALES["tiny" if args.tiny else "quick" if args.quick else "full"], "cpu": args.cpu}
    if args.cpu:
        dr.set_thread_count(0)
    print(f"variant {mi.variant()}, mitsuba {mi.__version__}, drjit {dr.__version__}", flush=True)
    for name, fn in SECTIONS.items():
        if args.only and name not in args.only:
            continue
        _, seconds = timed(lambda fn=fn: fn(sc))
        print(f"   ({name}: {seconds:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
