"""The pace study (experiments/pace.py) end to end at a tiny scale on its
Cornell box, which has a lamp: the rule's row with the defaults (the first
shot of area lights on) and the old defaults' row (the lines alone) both
run, and every error is a finite per-patch error of a converging solve."""

from __future__ import annotations

import json

import numpy as np

from experiments import pace


def test_the_pace_study_runs_every_row_on_a_scene_with_a_lamp(tmp_path, monkeypatch):
    tiny = pace.PaceScale(patches=128, seconds=0.4, fractions=(0.5, 1.0), seeds=1, solve_rays=256)
    monkeypatch.setattr(pace, "QUICK", tiny)
    (section,) = pace.run(tmp_path, full=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    rows = summary["rows"]
    labels = [r[2] for r in rows]
    assert labels.count("rule") == 1 and labels.count("rule, old defaults") == 1
    assert len(rows) == len(pace.FACTORS) + 2
    errors = np.array([r[5:] for r in rows], float)
    # a per-patch relative L1 of a few steps at 128 patches: finite, positive, below 100 %
    assert np.isfinite(errors).all() and (errors > 0).all() and (errors < 1).all()
    assert np.isfinite(summary["ratio"]) and summary["ratio"] > 0
    assert (tmp_path / "pace_grid.png").stat().st_size > 0
