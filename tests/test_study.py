"""The study machinery: the integrator's state saved and loaded (bit-identical
continuation), export of the patch solution, resumable pieces and
checkpointed curves (si_mitsuba.study.state, si_mitsuba.study.runner)."""

import json
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401
from si_mitsuba.study.images import read_exr
from si_mitsuba.study.references import load_scene
from si_mitsuba.study.runner import iteration_curve, piece_file, run_pieces
from si_mitsuba.study.state import StateError, export_textures, load_solution, load_state, save_state
from si_mitsuba.transport.settings import PAPER

ROOT = Path(__file__).resolve().parents[1]
CORNELL = ROOT / "scenes" / "cornell_box.xml"
FURNACE = ROOT / "scenes" / "furnace_cube.xml"


@pytest.fixture(scope="module")
def cornell():
    return load_scene(CORNELL, {"resx": 16, "resy": 16, "spp": 1})


def integrator(gen="pcg32", seed=3, **opts):
    return mi.load_dict(
        {"type": "stochastic_iteration", "lines": 24, "patches": 200, "sampler": {"type": gen, "seed": seed}, **opts}
    )


@pytest.mark.parametrize("gen,opts", [("pcg32", {}), ("rand", {}), ("rand", {"directions": 1, "offset": "fixed"})])
def test_save_load_continues_bit_identically(cornell, one_thread, tmp_path, gen, opts):
    k = 12
    straight = integrator(gen, **opts)
    straight.step(cornell, 2 * k)

    first = integrator(gen, **opts)
    first.step(cornell, k)
    save_state(first, cornell, tmp_path / "s.npz")
    second = integrator(gen, **opts)  # a fresh process would start like this
    info = load_state(second, cornell, tmp_path / "s.npz")
    assert info["iterations"] == k and info["exact"]
    np.testing.assert_array_equal(second.patch_radiance(), first.patch_radiance())
    second.step(cornell, k)
    assert second.iterations == 2 * k
    np.testing.assert_array_equal(second.patch_radiance(), straight.patch_radiance())
    # without the sampler's fast-forward the continuation would differ
    unwound = integrator(gen, **opts)
    load_state(unwound, cornell, tmp_path / "s.npz")
    unwound.transport_sampler.seed(0, 1)
    unwound.step(cornell, k)
    assert not np.array_equal(unwound.patch_radiance(), straight.patch_radiance())


def test_save_load_keeps_extra_and_burn_in(cornell, tmp_path):
    a = integrator(burn_in=5)
    a.step(cornell, 8)
    save_state(a, cornell, tmp_path / "s.npz", extra={"json": {"errors": [0.5, 0.25]}, "bm": np.arange(6.0)})
    b = integrator(burn_in=5)
    info = load_state(b, cornell, tmp_path / "s.npz")
    assert info["extra"]["json"] == {"errors": [0.5, 0.25]}
    np.testing.assert_array_equal(info["extra"]["bm"], np.arange(6.0))
    np.testing.assert_array_equal(b.patch_radiance(), a.patch_radiance())  # mean of 3 kept iterates


def test_load_refuses_another_scene_or_settings(cornell, tmp_path):
    a = integrator()
    a.step(cornell, 2)
    save_state(a, cornell, tmp_path / "s.npz")
    with pytest.raises(StateError, match="settings"):
        load_state(integrator(lines=32), cornell, tmp_path / "s.npz")
    with pytest.raises(StateError, match="settings"):
        load_state(integrator(seed=4), cornell, tmp_path / "s.npz")
    furnace = load_scene(FURNACE, {"rho": 0.5})
    with pytest.raises(StateError, match="patches|another scene"):
        load_state(integrator(), furnace, tmp_path / "s.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a state")
    with pytest.raises(StateError, match="not a readable state file"):
        load_state(integrator(), cornell, tmp_path / "bad.npz")
    with pytest.raises(StateError, match="no state file"):
        load_state(integrator(), cornell, tmp_path / "missing.npz")
    with pytest.raises(StateError, match="another scene"):
        save_state(a, furnace, tmp_path / "t.npz")


