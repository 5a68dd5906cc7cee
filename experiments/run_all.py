"""The main job: run every study at a quick scale (``--full``: the paper's
scale) and write ``out/report.html`` with every figure and table, opening
with the findings (each claim, what the run measured, the verdict).

Each study module in :data:`STUDIES` exposes ``run(out, full) -> list[Section]``;
``out`` is its own folder under the output folder. A study writes its data
as it goes and resumes from them when run again, so an interrupted main job
loses nothing; ``--fresh`` starts every study from scratch. Saved results
are reused only when they were computed at the same scale and settings, so
``--full`` after a quick run into the same folder recomputes.

A run in which a study raises writes ``out/report.failed.html`` (with the
error, and where the last good report is) and keeps ``out/report.html`` as
it was; the exit status is 1.

``--workers N`` computes the studies' pieces on a local Dask cluster of N
worker processes, ``--scheduler ADDRESS`` on a running one (see
:mod:`si_mitsuba.study.cluster`); the rest of each study runs here.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import platform
import shutil
import sys
import time
import traceback
from pathlib import Path

STUDIES = [
    # (module, folder): added as studies land, in report order
    ("scalar_model", "scalar_model"),
    ("uniformity", "uniformity"),
    ("cornell_box_render", "cornell_box_render"),
    ("display", "display"),
    ("sierpinski", "sierpinski"),
    ("cornell_box", "cornell_box"),
    ("strategies", "strategies"),
    ("stiff_furnace", "stiff_furnace"),
    ("pace", "pace"),
    ("cloud", "cloud"),
    ("inverse", "inverse"),
    ("nondiffuse", "nondiffuse"),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="the paper's scale (hours) instead of the quick one")
    ap.add_argument("--out", type=Path, default=Path("out"), help="output folder (default: out)")
    names = [module for module, _ in STUDIES]
    ap.add_argument("--only", nargs="+", metavar="NAME", help=f"run only these studies: {', '.join(names)}")
    ap.add_argument("--fresh", action="store_true", help="discard saved results and recompute")
    ap.add_argument(
        "--mitsuba-data",
        type=Path,
        metavar="DIR",
        help="the root of Mitsuba's scene collection (mitsuba-renderer/mitsuba-data), for the studies that measure "
        "its scenes (else $MITSUBA_DATA; without either they are skipped, and the report says which)",
    )
    where = ap.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="run the studies' pieces on a local Dask cluster of N single-threaded worker processes",
    )
    where.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the studies' pieces on a running Dask cluster: its address (tcp://host:8786) or scheduler file",
    )
    args = ap.parse_args(argv)
    if args.mitsuba_data is not None:
        if not args.mitsuba_data.is_dir():
            ap.error(f"--mitsuba-data: {args.mitsuba_data} is not a folder")
        os.environ["MITSUBA_DATA"] = str(args.mitsuba_data.resolve())
    if args.workers is not None and args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    unknown = [n for n in args.only or () if n not in names]
    if unknown:  # a typo would otherwise run nothing, or drop the name, and exit 0
        ap.error(f"--only: no study named {', '.join(map(repr, unknown))}; the studies are {', '.join(names)}")

    import drjit as dr
    import mitsuba as mi

    import si_mitsuba
    from si_mitsuba.study.cluster import ClusterError, client_context
    from si_mitsuba.study.report import Section, write_report

    args.out.mkdir(parents=True, exist_ok=True)
    sections: list[Section] = []
    failed = []
    pieces_on = contextlib.ExitStack()  # closed after the studies (a killed run's workers die with it)
    try:
        # a local cluster's scratch space inside --out, beside what it computes
        scratch = {"local_directory": args.out / "dask-scratch-space"} if args.workers else {}
        client = pieces_on.enter_context(client_context(args.workers, args.scheduler, **scratch))
    except ClusterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if client is not None:
        print(
            f"pieces on Dask: {client.scheduler.address}, {len(client.scheduler_info()['workers'])} workers", flush=True
        )
    for module, folder in STUDIES:
        if args.only and module not in args.only:
            continue
        sub = args.out / folder
        if args.fresh and sub.exists():
            shutil.rmtree(sub)
        sub.mkdir(parents=True, exist_ok=True)
        print(f"== {module} ({'full' if args.full else 'quick'} scale) -> {sub}", flush=True)
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(f"experiments.{module}")
            sections += mod.run(sub, full=args.full)
        except Exception:
            failed.append(module)
            tb = traceback.format_exc()
            print(tb, file=sys.stderr)
            sections.append(
                Section(f"{module}: FAILED", "This study raised an error; the report is incomplete.\n\n" + tb)
            )
        print(f"   {module}: {time.perf_counter() - t0:.1f} s", flush=True)
    pieces_on.close()

    meta = (
        f"scale: {'full (paper)' if args.full else 'quick'}; variant {si_mitsuba.variant}; "
        f"mitsuba {mi.__version__}, drjit {dr.__version__}; python {platform.python_version()}; "
        f"{platform.node()}, {time.strftime('%Y-%m-%d %H:%M:%S')}"
    )
    report = write_report(
        args.out / "report.html",
        "si-mitsuba: stochastic iteration and its random numbers",
        sections,
        meta,
        failed=failed,
    )
    print(f"report: {report.resolve()}")
    if failed:
        print(
            f"FAILED studies: {', '.join(failed)}; the last good report, if any, is kept as "
            f"{(args.out / 'report.html').resolve()}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
