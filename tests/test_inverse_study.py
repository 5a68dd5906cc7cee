"""The inverse-rendering study (experiments/inverse.py) at a tiny scale, every
case (the walls' colours from one and two views, the back wall's texture from
two, the lamp from the floor by a surface objective): it writes its pieces,
figures and summary, its tables and findings, and reuses its pieces when run
again."""

import math
from pathlib import Path

import numpy as np
import pytest

import si_mitsuba  # noqa: F401
from experiments import inverse
from experiments.run_all import STUDIES

TINY = dict(
    res=16,
    spp=2,
    iterations=6,
    lr=0.05,
    lr_decay=0.5,
    target_spp=16,
    patches=(128,),
    lines=16,
    adjoint_steps=2,
    texture_iterations=6,
    texture_lr_decay=0.5,
    texture_patches=(128,),
    texture_render_steps=4,
    texture_adjoint_steps=2,
    view_counts=(1, 2),
    texture_views=2,
    surface_iterations=4,
    surface_patches=64,
    surface_lines=16,
    surface_render_steps=2,
    surface_adjoint_steps=2,
    surface_reference_steps=20,
    surface_res=8,
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("inverse")
    return out, inverse.study(out, TINY, progress=False)


def test_writes_pieces_figure_table_and_findings(tiny_run):
    out, sections = tiny_run
    pieces = sorted(p.name for p in (out / "pieces").glob("*.json"))
    walls = ["target.json", "prb.json", "si_p128.json", "si_p128_nogather.json", "si_pace.json"]
    views = ["views2_target.json", "views2_prb.json", "views2_si_p128.json", "views2_si_pace.json"]
    texture = ["texture_target.json", "texture_prb.json", "texture_si_p128.json"]
    surface = ["surface_target.json", "surface_prb.json", "surface_si_p64.json"]
    assert pieces == sorted(walls + views + texture + surface)
    for name in (
        "inverse_error.png",
        "inverse_views2_error.png",
        "inverse_texture_error.png",
        "inverse_surface_error.png",
        "summary.json",
    ):
        assert (out / name).stat().st_size > 0, name
    assert [s.title for s in sections] == [
        "Inverse rendering: the Cornell box's reflectances, stochastic iteration against prb",
        "Inverse rendering: the Cornell box's reflectances from 2 views, stochastic iteration against prb",
        "Inverse rendering: the back wall's 4x4 texture from 2 views, stochastic iteration against prb",
        "Inverse rendering: the lamp's radiance from the floor (a surface objective), stochastic iteration against prb",
    ]
    for extra, count in (sections[1], 3), (sections[3], 2):  # the views' case also at the pace
        rows = extra.tables[0].rows
        assert [r[0] for r in rows][0] == "prb" and len(rows) == count, rows
        for r in rows:
            assert r[1] > 0 and r[2] > 0 and 0 <= r[7] < 1 and math.isfinite(r[9]), r
        assert extra.findings[0].measured and extra.findings[0].verdict
    assert "from 2 views" in sections[1].text and "orthographic" in sections[3].text
    section, _, texture, _ = sections
    assert section.figures and all(Path(f.path).is_file() and f.caption for f in section.figures)
    rows = section.tables[0].rows
    labels = [r[0] for r in rows]
    assert len(rows) == 4 and labels[0] == "prb" and labels[1].startswith("SI ") and labels[2].endswith("patch display")
    assert labels[3] == "SI pace (1090 patches)"  # 16 x 16 px: the pace's floor of 1024 patches
    for r in rows:
        assert r[1] > 0 and r[2] > 0 and 0 <= r[7] < 1 and math.isfinite(r[9]), r
    claims = [f.claim for f in section.findings]
    assert claims[0] == "Stochastic iteration's gradients recover the Cornell box's reflectances faster than prb"
    assert all(f.measured and f.verdict for f in section.findings)

    # The second case: prb and one SI run (no patch-display run), its own claim.
    assert texture.figures and all(Path(f.path).is_file() and f.caption for f in texture.figures)
    rows = texture.tables[0].rows
    assert [r[0] for r in rows] == ["prb", "SI 162 patches"]
    for r in rows:
        assert r[1] > 0 and r[2] > 0 and 0 <= r[7] < 1 and math.isfinite(r[9]), r
    assert [f.claim for f in texture.findings] == [
        "Stochastic iteration's gradients recover the back wall's 4x4 texture from 2 views faster than prb"
    ]
    assert texture.findings[0].measured and texture.findings[0].verdict
    assert "every patch lies inside one texel" in texture.text


def test_the_runs_move_toward_the_truth(tiny_run):
    out, _ = tiny_run
    from si_mitsuba.study.output import read_json

    for name in ("prb", "si_p128", "si_pace"):
        run = read_json(out / "pieces" / f"{name}.json")
        assert len(run["param_error"]) == TINY["iterations"] and len(run["step_seconds"]) == TINY["iterations"]
        # From grey 0.5 the error is 0.77 (the first entry is after one step); Adam moves each number by
        # about lr per step along its gradient's sign, which at grey is far from ambiguous for most of them.
        assert run["param_error"][-1] < run["param_error"][0] < 0.77, run["param_error"]


def test_the_texture_runs_move_toward_the_truth(tiny_run):
    out, _ = tiny_run
    from si_mitsuba.study.output import read_json

    target = read_json(out / "pieces" / "texture_target.json")
    np.testing.assert_allclose(target["truth"], inverse.TEXTURE.ravel(), rtol=1e-6)
    start = np.abs(inverse.START - inverse.TEXTURE).sum() / inverse.TEXTURE.sum()  # 0.336
    for name in ("texture_prb", "texture_si_p128"):
        run = read_json(out / "pieces" / f"{name}.json")
        assert len(run["param_error"]) == TINY["texture_iterations"], name
        assert len(run["final"]) == 48, name
        # Every texel is seen by the camera (the boxes are left out), so each of the 48 numbers has a
        # gradient of a clear sign at grey, and Adam's first steps move them toward the texture.
        assert run["param_error"][-1] < run["param_error"][0] < start, (name, run["param_error"])
    # 128 patches: the back wall's triangles cut 4 x 4, on the texel grid.
    assert read_json(out / "pieces" / "texture_si_p128.json")["back_cells"] == 4


def test_textured_scene():
    import mitsuba as mi

    scene = inverse.textured_scene(8)
    params = mi.traverse(scene)
    (key,) = inverse.cases(inverse.scale(False))[-2].keys
    np.testing.assert_array_equal(np.asarray(params[key]), inverse.TEXTURE)
    assert len(np.unique(inverse.TEXTURE.reshape(-1, 3), axis=0)) == 16
    assert 0.2 <= inverse.TEXTURE.min() and inverse.TEXTURE.max() <= 0.8
    # The file's own colours stay, the boxes go (they would hide parts of five texels).
    base_scene = inverse.WALLS.scene(inverse.scale(False))
    base = mi.traverse(base_scene)
    for k in inverse.WALLS.keys:
        np.testing.assert_array_equal(np.asarray(params[k]), np.asarray(base[k]))

    # (the loader merges shapes of one BSDF, so the boxes are missed by their area, not their ids)
    def area(s):
        return sum(float(np.asarray(shape.surface_area()).sum()) for shape in s.shapes())

    boxes = 6 * 0.6**2 + 2 * (0.6 * 0.6 + 2 * 0.6 * 1.22)  # the small box 0.6^3, the large 0.6 x 1.22 x 0.6
    assert area(base_scene) - area(scene) == pytest.approx(boxes, rel=1e-5)


def test_views_and_surface_runs_move_toward_the_truth(tiny_run):
    out, _ = tiny_run
    from si_mitsuba.study.output import read_json

    target = read_json(out / "pieces" / "views2_target.json")
    assert len(target["images"]) == 2 and np.asarray(target["images"]).shape == (2, 16, 16, 3)
    # the two views see the box from different places
    assert not np.allclose(target["images"][0], target["images"][1])
    for name in ("views2_prb", "views2_si_p128", "views2_si_pace"):
        run = read_json(out / "pieces" / f"{name}.json")
        # Six Adam steps of about lr each from 0.5: the first step's error takes one of a few values by how
        # many of the 9 tiny-scale gradients have the right sign (0.64 all, 0.70 one wrong, 0.79 two), so the
        # check is the travel: the runs measured 0.15-0.18 down, ending at 0.51-0.60
        errors = run["param_error"]
        assert run["views"] == 2 and errors[-1] < errors[0] - 0.1 and errors[-1] < 0.65, errors
    surface = read_json(out / "pieces" / "surface_target.json")
    assert np.asarray(surface["floor"]).shape[0] == 3 and np.all(np.asarray(surface["floor"]) > 0)
    for name in ("surface_prb", "surface_si_p64"):
        run = read_json(out / "pieces" / f"{name}.json")
        # from 0.6 x the truth: the error is 0.4 before the first step, and every gradient's sign is clear
        assert run["objective"] == "surface" and run["param_error"][-1] < run["param_error"][0] < 0.4, run


def test_view_offsets():
    offsets = inverse.view_offsets(16)
    assert offsets[0] == (0.0, 0.0) and len(set(offsets)) == 16
    assert max(np.hypot(*o) for o in offsets) <= 2 * np.sqrt(2) * inverse.VIEW_STEP
    with pytest.raises(ValueError, match="at most 25 views"):
        inverse.view_offsets(26)


def test_pieces_are_reused(tiny_run):
    out, sections = tiny_run
    stamps = {p: p.stat().st_mtime_ns for p in (out / "pieces").glob("*.json")}
    again = inverse.study(out, TINY, progress=False)
    assert {p: p.stat().st_mtime_ns for p in (out / "pieces").glob("*.json")} == stamps
    for a, b in zip(again, sections, strict=True):
        np.testing.assert_equal(a.tables[0].rows, b.tables[0].rows)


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


def test_pieces_of_the_old_gather_records_are_recomputed(tiny_run, tmp_path):
    import shutil

    from si_mitsuba.study.output import StudyWarning, read_json, write_json
    from si_mitsuba.study.runner import SIGNATURE_KEY, signature

    out = tmp_path / "old"
    shutil.copytree(tiny_run[0], out)
    sc = inverse.InverseScale.of(TINY)
    old = read_json(out / "pieces" / "si_p128_nogather.json")
    old["gather"] = old.pop("display") == "nee"  # the record as it was stored before the rename
    before = {  # the piece's settings then: the integrator's dict as it was built by hand
        "type": "stochastic_iteration",
        "patches": 128,
        "lines": sc.lines,
        "display": "patch",
        "adjoint_steps": sc.adjoint_steps,
        "render_steps": sc.render_steps,
        "sampler": {"type": "pcg32", "seed": 0},
    }
    old[SIGNATURE_KEY] = signature(sc, before)
    write_json(out / "pieces" / "si_p128_nogather.json", old)
    with pytest.warns(StudyWarning, match="si_p128_nogather.json was written for other settings"):
        inverse.study(out, TINY, progress=False)
    assert read_json(out / "pieces" / "si_p128_nogather.json")["display"] == "patch"