def test_save_load_of_a_hg_medium_continues_bit_identically(one_thread, tmp_path):
    # The cloud in the sun: patches none, 6^3 voxels x 24 direction bins.
    sun = ROOT / "scenes" / "cloud_sun.xml"
    scene = load_scene(sun, {"width": 8})
    opts = {"media_resolution": 6, "media_phase_bins": 2, "media_directions": 4}
    k = 5
    straight = integrator("halton", **opts)
    straight.step(scene, 2 * k)
    first = integrator("halton", **opts)
    first.step(scene, k)
    save_state(first, scene, tmp_path / "s.npz")
    second = integrator("halton", **opts)
    assert load_state(second, scene, tmp_path / "s.npz")["exact"]
    second.step(scene, k)
    assert second.voxel_radiance(per_bin=True).shape == (216, 24, 3)
    np.testing.assert_array_equal(second.voxel_radiance(per_bin=True), straight.voxel_radiance(per_bin=True))
    with pytest.raises(StateError, match="settings"):
        load_state(integrator("halton", **{**opts, "media_phase_bins": 3}), scene, tmp_path / "s.npz")
    # The same settings on the isotropic cloud: one value per voxel, not 24.
    isotropic = load_scene(sun, {"width": 8, "g": 0.0})
    with pytest.raises(StateError, match="holds 5184 values per channel, .* has 216: another medium"):
        load_state(integrator("halton", **opts), isotropic, tmp_path / "s.npz")


def test_export_textures_shapes_and_patch_count(cornell, tmp_path):
    a = integrator()
    a.step(cornell, 5)
    files = export_textures(a, cornell, tmp_path / "tex")
    L = a.patch_radiance()
    exrs = [f for f in files if f.suffix == ".exr"]
    assert len(exrs) == sum(len(r.layers) for r in a.atlas.shapes)
    total_patches = 0
    for f in exrs:
        img, header = read_exr(f)
        first, count = int(header["si_mitsuba.first_patch"]), int(header["si_mitsuba.patches"])
        total_patches += count
        # every patch of the layer appears once (padding is zero), in float32
        np.testing.assert_allclose(
            img.sum(axis=(0, 1)), L[first : first + count].astype(np.float32).sum(axis=0), rtol=1e-5
        )
        assert img.shape[0] * img.shape[1] >= count
    assert total_patches == a.atlas.count
    np.testing.assert_array_equal(load_solution(tmp_path / "tex" / "solution.npz", a), L)
    other = integrator(patches=400)
    other.step(cornell, 1)
    with pytest.raises(StateError, match="patches"):
        load_solution(tmp_path / "tex" / "solution.npz", other)


