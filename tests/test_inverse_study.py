"""The inverse-rendering study (experiments/inverse.py) at a tiny scale: it
writes its pieces, figure and summary, its table and findings, and reuses
its pieces when run again."""

import math
from pathlib import Path

import numpy as np
import pytest

import si_mitsuba  # noqa: F401
from experiments import inverse
from experiments.run_all import STUDIES

TINY = dict(
    res=16, spp=2, iterations=6, lr=0.05, lr_decay=0.5, target_spp=16, patches=(128,), lines=16, adjoint_steps=2
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("inverse")
    return out, inverse.study(out, TINY, progress=False)


def test_writes_pieces_figure_table_and_findings(tiny_run):
    out, sections = tiny_run
    pieces = sorted(p.name for p in (out / "pieces").glob("*.json"))
    assert pieces == sorted(["target.json", "prb.json", "si_p128.json", "si_p128_nogather.json"])
    for name in ("inverse_error.png", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    (section,) = sections
    assert section.figures and all(Path(f.path).is_file() and f.caption for f in section.figures)
    rows = section.tables[0].rows
    labels = [r[0] for r in rows]
    assert len(rows) == 3 and labels[0] == "prb" and labels[1].startswith("SI ") and labels[2].endswith("patch display")
    for r in rows:
        assert r[1] > 0 and r[2] > 0 and 0 <= r[7] < 1 and math.isfinite(r[9]), r
    claims = [f.claim for f in section.findings]
    assert claims[0] == "Stochastic iteration's gradients recover the Cornell box's reflectances faster than prb"
    assert all(f.measured and f.verdict for f in section.findings)


def test_the_runs_move_toward_the_truth(tiny_run):
    out, _ = tiny_run
    from si_mitsuba.study.output import read_json

    for name in ("prb", "si_p128"):
        run = read_json(out / "pieces" / f"{name}.json")
        assert len(run["param_error"]) == TINY["iterations"] and len(run["step_seconds"]) == TINY["iterations"]
        # From grey 0.5 the error is 0.77 (the first entry is after one step); Adam moves each number by
        # about lr per step along its gradient's sign, which at grey is far from ambiguous for most of them.
        assert run["param_error"][-1] < run["param_error"][0] < 0.77, run["param_error"]


def test_pieces_are_reused(tiny_run):
    out, sections = tiny_run
    stamps = {p: p.stat().st_mtime_ns for p in (out / "pieces").glob("*.json")}
    again = inverse.study(out, TINY, progress=False)
    assert {p: p.stat().st_mtime_ns for p in (out / "pieces").glob("*.json")} == stamps
    np.testing.assert_equal(again[0].tables[0].rows, sections[0].tables[0].rows)


def test_time_to_threshold():
    run = {"step_seconds": [5.0, 1.0, 1.0, 1.0, 1.0], "param_error": [0.5, 0.01, 0.03, 0.01, 0.015]}
    assert inverse.time_to(0.02, run) == (3.0, 4)  # below from step 4 on
    assert inverse.time_to(0.02, run, first=True) == (8.0, 4)
    assert inverse.time_to(0.02, run, stay=False) == (1.0, 2)  # its first touch
    t, n = inverse.time_to(0.001, run)
    assert math.isnan(t) and n is None
    t, n = inverse.time_to(0.02, {"step_seconds": [1.0, 1.0], "param_error": [0.01, 0.03]})
    assert math.isnan(t) and n is None  # touched, then left


def test_listed_after_cloud():
    names = [m for m, _ in STUDIES]
    assert names.index("inverse") == names.index("cloud") + 1
