"""The cost of K views per optimiser iteration: the Cornell box seen by K
sensors (the scene's own, and K - 1 more around it), one iteration a plain
loop ``for k: image = mi.render(scene, params, sensor=k)`` then one
``dr.backward`` of the summed loss, as a Mitsuba user writes it. The views
of one round share the primal steps (``Solve.render_steps``) and the
adjoint's lines (``Gradients.view_share``); every view's backward pass
runs its own display and its share of the adjoint.

Two loops (``--loop``): ``plain``, that loop, and ``views``, the helper
:func:`~si_mitsuba.transport.gradients.views.render_views` (the same
renders, one derivative pass for the K views: one adjoint solve of the
summed source and one second pass); ``x plain`` is its fwd+bwd time over the
plain loop's at the same K.

Two settings: ``hand``, the previous round's (``--patches`` 4096, 4 adjoint
steps, the plain ``6 x 256^2`` lines a step and 1 render step, all set),
and ``pace``, nothing set (the optimisation pace, design 5.13).
Reported: seconds per optimiser iteration, forward alone and forward with
the backward pass, per K, and their ratio to K = 1 (interleaved rounds, the
best of each: the machines are shared; with ``--clock cpu`` the seconds are
the calling thread's CPU time, Dr.Jit's thread pool emptied so that its
kernels run on that thread: the work, not the wait for a loaded core). With ``--profile``, also each
part of an iteration (fwd+bwd, ``--rounds`` iterations after a warm-up,
mean seconds per iteration): each part's own time, the thread synchronised
(``dr.sync_thread()``) at its entry and exit, the parts it calls left out.

    python benchmarks/bench_views.py [--views 1 4 8] [--res 64] [--patches 4096] [--settings hand pace]
        [--loop plain views]
        [--profile] [--clock wall|cpu] [--tiny]
"""

from __future__ import annotations

import argparse
import re
import time
from contextlib import contextmanager
from pathlib import Path

import drjit as dr
import mitsuba as mi

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba.study.scaffold import load_integrator
from si_mitsuba.study.timing import interleaved
from si_mitsuba.transport.gradients.views import render_views

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
KEY = "red.reflectance.value"


def scene_with_views(views: int, res: int):
    """The Cornell box with ``views`` sensors: its own, then copies moved around it."""
    text = SCENE.read_text()
    block = re.search(r"<sensor .*?</sensor>", text, re.S).group(0)
    extra = [
        block.replace(
            'origin="0, 0, 3.90"', f'origin="{0.3 * ((k % 3) - 1):.2f}, {0.2 * ((k // 3) % 3 - 1):.2f}, 3.90"'
        )
        for k in range(1, views)
    ]
    probe = SCENE.with_name(f".views_{views}.xml")
    probe.write_text(text.replace(block, "\n".join([block, *extra])))
    try:
        return mi.load_file(str(probe), resx=res, resy=res, spp=1)
    finally:
        probe.unlink()


def iteration(scene, params, integrator, views: int, backward: bool, loop: str = "plain"):
    def run():
        loss = 0
        if loop == "views":  # the helper: one derivative pass for the K views
            images = render_views(scene, params, sensors=range(views), integrator=integrator, spp=1)
        else:
            images = [mi.render(scene, params, integrator=integrator, sensor=k, spp=1) for k in range(views)]
        for image in images:
            loss = loss + dr.mean(image, axis=None)
        if backward:
            dr.backward(loss)
        # an optimiser's update: new parameters each iteration
        params[KEY] = dr.detach(params[KEY]) * 0.999 + 0.0005
        dr.enable_grad(params[KEY])
        params.update()
        return dr.grad(params[KEY]) if backward else loss

    return run


LOOPS = {"plain": "a loop of mi.render", "views": "render_views (one derivative pass for the K views)"}

CLOCK = [time.perf_counter]  # the clock of every reading (--clock)

PARTS = {
    # (module, class, method): the part's name
    ("si_mitsuba.transport.solve", "Solve", "step"): "primal steps",
    ("si_mitsuba.transport.solve", "Solve", "follow_changes"): "material refresh",
    ("si_mitsuba.plugins.stochastic_iteration", "StochasticIterationIntegrator", "_image"): "display forward",
    ("si_mitsuba.transport.gradients.adjoint", "Gradients", "backward"): "display backward",
    ("si_mitsuba.transport.gradients.adjoint", "Gradients", "backward_views"): "display backward",
    ("si_mitsuba.transport.gradients.adjoint", "Gradients", "_materials"): "materials (AD)",
    ("si_mitsuba.transport.gradients.adjoint", "Gradients", "chain_mean"): "gradient chain",
    ("si_mitsuba.transport.gradients.adjoint", "LinearIteration", "solve"): "adjoint solve",
    ("si_mitsuba.transport.gradients.adjoint", "Gradients", "_weight"): "weight w",
    ("si_mitsuba.transport.gradients.adjoint", "Gradients", "backward_source"): "second pass",
}