def test_export_analytic_grid(tmp_path):
    scene = mi.load_dict(
        {
            "type": "scene",
            "s": {
                "type": "sphere",
                "flip_normals": True,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
        }
    )
    a = integrator(patches=64)
    a.step(scene, 3)
    files = export_textures(a, scene, tmp_path)
    img, header = read_exr(files[0])
    nu, nv = a.atlas.shapes[0].resolution
    assert img.shape == (nv, nu, 3) and nu * nv == a.atlas.count
    np.testing.assert_array_equal(img.reshape(-1, 3), a.patch_radiance().astype(np.float32))


def test_run_pieces_resumes_from_finished_pieces(tmp_path):
    calls = []

    def piece(value, fail=False):
        def compute(key, ckpt):
            calls.append(key)
            if fail:
                raise KeyboardInterrupt  # the study is killed inside this piece
            return {"value": value}

        return compute

    with pytest.raises(KeyboardInterrupt):
        run_pieces(tmp_path, {"a": piece(1), "b": piece(2, fail=True), "c": piece(3)}, progress=False)
    assert calls == ["a", "b"] and piece_file(tmp_path, "a").is_file() and not piece_file(tmp_path, "b").exists()
    res = run_pieces(tmp_path, {"a": piece(1), "b": piece(2), "c": piece(3)}, progress=False)
    assert calls == ["a", "b", "b", "c"]  # a was reused, not recomputed
    assert [res[k]["value"] for k in "abc"] == [1, 2, 3]
    assert res["a"]["reused"] and not res["b"]["reused"]
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind
    with pytest.raises(ValueError, match="piece key"):
        piece_file(tmp_path, "a/b")


def test_checkpointed_curve_resumes_exactly(one_thread, tmp_path):
    # A closed furnace: the error is measured against the exact Le / (1 - rho).
    # The paper's start (L_0 = Le), whose start-up bias the last assertion sees decay.
    rho, steps = 0.5, 40
    scene = load_scene(FURNACE, {"rho": rho})

    def measure(it, bm):
        L = it.patch_radiance()
        return {"error": float(np.abs(L - 1.0 / (1.0 - rho)).mean() * (1.0 - rho)), "batches": bm.complete}

    full = iteration_curve(integrator(**PAPER), scene, steps, [1, 10, 20, 30, 40], measure, batches=4)

    class Killed(Exception):
        pass

    def killing(it, bm):
        if it.iterations == 30:
            raise Killed
        return measure(it, bm)

    ckpt = tmp_path / "c.state.npz"
    with pytest.raises(Killed):
        iteration_curve(
            integrator(**PAPER),
            scene,
            steps,
            [1, 10, 20, 30, 40],
            killing,
            checkpoint=ckpt,
            checkpoint_seconds=0.0,
            batches=4,
        )
    assert ckpt.is_file()
    resumed = iteration_curve(
        integrator(**PAPER), scene, steps, [1, 10, 20, 30, 40], measure, checkpoint=ckpt, batches=4
    )
    assert resumed["at"] == full["at"] == [1, 10, 20, 30, 40]
    assert resumed["records"] == full["records"]
    # the mean converges toward the exact 2 (L_1 is about 1.5: 25 % low; start-up bias ~ 1/(M (1 - rho)))
    assert full["records"][-1]["error"] < 0.1 < full["records"][0]["error"]


def test_error_at_time_interpolates_power_laws_exactly():
    from si_mitsuba.study.runner import error_at_time

    t = [0.0, 0.5, 2.0, 8.0]  # a zero time (the first step) is left out
    e = [1.0, 0.5**-0.5, 2.0**-0.5, 8.0**-0.5]
    assert error_at_time(4.0, t, e) == pytest.approx(0.5, rel=1e-12)  # e = t^-1/2 between the samples
    assert np.isnan(error_at_time(16.0, t, e)) and np.isnan(error_at_time(0.1, t, e))


def test_state_file_of_a_sampler_without_state_is_replayed(cornell, one_thread, tmp_path):
    # Mitsuba's independent has no public state: identified by its type name
    # and sample count, fast-forwarded by replaying the steps' draws.
    def make(sample_count=4, **opts):
        return mi.load_dict(
            {
                "type": "stochastic_iteration",
                "lines": 24,
                "patches": 200,
                **opts,
                "sampler": {"type": "independent", "seed": 5, "sample_count": sample_count},
            }
        )

    k = 6
    straight = make()
    straight.step(cornell, 2 * k)
    first = make()
    first.step(cornell, k)
    save_state(first, cornell, tmp_path / "s.npz")
    with np.load(tmp_path / "s.npz") as z:
        meta = json.loads(str(z["meta"]))
        assert not [f for f in z.files if f.startswith("sampler.")]
    assert meta["settings"] == {
        "integrator": first.settings.as_dict(),
        "sampler": {"type": "IndependentSampler", "sample_count": 4},
    }
    assert meta["sampler_state"] is None and meta["iterations"] == k
    second = make()
    assert load_state(second, cornell, tmp_path / "s.npz")["exact"]
    assert second.iterations == k and second.scene is cornell
    for key, value in first.iteration.state().items():  # iterate, sum and count, restored
        np.testing.assert_array_equal(second.iteration.state()[key], value)
    second.step(cornell, k)
    np.testing.assert_array_equal(second.patch_radiance(), straight.patch_radiance())
    with pytest.raises(StateError, match="settings"):
        load_state(make(sample_count=8), cornell, tmp_path / "s.npz")
    with pytest.raises(StateError, match="settings"):
        load_state(make(gather=True), cornell, tmp_path / "s.npz")


def test_state_of_another_format_is_refused(cornell, tmp_path):
    a = integrator()
    a.step(cornell, 1)
    save_state(a, cornell, tmp_path / "s.npz")
    with np.load(tmp_path / "s.npz") as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["meta"]))
    meta["format"] = "si_mitsuba.integrator_state/1"
    data["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **data)
    with pytest.raises(StateError, match="has format 'si_mitsuba.integrator_state/1'"):
        load_state(integrator(), cornell, tmp_path / "old.npz")


# ------------------------------------------------------------ results reused only when they match


def _tiny_study(out, scale, calls):
    """A study in the scaffold's form: one piece per seed, its result a
    function of the scale, run through run_pieces with the scale's signature."""

    def piece(seed):
        def compute(key, ckpt):
            calls.append(key)
            return {"steps": scale.steps, "value": scale.steps * 10 + seed}

        return compute

    keys = {f"rand_s{seed}": seed for seed in range(1, 1 + scale.seeds)}
    return run_pieces(
        out / "curves",
        {k: piece(s) for k, s in keys.items()},
        progress=False,
        scale=scale,
        settings={k: {"generator": "rand", "seed": s} for k, s in keys.items()},
    )


def test_full_after_quick_recomputes_and_an_unchanged_rerun_reuses(tmp_path):
    from dataclasses import dataclass

    from si_mitsuba.study.output import StudyWarning, read_json
    from si_mitsuba.study.scaffold import Scale

    @dataclass(frozen=True)
    class TinyScale(Scale):
        steps: int
        seeds: int

    quick, full = TinyScale(steps=10, seeds=2), TinyScale(steps=1000, seeds=2)
    calls = []
    res = _tiny_study(tmp_path, quick, calls)
    assert [r["value"] for r in res.values()] == [101, 102] and calls == ["rand_s1", "rand_s2"]
    # --full into the same folder: the quick pieces have the same keys but another signature
    with pytest.warns(StudyWarning, match="rand_s1.json was written for other settings"):
        res = _tiny_study(tmp_path, full, calls)
    assert calls == ["rand_s1", "rand_s2"] * 2
    assert [r["value"] for r in res.values()] == [10001, 10002] and not any(r["reused"] for r in res.values())
    assert read_json(piece_file(tmp_path / "curves", "rand_s1"))["steps"] == 1000
    # an unchanged rerun reuses every piece, and its files are not touched
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "curves").glob("*.json")}
    res = _tiny_study(tmp_path, full, calls)
    assert len(calls) == 4 and all(r["reused"] for r in res.values())
    assert [r["value"] for r in res.values()] == [10001, 10002]
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "curves").glob("*.json")} == stamps
    # the signature depends on the values only, and on every entry of the scale
    from si_mitsuba.study.runner import signature

    assert signature(full, {"seed": 1}) == signature({"seeds": 2, "steps": 1000}, {"seed": 1})
    assert signature(full, {"seed": 1}) != signature(full.replace(seeds=3), {"seed": 1})


