"""A projection of the --full main job's pieces on W Dask workers, from the
pieces' measured costs at the quick scale.

Input: an output folder of a quick run with ``--workers`` (each piece's JSON
then records ``piece_seconds``, its wall time on a single-threaded worker)
and a JSON of seconds per step at both scales (``--step-costs``, keys
``<study>_<setting>_<quick|full>``, as one Dr.Jit thread measures them).

The model: a full piece costs its quick kind's mean ``piece_seconds`` times
the steps ratio times the per-step cost ratio of its study (the measured
per-checkpoint work, e.g. the display renders, is assumed to scale alike);
each kind has the full scale's number of seeds; the pieces are placed
longest first on the least loaded of W workers (LPT, within 4/3 of the
optimum). The work of the client (references, figures) is not included.

Usage::

    python benchmarks/bench_cluster_projection.py OUT --step-costs costs.json --workers 64
    python benchmarks/bench_cluster_projection.py --tiny   # a made-up input of one piece per kind (a check)
"""

from __future__ import annotations

import argparse
import heapq
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _kinds(folder: Path, kind_of) -> dict:
    costs: dict = {}
    for f in sorted(folder.glob("*.json")):
        r = json.loads(f.read_text())
        if r.get("piece_seconds") is None:
            raise SystemExit(f"{f}: no piece_seconds (run the quick study with --workers)")
        costs.setdefault(kind_of(r), []).append(r["piece_seconds"])
    return {k: sum(v) / len(v) for k, v in costs.items()}


def _steps(gen: str, setting: str, steps: int) -> int:
    """The Cornell box piece's steps: pi_powers's are capped by its exact stream."""
    from experiments import cornell_box as cb
    from si_mitsuba.generators import PI_POWERS_MAX
    from si_mitsuba.transport.operators.build import values_per_step
    from si_mitsuba.transport.settings import IntegratorSettings

    if gen != "pi_powers":
        return steps
    vps = values_per_step(IntegratorSettings().replace(**cb.SETTINGS[setting]))  # (the first shot's seed too)
    return min(steps, PI_POWERS_MAX // vps - 2)


def project(out: Path, step: dict) -> list[tuple[str, float]]:
    from experiments import cornell_box as cb
    from experiments import stiff_furnace as sf
    from experiments import strategies as st
    from si_mitsuba.study.scaffold import seeds

    pieces = []
    q, f = cb.scale(False), cb.scale(True)
    if (out / "cornell_box" / "curves").is_dir():
        kinds = _kinds(out / "cornell_box" / "curves", lambda r: (r["setting"], r["generator"]))
        for (setting, gen), sec in kinds.items():
            ratio = step[f"cornell_{setting}_full"] / step[f"cornell_{setting}_quick"]
            steps = _steps(gen, setting, f.steps) / _steps(gen, setting, q.steps)
            n = len(seeds(gen, f.seeds))
            pieces += [(f"cornell {setting} {gen}", sec * steps * ratio)] * n
    q, f = st.scale(False), st.scale(True)
    if (out / "strategies" / "curves").is_dir():
        ratio = step["cornell_defaults_full"] / step["cornell_defaults_quick"]  # the same lines and patches
        kinds = _kinds(out / "strategies" / "curves", lambda r: (r["strategy"], r["generator"]))
        for (strategy, gen), sec in kinds.items():
            n = len(seeds(gen, f.seeds))
            pieces += [(f"strategies {strategy} {gen}", sec * f.steps / q.steps * ratio)] * n
    q, f = sf.scale(False), sf.scale(True)
    if (out / "stiff_furnace" / "curves").is_dir():
        ratio = step["furnace_defaults_full"] / step["furnace_defaults_quick"]
        kinds = _kinds(out / "stiff_furnace" / "curves", lambda r: (r["rho"], json.dumps(r["options"], sort_keys=True)))
        for (rho, opts), sec in kinds.items():
            pieces += [(f"furnace {rho} {opts}", sec * f.steps / q.steps * ratio)] * f.seeds
    return pieces


def makespan(costs: list[float], workers: int) -> float:
    load = [0.0] * workers
    heapq.heapify(load)
    for c in sorted(costs, reverse=True):
        heapq.heappush(load, heapq.heappop(load) + c)
    return max(load)


def tiny_input(folder: Path) -> tuple[Path, dict]:
    """A made-up quick run (one piece of each kind, a second each) and
    step costs (twice as much a full step), to check the projection runs."""
    from experiments import cornell_box as cb

    pieces = {
        "cornell_box": [{"setting": s, "generator": g} for s in cb.SETTINGS for g in ("rand", "pi_powers")],
        "strategies": [{"strategy": s, "generator": "rand"} for s in ("directions", "shooting")],
        "stiff_furnace": [{"rho": 0.9, "options": {}}],
    }
    for study, records in pieces.items():
        (folder / study / "curves").mkdir(parents=True)
        for i, r in enumerate(records):
            (folder / study / "curves" / f"{i}.json").write_text(json.dumps({**r, "piece_seconds": 1.0}))
    names = [f"cornell_{s}" for s in cb.SETTINGS] + ["furnace_defaults"]
    return folder, {f"{n}_{scale}": cost for n in names for scale, cost in (("quick", 1.0), ("full", 2.0))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, nargs="?")
    ap.add_argument("--step-costs", type=Path)
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2, 64])
    ap.add_argument("--tiny", action="store_true", help="project a made-up input instead (a check that it runs)")
    args = ap.parse_args(argv)
    if args.tiny:
        with tempfile.TemporaryDirectory() as tmp:
            pieces = project(*tiny_input(Path(tmp)))
    elif args.out is None or args.step_costs is None:
        ap.error("OUT and --step-costs are needed (or --tiny)")
    else:
        pieces = project(args.out, json.loads(args.step_costs.read_text()))
    costs = [c for _, c in pieces]
    print(
        f"{len(pieces)} full-scale pieces, {sum(costs) / 3600:.1f} h of one core in all, "
        f"the longest {max(costs) / 3600:.2f} h ({max(pieces, key=lambda p: p[1])[0]})"
    )
    for w in args.workers:
        print(f"  {w:4d} workers: {makespan(costs, w) / 3600:7.2f} h")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