@contextmanager
def profiled(totals: dict):
    """Each method of :data:`PARTS` timed into ``totals[name]`` (its own
    seconds: the thread synchronised at entry and exit, its callees' time
    left out) while the context is open."""
    import importlib
    import sys

    stack, saved = [], []

    def wrap(name, fn):
        def timed_part(*args, **kwargs):
            dr.sync_thread()
            t0 = CLOCK[0]()
            stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                dr.sync_thread()
                spent = CLOCK[0]() - t0
                inner = stack.pop()
                totals[name] = totals.get(name, 0.0) + spent - inner
                if stack:
                    stack[-1] += spent

        return timed_part

    for (module, cls, method), name in PARTS.items():
        mod = sys.modules.get(module) or importlib.import_module(module)
        owner = getattr(mod, cls)
        saved.append((owner, method, owner.__dict__[method]))
        setattr(owner, method, wrap(name, owner.__dict__[method]))
    try:
        yield totals
    finally:
        for owner, method, fn in saved:
            setattr(owner, method, fn)


def profile(fns: dict, settings, views, rounds: int) -> None:
    """Print each part's seconds per iteration (fwd+bwd) per setting and K."""
    table = {}
    for name in settings:
        for K in views:
            run = fns[(name, K, True)]
            run()  # warm-up (the JIT compilation)
            totals = {}
            dr.sync_thread()
            t0 = CLOCK[0]()
            with profiled(totals):
                for _ in range(rounds):
                    run()
            dr.sync_thread()
            totals["whole iteration"] = CLOCK[0]() - t0
            table[(name, K)] = {k: v / rounds for k, v in totals.items()}
    parts = [*dict.fromkeys(PARTS.values()), "whole iteration"]
    for name in settings:
        print(f"profile, {name}: seconds per iteration (fwd+bwd), each part's own")
        print(f"{'part':>18} " + " ".join(f"{'K=' + str(K):>8}" for K in views))
        for part in parts:
            print(f"{part:>18} " + " ".join(f"{table[(name, K)].get(part, 0.0):>8.4f}" for K in views))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--patches", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--settings", nargs="+", default=["hand", "pace"], choices=["hand", "pace"])
    ap.add_argument(
        "--loop",
        nargs="+",
        default=["plain", "views"],
        choices=["plain", "views"],
        help="plain: a loop of mi.render; views: render_views (one derivative pass for the K views)",
    )
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall", help="wall time, or the thread's CPU time")
    ap.add_argument("--profile", action="store_true", help="also time each part of an iteration")
    ap.add_argument("--tiny", action="store_true", help="K = 1 and 2 at 8 px (the test suite's run)")
    args = ap.parse_args()
    if args.tiny:
        args.views, args.res, args.patches, args.rounds = [1, 2], 8, 128, 1
    if args.clock == "cpu":
        dr.set_thread_count(0)  # the kernels on the calling thread, so that its CPU time counts them
        CLOCK[0] = time.thread_time

    chosen = {
        "hand": {"patches": args.patches, "adjoint_steps": 4, "line_budget": 6 * 256**2, "render_steps": 1},
        "pace": {"patches": args.patches} if args.tiny else {},
    }
    runs = [f"{name}/{loop}" for name in args.settings for loop in args.loop]
    fns = {}
    for K in args.views:
        scene = scene_with_views(K, args.res)
        params = mi.traverse(scene)
        dr.enable_grad(params[KEY])
        params.update()
        for run in runs:
            name, loop = run.split("/")
            for backward in (False, True):
                integrator = load_integrator(**chosen[name])
                fns[(run, K, backward)] = iteration(scene, params, integrator, K, backward, loop)
    if args.profile:
        profile(fns, runs, args.views, args.rounds)
    t = interleaved(fns, rounds=args.rounds, reduce=min, clock=CLOCK[0])
    for run in runs:
        name, loop = run.split("/")
        base = {b: t[(run, args.views[0], b)] for b in (False, True)}
        print(f"{run}: {chosen[name] or 'nothing set'}, {LOOPS[loop]}")
        print(f"{'views':>5} {'forward s':>10} {'x K=1':>6} {'fwd+bwd s':>10} {'x K=1':>6} {'x plain':>8}")
        for K in args.views:
            f, b = t[(run, K, False)], t[(run, K, True)]
            plain = t.get((f"{name}/plain", K, True))
            versus = f"{b / plain:>8.2f}" if plain else f"{'':>8}"
            print(f"{K:>5} {f:>10.3f} {f / base[False]:>6.2f} {b:>10.3f} {b / base[True]:>6.2f} {versus}")


if __name__ == "__main__":
    main()