def test_a_checkpoint_of_other_settings_is_not_resumed(tmp_path):
    from si_mitsuba.study.runner import signature

    seen = []

    def compute(key, ckpt):
        seen.append(ckpt)
        return {"v": 1}

    stale = tmp_path / f"a.{signature({'steps': 1})[:12]}.state.npz"
    stale.write_bytes(b"a checkpoint of another scale")
    (tmp_path / "a.state.npz").write_bytes(b"an old unsigned checkpoint")
    run_pieces(tmp_path, {"a": compute}, progress=False, scale={"steps": 2})
    assert seen[0].name == f"a.{signature({'steps': 2})[:12]}.state.npz"
    assert not list(tmp_path.glob("*.state.npz"))


# ------------------------------------------------------------ damaged results


def test_a_truncated_or_altered_piece_is_recomputed_with_a_warning_naming_it(tmp_path):
    from si_mitsuba.study.output import StudyWarning

    calls = []

    def compute(key, ckpt):
        calls.append(key)
        return {"value": 0.25}

    key = "rho0.99_defaults_s1"
    run_pieces(tmp_path, {key: compute}, progress=False)
    path = piece_file(tmp_path, key)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])  # a crash of the disk, a full disk
    with pytest.warns(StudyWarning, match=f"{key}.json is not valid JSON"):
        res = run_pieces(tmp_path, {key: compute}, progress=False)
    assert calls == [key, key] and res[key]["value"] == 0.25 and not res[key]["reused"]
    path.write_text(path.read_text().replace("0.25", "0.5"))  # valid JSON, wrong content
    with pytest.warns(StudyWarning, match=f"{key}.json fails its checksum"):
        res = run_pieces(tmp_path, {key: compute}, progress=False)
    assert calls == [key] * 3 and res[key]["value"] == 0.25
    assert run_pieces(tmp_path, {key: compute}, progress=False)[key]["reused"]


def test_a_damaged_result_json_names_its_file(tmp_path):
    from si_mitsuba.errors import StudyError
    from si_mitsuba.study.output import StudyWarning, read_json, read_json_if, read_json_or_none, write_json

    path = write_json(tmp_path / "result.json", {"settings": {"a": 1}, "runs": {"rand": [1.5, 2.5]}})
    assert read_json(path) == {"settings": {"a": 1}, "runs": {"rand": [1.5, 2.5]}}  # checksum left out
    path.write_text(path.read_text()[:20])
    with pytest.raises(StudyError, match="result.json is not valid JSON"):
        read_json(path)
    with pytest.warns(StudyWarning, match="result.json"):
        assert read_json_or_none(path) is None
    with pytest.warns(StudyWarning, match="result.json"):
        assert read_json_if(path, {"a": 1}) is None
    assert read_json_or_none(tmp_path / "missing.json") is None


