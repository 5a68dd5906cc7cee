"""The display study's equal-time arithmetic (experiments/display.py) on
curves whose answers are known: the lower envelope, the crossing below
path, and the aims' verdicts."""

import math

import pytest

from experiments import display

# path: error 0.1 at 1 s falling as 1 / sqrt(t) (a power law is a line log-log, so
# the study's log-log interpolation is exact on it)
PATH = {"median_seconds": [1.0, 4.0, 16.0, 64.0], "median_error": [0.1, 0.05, 0.025, 0.0125]}


def rows(points, d="nee"):
    return [{"display": d, "seconds": t, "error": e} for t, e in points]


def test_envelope_is_the_least_error_reached_by_that_time():
    r = rows([(1.0, 0.2), (2.0, 0.05), (3.0, 0.08)]) + rows([(0.5, 0.001)], "patch")
    assert math.isnan(display.envelope_at(0.9, r))
    assert display.envelope_at(1.5, r) == 0.2
    assert display.envelope_at(2.5, r) == 0.05
    assert display.envelope_at(10.0, r) == 0.05  # a later, worse point does not raise it


def test_crossing_is_where_the_envelope_stays_below_path():
    # path at 2 s: 0.1 / sqrt 2 = 0.0707; at 4 s 0.05; at 9 s 0.0333
    r = rows([(2.0, 0.09), (4.0, 0.04), (9.0, 0.03)])
    c = display.crossing(r, PATH)
    assert c["crossing_seconds"] == 4.0
    assert c["best_error"] == 0.03 and c["best_seconds"] == 9.0
    assert c["path_at_best"] == pytest.approx(0.1 / 3)
    # below path at 2 s (0.06 < 0.0707), but path falls below the envelope by 16 s: no crossing
    assert display.crossing(rows([(2.0, 0.06), (16.0, 0.07)]), PATH)["crossing_seconds"] is None


def test_aims_are_judged_against_path_at_the_same_time():
    runs = {
        "si_cornell_box": {"rows": rows([(1.5, 0.07), (4.0, 0.06), (50.0, 0.006)])},
        "si_closed_room": {"rows": rows([(1.0, 0.02)])},
    }
    curves = {"cornell_box": PATH, "closed_room": PATH}
    got = {(r[0], r[1]): r for r in display.aim_rows(runs, curves, full=True)}
    # 2 s: 0.07 > 0.059
    assert got[("cornell_box", "2")][3] == "0.0700" and got[("cornell_box", "2")][-1] == "missed"
    # 5 s: 0.06 against path's 0.1 / sqrt 5 = 0.0447 (ratio 1.34); below path only from 50 s on
    assert got[("cornell_box", "5")][5] == f"{0.06 / (0.1 / math.sqrt(5)):.2f}"
    assert got[("cornell_box", "5")][-1] == "missed"
    early = {"si_cornell_box": {"rows": rows([(1.5, 0.05), (4.0, 0.03), (50.0, 0.006)])}}
    (row,) = [r for r in display.aim_rows(early, curves, True) if r[1] == "5"]
    assert row[-1] == "met"  # below path from 4 s on (0.03 < 0.05)
    assert display.aim_rows(early, curves, True)[0][-1] == "met"  # 0.05 by 2 s <= 0.059
    # 60 s: 0.006 against 0.1 / sqrt 60 = 0.0129: ratio 0.46 <= 0.5
    assert got[("cornell_box", "60")][-1] == "met"
    # 30 s: 0.02 against 0.1 / sqrt 30 = 0.0183: ratio 1.10 > 0.25
    assert got[("closed_room", "30")][-1] == "missed"
    quick = display.aim_rows(runs, curves, full=False)
    assert all(r[-1].endswith("(indicative: quick scale)") for r in quick)
    # a time outside path's curve is not judged
    short = {"cornell_box": {"median_seconds": [0.1, 1.0], "median_error": [0.3, 0.1]}}
    (row,) = [r for r in display.aim_rows({"si_cornell_box": runs["si_cornell_box"]}, short, True) if r[1] == "60"]
    assert row[-1] == "out of this run's range: path's curve ends at 1 s"
    assert row[4:6] == ("path's curve ends at 1 s", "none (no value on one side)")
    late = {"si_cornell_box": {"rows": rows([(3.0, 0.05)])}}
    (row,) = [r for r in display.aim_rows(late, curves, True) if r[1] == "2"]  # no point by 2 s
    assert row[3:6] == ("nee's first point at 3 s", "0.0707", "none (no value on one side)")
    assert row[-1] == "out of this run's range: nee's first point at 3 s"


def test_the_sections_tables_and_findings_say_where_path_ends_instead_of_nan(monkeypatch, tmp_path):
    import si_mitsuba.study.runner as runner
    from si_mitsuba.study.report import Figure

    short = {"median_seconds": [0.1, 1.0], "median_error": [0.3, 0.1]}  # path's curve ends at 1 s
    names = [name for name, _, _ in display.QUICK.scenes]
    si = {"rows": [r | {"spp": 4} for d in display.DISPLAYS for r in rows([(0.5, 0.2), (4.0, 0.05)], d)]}
    monkeypatch.setattr(display, "path_baselines", lambda sc, out: ({}, dict.fromkeys(names, short)))
    monkeypatch.setattr(runner, "run_pieces", lambda out, pieces, **kw: {k: si for k in pieces})
    monkeypatch.setattr(display, "_plot", lambda *a: Figure(tmp_path / "f.png", "f"))
    (section,) = display.run(tmp_path, full=False)
    cells = [str(c) for t in section.tables for r in t.rows for c in r]
    cells += [f.measured for f in section.findings] + [t.caption for t in section.tables]
    assert not [c for c in cells if "nan" in c.lower()], cells
    assert "path's curve ends at 1 s" in cells  # the best point (4 s) lies past path's curve
    assert any(f.measured == "best 0.0500 at 4.00 s; path's curve ends at 1 s" for f in section.findings)
    assert not [t.caption for t in section.tables if "Issue" in t.caption or "issue" in t.caption]


def test_balanced_spp_gives_the_display_the_steps_time_as_a_power_of_two():
    # 10 s of steps at 5 ms per spp: 2000 spp, rounded to 2^11 (log2 2000 = 10.97)
    assert display.balanced_spp(10.0, 0.005, 256, 16384) == 2048
    assert display.balanced_spp(10.0, 0.005, 256, 1024) is None  # above the cap
    assert display.balanced_spp(0.5, 0.005, 256, 16384) is None  # 128: not above the fixed spps
    assert display.balanced_spp(0.0, 0.005, 256, 16384) is None
    assert display.balanced_spp(1.0, 0.0, 256, 16384) is None


def test_path_spps_give_a_smaller_film_the_same_samples():
    assert display.path_spps((1, 2, 4), 256 * 256, 256 * 256) == (1, 2, 4)
    # a 64^2 film beside 256^2: 16x the spp, so 4 more doublings
    assert display.path_spps((1, 2, 4), 64 * 64, 256 * 256) == (1, 2, 4, 8, 16, 32, 64)
    assert display.path_spps((1, 2, 4), 100 * 100, 256 * 256) == (1, 2, 4, 8, 16)  # 6.5x: two doublings
