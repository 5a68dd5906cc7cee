"""Generator throughput: host values per second (``create(name).uniform``)
and Dr.Jit lanes values per second (a symbolic loop summing ``next_float64``
per lane, refills included), each as a ratio against numpy's MT19937
(``np.random.Generator(np.random.MT19937(1)).random``) measured in the same
run; the machines are shared and noisy, so only the ratios mean much. Every
figure is the best of ``--repeat`` runs after one warm-up (kernel compilation
and the pi_powers disk cache are not timed). ``--pi`` also times the exact
pi_powers computation for 10^3 and 10^4 values (``--pi-max``: and for its
MAX, minutes), without the cache; the pi_powers row itself reads the cache.
mt19937 and truerandom lanes are bound by the host (their refills); the
in-register generators are not.

    python benchmarks/bench_generators.py [--n 1000000] [--width 16384] [--steps 256] [--repeat 3] [--pi] [--pi-max]
    python benchmarks/bench_generators.py --tiny   # 1000 values, 64 lanes x 16 steps: a check that it runs
"""

from __future__ import annotations

import argparse

import drjit as dr
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant)
from si_mitsuba import generators as G
from si_mitsuba.generators._jit import backend
from si_mitsuba.study.timing import best, timed

TINY = {"n": 1000, "width": 64, "steps": 16, "repeat": 1}  # --tiny: a check that it runs


@dr.syntax
def draw(lanes, steps):
    """Sum of ``steps`` values per lane, drawn in one symbolic loop."""
    m = backend()
    i = m.UInt32(0)  # steps taken
    acc = m.Float64(0)  # per-lane sum, so every draw is used
    while i < steps:
        acc += lanes.next_float64()
        i += 1
    return acc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10**6, help="host values per timing (default 10^6)")
    ap.add_argument("--width", type=int, default=1 << 14, help="lanes (default 16384)")
    ap.add_argument("--steps", type=int, default=256, help="values per lane per timing (default 256)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--pi", action="store_true", help="time the exact pi_powers computation (10^3, 10^4)")
    ap.add_argument("--pi-max", action="store_true", help="with --pi: also for PI_POWERS_MAX (minutes)")
    ap.add_argument("--tiny", action="store_true", help="a tiny scale, seconds (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        vars(args).update(TINY)

    m = backend()
    n, W, S = args.n, args.width, args.steps
    numpy_mt = np.random.Generator(np.random.MT19937(1))
    t_np = best(lambda: numpy_mt.random(n), args.repeat, warm=True)
    base = n / t_np
    print(
        f"numpy MT19937 .random: {base / 1e6:.1f} M values/s (host, n = {n}); "
        f"lanes: {W} lanes x {S} steps; {dr.__name__} backend {m.__name__}"
    )
    print(f"{'generator':<12}{'host Mval/s':>12}{'host ratio':>12}{'lanes Mval/s':>14}{'lanes ratio':>13}")
    for name in G.names():
        host_n = min(n, G.PI_POWERS_MAX) if name == "pi_powers" else n
        t_host = best(lambda: G.create(name, 1).uniform(host_n), args.repeat, warm=True)
        host_rate = host_n / t_host
        seeds = [0] * W if G.is_deterministic(name) else list(range(1, W + 1))
        lanes = G.lanes(name, seeds, block=S)
        steps = m.UInt32(S)

        def run_lanes():
            nonlocal lanes
            if lanes.capacity < S:
                if name == "pi_powers":  # one finite stream: start it again
                    lanes = G.lanes(name, seeds, block=S)
                else:
                    lanes.refill()
            return draw(lanes, steps), lanes

        lanes_rate = W * S / best(run_lanes, args.repeat, warm=True)
        print(
            f"{name:<12}{host_rate / 1e6:>12.2f}{host_rate / base:>12.3f}"
            f"{lanes_rate / 1e6:>14.1f}{lanes_rate / base:>13.3f}"
        )

    if args.pi:
        from si_mitsuba.generators.powers_of_pi import compute_pi_powers

        sizes = [10**3, 10**4] + ([G.PI_POWERS_MAX] if args.pi_max else [])
        for size in sizes:
            seconds = timed(lambda n=size: compute_pi_powers(n))[1]
            print(f"pi_powers exact, {size} values (no cache): {seconds:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