# ------------------------------------------------------------ file modes


def test_output_files_get_the_umask_mode(tmp_path):
    import os

    from si_mitsuba.study.images import write_exr
    from si_mitsuba.study.output import write_json
    from si_mitsuba.study.report import Section, write_report

    old = os.umask(0o027)
    try:
        files = [
            write_json(tmp_path / "a.json", {"x": 1}),
            write_exr(tmp_path / "a.exr", np.ones((2, 2, 3), np.float32)),
            write_report(tmp_path / "report.html", "t", [Section("s")]),
        ]
    finally:
        os.umask(old)
    for f in files:
        assert (f.stat().st_mode & 0o777) == 0o640, (f, oct(f.stat().st_mode))


# ------------------------------------------------------------ the report


def test_report_opens_with_the_findings(tmp_path):
    from si_mitsuba.study.report import Finding, Section, Table, write_report

    sections = [
        Section(
            "Scalar model",
            "text",
            tables=[Table("t", ("a",), [(1,)])],
            findings=[Finding("rand is biased", "mean / exact 0.925", "confirmed")],
        ),
        Section("Cornell box", findings=[Finding("halton stalls", "13 %", "confirmed")]),
    ]
    text = write_report(tmp_path / "report.html", "title", sections).read_text()
    assert text.index("<h2 id='findings'>") < text.index("<h2 id='s0'>")
    for claim in ("rand is biased", "mean / exact 0.925", "halton stalls"):
        assert text.index(claim) < text.index("<h2 id='s0'>")


def test_a_failed_rerun_keeps_the_last_good_report(tmp_path, monkeypatch):
    import sys
    import types

    from experiments import run_all

    def study(fail):
        def run(out, full):
            from si_mitsuba.study.report import Section

            if fail:
                raise RuntimeError("this study broke")
            return [Section("a good study", "all fine")]

        mod = types.ModuleType("experiments.tiny_study")
        mod.run = run
        return mod

    monkeypatch.setattr(run_all, "STUDIES", [("tiny_study", "tiny_study")])
    monkeypatch.setitem(sys.modules, "experiments.tiny_study", study(False))
    assert run_all.main(["--out", str(tmp_path)]) == 0
    good = (tmp_path / "report.html").read_text()
    assert "a good study" in good and not (tmp_path / "report.failed.html").exists()
    monkeypatch.setitem(sys.modules, "experiments.tiny_study", study(True))
    assert run_all.main(["--out", str(tmp_path)]) == 1
    assert (tmp_path / "report.html").read_text() == good  # kept
    failed = (tmp_path / "report.failed.html").read_text()
    assert "tiny_study: FAILED" in failed and "this study broke" in failed
    assert "The last good report is kept: report.html" in failed
    monkeypatch.setitem(sys.modules, "experiments.tiny_study", study(False))
    assert run_all.main(["--out", str(tmp_path)]) == 0
    assert not (tmp_path / "report.failed.html").exists()


def test_study_titles_carry_no_tracker_numbers():
    import re

    root = Path(__file__).resolve().parents[1]
    for f in sorted((root / "experiments").glob("*.py")):
        for title in re.findall(r'(?:Section|Table)\(\s*\(?\s*f?"([^"]*)"', f.read_text()):
            assert not re.search(r"issue \d", title, re.IGNORECASE), (f.name, title)


@pytest.mark.parametrize("only", [["strategiez"], ["strategies", "strategiez"], []])
def test_an_unknown_study_name_is_refused_listing_the_studies(tmp_path, only):
    import subprocess
    import sys

    # a child process, bounded well above its answer (about a second): unrefused, it would run studies for minutes
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.run_all", "--out", str(tmp_path / "out"), "--only", *only],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    if only:
        assert "no study named 'strategiez'" in proc.stderr
        assert "the studies are scalar_model, uniformity," in proc.stderr
    else:
        assert "--only: expected at least one argument" in proc.stderr
    assert not (tmp_path / "out").exists()  # nothing run, no report


