"""The strategies study (experiments/strategies.py) at a tiny scale: it
writes its pieces and figures, reuses them when run again, and its numbers
are real: finite errors against the patch solve, and the shooting curve
converging toward that solution."""

import math
from pathlib import Path

import numpy as np
import pytest

import si_mitsuba  # noqa: F401
from experiments import strategies
from experiments.run_all import STUDIES
from si_mitsuba.study.scaffold import seeded

TINY = dict(
    lines=16,
    patches=256,
    steps=240,
    seeds=1,
    res=16,
    display_spp=2,
    solve_rays=1024,
    generators=("pcg32", "rand", "halton"),
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("strategies")
    sections = strategies.study(out, TINY, progress=False)
    return out, sections


def test_writes_pieces_figures_and_reuses_them(tiny_run):
    out, sections = tiny_run
    curves = sorted(p.name for p in (out / "curves").glob("*.json"))
    assert curves == sorted(
        f"{s}_{g}_s{1 if seeded(g) else 0}.json" for s in strategies.STRATEGIES for g in TINY["generators"]
    )
    assert not list((out / "curves").glob("*.state.npz"))  # checkpoints removed when done
    # Fig. 8 (shooting, rand after 100 steps; pcg32 at the end) and the two-panel figure
    for name in ("fig8_shooting_rand_100.png", "fig8_shooting_pcg32_240.png", "strategies_error.png", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    for f in sections[0].figures:
        assert Path(f.path).is_file() and f.caption
    stamps = {p: p.stat().st_mtime_ns for p in (out / "curves").glob("*.json")}
    again = strategies.study(out, TINY, progress=False)
    assert {p: p.stat().st_mtime_ns for p in (out / "curves").glob("*.json")} == stamps
    np.testing.assert_equal(again[0].tables[0].rows, sections[0].tables[0].rows)  # nan == nan here


def test_errors_finite_and_shooting_converges(tiny_run):
    out, sections = tiny_run
    rows = {(r[0], r[1]): r for r in sections[0].tables[0].rows}
    assert set(rows) == {(s, g) for s in strategies.STRATEGIES for g in TINY["generators"]}
    for key, r in rows.items():
        assert all(math.isfinite(x) for x in r[3:8] + r[9:11]), key
        assert 0.0 < r[3] < 1.0, key
    from si_mitsuba.study.output import read_json

    rec = read_json(out / "curves" / "shooting_pcg32_s1.json")
    err = np.array([x["patch_error"] for x in rec["records"]])
    assert rec["at"][0] == 1 and rec["at"][-1] == TINY["steps"]
    # L_1 = Le + T* Le misses most of the indirect light; 240 steps of the
    # mean must have removed at least half of that error (measured: about 60 %).
    assert err[-1] < 0.5 * err[0], err
    # and what is left is the run's own noise, not a bias (the study's rule)
    assert rows[("shooting", "pcg32")][-1] == "variance", rows[("shooting", "pcg32")]


def test_bad_scale_names_the_entry(tmp_path):
    with pytest.raises(strategies.StrategiesStudyError, match="'steps'"):
        strategies.study(tmp_path, dict(TINY, steps=10), progress=False)
    with pytest.raises(strategies.StrategiesStudyError, match="'generators'"):
        strategies.study(tmp_path, dict(TINY, generators=("nope",)), progress=False)


def test_registered_in_main_job():
    assert ("strategies", "strategies") in STUDIES
    assert STUDIES.index(("strategies", "strategies")) == STUDIES.index(("cornell_box", "cornell_box")) + 1


def test_findings_come_from_the_run(tiny_run):
    out, sections = tiny_run
    (finding,) = sections[0].findings
    rows = {(r[0], r[1]): r for r in sections[0].tables[0].rows}
    assert finding.verdict in ("confirmed", "partly", "not confirmed")
    assert f"halton {rows[('shooting', 'halton')][3]:.1%}" in finding.measured
    assert f"pcg32 {rows[('shooting', 'pcg32')][3]:.1%}" in finding.measured
    assert "issue" not in sections[0].title
