"""Scalar-model throughput: lane-steps per second of :func:`si_mitsuba.scalar.run`
for every generator, and each generator's ratio against pcg32 measured in the
same run (the machines are shared and noisy: only the ratios mean much).

Seeded generators run ``--trials`` lanes side by side; the deterministic
sequences have one stream, so they are compared with a one-lane pcg32 run.
Each configuration is run once to warm the kernel cache, then timed as the
best of ``--repeat`` runs.

    python benchmarks/bench_scalar.py [--steps 1000000] [--trials 256] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time


def _timed(name, a, steps, trials, repeat):
    from si_mitsuba import scalar

    steps = min(steps, scalar.sequence_length(name) or steps)
    scalar.run(name, a, min(steps, 1000), trials=trials, checkpoints=[min(steps, 1000)])  # compile, fill caches
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        scalar.run(name, a, steps, trials=trials, checkpoints=[steps])
        best = min(best, time.perf_counter() - t0)
    return steps * trials / best, best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10 ** 6, help="steps per trial (default 10^6)")
    ap.add_argument("--trials", type=int, default=256, help="lanes of the seeded generators (default 256)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--a", type=float, default=0.99)
    args = ap.parse_args(argv)

    import si_mitsuba
    from si_mitsuba import generators as G

    print(f"scalar model, a = {args.a}, {args.steps} steps; variant {si_mitsuba.variant}")
    base = {}
    for width in (args.trials, 1):
        base[width] = _timed("pcg32", args.a, args.steps, width, args.repeat)[0]
    print(f"{'generator':<12}{'lanes':>7}{'lane-steps/s':>16}{'seconds':>10}{'vs pcg32':>10}")
    for name in G.names():
        width = 1 if G.is_deterministic(name) else args.trials
        rate, sec = _timed(name, args.a, args.steps, width, args.repeat)
        print(f"{name:<12}{width:>7}{rate:>16.4g}{sec:>10.3f}{rate / base[width]:>10.3f}", flush=True)
    print(f"(pcg32 reference: {base[args.trials]:.4g} lane-steps/s at {args.trials} lanes, "
          f"{base[1]:.4g} at 1 lane)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