def _altered_state(tmp_path, cornell, change, name="bad.npz", make=None):
    """A state file saved after one step, with ``change(meta, data)`` applied to its fields."""
    a = (make or integrator)()
    a.step(cornell, 1)
    save_state(a, cornell, tmp_path / "s.npz")
    with np.load(tmp_path / "s.npz") as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["meta"]))
    change(meta, data)
    data["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / name, **data)
    return tmp_path / name


def _set(key, value, where="meta"):
    def change(meta, data):
        (meta if where == "meta" else data)[key] = value

    return change


def _drop(key):
    return lambda meta, data: meta.pop(key)


@pytest.mark.parametrize(
    "change,field,words",
    [
        (_set("total", np.full((3, 200), np.nan), "data"), "total", "non-finite"),
        (_set("current", np.full((3, 200), np.inf, np.float32), "data"), "current", "non-finite"),
        (_set("total", np.zeros((200,)), "data"), "total", "has shape (200,)"),
        (_set("total", np.array("x" * 10), "data"), "total", "floating-point"),
        (_set("next_values", np.array([np.nan, 0.5]), "data"), "next_values", "non-finite"),
        (_set("patches", "1024"), "patches", "must be an integer, got '1024' (str)"),
        (_set("iterations", -3), "iterations", "must be an integer >= 0, got -3"),
        (_set("iterations", 2.0), "iterations", "must be an integer, got 2.0"),
        (_set("replayable", "yes"), "replayable", "must be true or false"),
        (_set("settings", "pcg32"), "settings", "must be a dict"),
        (_set("settings", {"integrator": {}}), "settings", "lacks its 'sampler' part"),
        (_drop("settings"), "settings", "is missing"),
        (_drop("atlas_hash"), "atlas_hash", "is missing"),
        (_set("extra_keys", ["ghost"]), "extra_keys", "names 'ghost'"),
    ],
)
def test_a_state_file_field_of_the_wrong_type_shape_or_value_is_refused_by_name(
    cornell, tmp_path, change, field, words
):
    bad = _altered_state(tmp_path, cornell, change)
    with pytest.raises(StateError) as info:
        load_state(integrator(), cornell, bad)
    message = str(info.value)
    assert str(bad) in message and f"field {field!r}" in message and words in message, message


_INDEPENDENT = {"type": "stochastic_iteration", "lines": 24, "patches": 200, "sampler": {"type": "independent"}}


def test_a_long_replay_is_refused_with_its_estimated_time(cornell, tmp_path):
    import subprocess
    import sys

    def make():
        return mi.load_dict(_INDEPENDENT)

    bad = _altered_state(tmp_path, cornell, _set("iterations", 10**9), make=make)
    # load_state in a child process, bounded well above its answer (seconds): a replay of 10^9 steps would take days
    child = (
        "import sys, mitsuba as mi, si_mitsuba\n"
        "from si_mitsuba.study.references import load_scene\n"
        "from si_mitsuba.study.state import StateError, load_state\n"
        f"scene = load_scene({str(CORNELL)!r}, {{'resx': 16, 'resy': 16, 'spp': 1}})\n"
        "try:\n"
        f"    load_state(mi.load_dict({_INDEPENDENT!r}), scene, sys.argv[1])\n"
        "except StateError as e:\n"
        "    print(e)\n"
    )
    proc = subprocess.run([sys.executable, "-c", child, str(bad)], capture_output=True, text=True, timeout=300)
    message = proc.stdout
    assert proc.returncode == 0 and str(bad) in message, proc.stderr[-2000:]
    assert "1000000000 steps" in message and "IndependentSampler" in message
    assert "about 4.3 days" in message and "max_replay_steps" in message
    one = _altered_state(tmp_path, cornell, lambda m, d: None, "one.npz", make)
    with pytest.raises(StateError, match="limit of 0 steps"):  # the bound is the caller's to set
        load_state(make(), cornell, one, max_replay_steps=0)
    assert load_state(make(), cornell, one, max_replay_steps=1)["iterations"] == 1


def test_figure_file_names_are_escaped_in_href_and_src(tmp_path):
    from si_mitsuba.study.report import Figure, Section, write_report

    name = 'a\'b <c>&d "e" #1.png'
    (tmp_path / "figs").mkdir()
    (tmp_path / "figs" / name).write_bytes(b"")
    text = write_report(tmp_path / "report.html", "t", [Section("s", figures=[Figure(tmp_path / "figs" / name, "c")])])
    text = text.read_text()
    url = "figs/a%27b%20%3Cc%3E%26d%20%22e%22%20%231.png"
    assert f"<a href='{url}'><img src='{url}'></a>" in text
    assert name not in text and "<c>" not in text
