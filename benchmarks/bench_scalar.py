"""Scalar-model throughput: lane-steps per second of :func:`si_mitsuba.scalar.run`
for every generator, and each generator's ratio against pcg32 measured in the
same run (the machines are shared and noisy: only the ratios mean much).

Seeded generators run ``--trials`` lanes side by side; the deterministic
sequences have one stream, so they are compared with a one-lane pcg32 run.
Each configuration is run once to warm the kernel cache, then timed as the
best of ``--repeat`` runs, the configurations interleaved.

    python benchmarks/bench_scalar.py [--steps 1000000] [--trials 256] [--repeat 3] [--tiny]
"""

from __future__ import annotations

import argparse

TINY = {"steps": 1000, "trials": 4, "repeat": 1}  # --tiny: a check that it runs


def _configs(names, trials):
    from si_mitsuba import generators as G

    # (generator, lanes): the deterministic sequences have one stream, compared with one pcg32 lane
    out = [(n, 1 if G.is_deterministic(n) else trials) for n in names]
    return out + [("pcg32", 1)]


def _run(name, a, steps, trials):
    from si_mitsuba import scalar
    from si_mitsuba.study.timing import timed

    steps = min(steps, scalar.sequence_length(name) or steps)
    return steps * trials, timed(lambda: scalar.run(name, a, steps, trials=trials, checkpoints=[steps]))[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10**6, help="steps per trial (default 10^6)")
    ap.add_argument("--trials", type=int, default=256, help="lanes of the seeded generators (default 256)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--a", type=float, default=0.99)
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)

    import si_mitsuba
    from si_mitsuba import generators as G

    print(
        f"scalar model, a = {args.a}, {args.steps} steps per trial (pi_powers: up to its length); "
        f"variant {si_mitsuba.variant}; best of {args.repeat}, configurations interleaved"
    )
    configs = _configs(G.names(), args.trials)
    for name, width in configs:  # warm-up: compile the kernels, fill caches
        _run(name, args.a, 1000, width)
    best = {c: (0, float("inf")) for c in configs}
    for _ in range(args.repeat):  # round robin, so load changes hit all alike
        for c in configs:
            n, sec = _run(c[0], args.a, args.steps, c[1])
            if sec < best[c][1]:
                best[c] = (n, sec)
    rate = {c: n / sec for c, (n, sec) in best.items()}
    print(f"{'generator':<12}{'lanes':>7}{'lane-steps/s':>16}{'seconds':>10}{'vs pcg32':>10}")
    for c in configs:
        ref = rate[("pcg32", c[1])]
        print(f"{c[0]:<12}{c[1]:>7}{rate[c]:>16.4g}{best[c][1]:>10.3f}{rate[c] / ref:>10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
