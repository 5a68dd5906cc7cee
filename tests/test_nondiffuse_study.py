"""The non-diffuse study (experiments/nondiffuse.py): its reference noise
estimate and equal-time arithmetic on answers known in closed form, its caustic region
against the geometry computed apart, and the study at a tiny scale: it
writes its pieces and figures, reuses them when run again, and its error
falls with the steps."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

import si_mitsuba  # noqa: F401

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import nondiffuse as nd


def test_two_halves_estimate_the_references_own_error():
    # halves X + n1, X + n2 with independent noise of std s: the average's
    # error has RMS s / sqrt 2, and so has (A - B) / 2. 3 x 10^5 values: the
    # RMS estimate's relative spread is 1 / sqrt(2 N) = 0.13 %, so 1 % is > 7 sigma.
    rng = np.random.default_rng(5)
    truth = rng.uniform(0.5, 1.5, (200, 500, 3))
    s = 0.1
    a, b = truth + rng.normal(0, s, truth.shape), truth + rng.normal(0, s, truth.shape)
    ref = nd.from_halves(a, b, 2.0)
    true_rms = np.sqrt(np.mean(np.square(ref["image"] - truth)))
    assert true_rms == pytest.approx(s / math.sqrt(2), rel=0.01)
    assert np.sqrt(np.mean(np.square(ref["noise"]))) == pytest.approx(true_rms, rel=0.01)
    assert ref["seconds"] == 2.0 and ref["image"].dtype == np.float32


# path: relative RMSE 0.2 at 1 s falling as 1 / sqrt(t), a line log-log, so the
# study's log-log interpolation is exact on it
PATH = {"rows": [{"spp": 4**k, "seed": 2, "seconds": 4.0**k, "rmse": 0.2 / 2**k} for k in range(5)]}


def test_equal_time_compares_our_envelope_with_path_at_the_same_time():
    rows = [{"seconds": t, "rmse": e} for t, e in ((2.0, 0.3), (8.0, 0.02), (30.0, 0.05), (300.0, 1.0))]
    got = nd.equal_time(rows, PATH, "rmse")  # path's curve spans 1-256 s: the 300 s point is out
    assert [p[0] for p in got] == [2.0, 8.0, 30.0]
    assert got[0][2] == pytest.approx(0.2 / math.sqrt(2)) and got[0][3] == pytest.approx(0.3 / (0.2 / math.sqrt(2)))
    assert got[2][1] == 0.02  # the envelope: a later, worse point does not raise it
    assert got[2][3] == pytest.approx(0.02 / (0.2 / math.sqrt(30)))
    assert [p[0] for p in nd.equal_time(rows, PATH, "rmse", since=10.0)] == [30.0]


def test_paths_curve_is_the_least_error_reached_by_that_time():
    rows = [
        {"spp": n, "seed": 2, "seconds": t, "rmse": e} for n, t, e in ((1, 1.0, 0.3), (2, 0.5, 0.4), (4, 2.0, 0.35))
    ]
    rows += [
        {"spp": 8, "seed": s, "seconds": t, "rmse": e} for s, t, e in ((2, 3.0, 0.1), (3, 5.0, 0.2), (4, 4.0, 0.3))
    ]
    # spp 8: the median over its three seeds, 4 s and 0.2; spp 4 (slower than spp 1, and worse) is left out
    assert nd.median_curve({"rows": rows}, "rmse") == ([1.0, 0.5, 2.0, 4.0], [0.3, 0.4, 0.35, 0.2])
    assert nd.path_front({"rows": rows}, "rmse") == ([0.5, 1.0, 4.0], [0.4, 0.3, 0.2])


def test_the_aims_are_judged_on_the_converged_error_and_at_equal_time():
    rows = [{"seconds": t, "rmse": 0.01, "caustic_rmse": e} for t, e in ((1.0, 0.5), (40.0, 0.01), (100.0, 0.02))]
    path = {"rows": [dict(r, caustic_rmse=r["rmse"] * 2) for r in PATH["rows"]]}
    si = {"rows": rows, "converged": {"seconds": 100.0, "rmse": 0.0249, "caustic_rmse": 0.01, "steps": 9, "spp": 4}}
    noise = {"rmse": 0.015, "caustic_rmse": 0.001}
    (conv, caustic) = nd.aim_rows(si, path, noise, full=True)
    # 0.0249 > 0.02, but sqrt(0.0249^2 - 0.015^2) = 0.0199: within the aim beyond the reference's noise
    assert conv[2] == "met beyond the reference's noise" and "beyond it 0.0199" in conv[1]
    # from 30 s: ours 0.01 at 40 s and 100 s (envelope) against path 0.4 / sqrt(t): worst at 100 s, 0.25
    assert caustic[2] == "met" and "ratio at most 0.25" in caustic[1]
    short = {"rows": [r for r in path["rows"] if r["seconds"] <= 16]}  # path's curve ends at 16 s
    (_, caustic) = nd.aim_rows(si, short, noise, full=False)
    # only the 1 s point is compared: ratio 0.5 / 0.4 = 1.25
    assert caustic[2] == "out of this run's range: missed where measured" and "1.25" in caustic[1]
    si["converged"]["rmse"] = 0.05
    assert nd.aim_rows(si, path, noise, full=False)[0][2] == "missed (indicative: quick scale)"


def test_interleave_takes_one_yield_of_each_in_turn():
    log = []

    def run(name, n):
        for k in range(n):
            log.append((name, k))
            yield
        return name * n

    assert nd.interleave(run("a", 3), run("b", 1)) == ["aaa", "b"]
    assert log == [("a", 0), ("b", 0), ("a", 1), ("a", 2)]


def _pixel_rays(res, fov_deg=39.3077, origin=(0.0, 0.0, 3.9)):
    """The camera of scenes/cornell_spheres.xml, apart from Mitsuba: origin,
    unit directions through the pixel centres (looking down -z, y up, x to
    the right, the fov on both axes of a square film)."""
    tan = math.tan(math.radians(fov_deg) / 2)
    c = (np.arange(res) + 0.5) / res
    x, y = np.meshgrid((2 * c - 1) * tan, (1 - 2 * c) * tan)
    d = np.stack([x, y, -np.ones_like(x)], axis=-1)
    return np.array(origin), d / np.linalg.norm(d, axis=-1, keepdims=True)


def _sphere_t(o, d, centre, r):
    oc = o - np.array(centre)
    b = np.einsum("...k,k->...", d, oc)
    disc = b * b - (oc @ oc - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc > 0) & (t > 0), t, np.inf)


def test_the_caustic_region_is_the_floor_disk_under_the_glass_sphere():
    from si_mitsuba.study.references import load_scene

    res = 48
    scene = load_scene(nd.SCENE_DIR / "cornell_spheres.xml", {"resx": res, "resy": res})
    mask = nd.caustic_mask(scene, *nd.CAUSTIC)
    # apart: the light's centre (0, 0.99, 0.01) through the glass centre (0.4, -0.65, 0.3) meets y = -1 at
    light, centre, r = np.array([0.0, 0.99, 0.01]), np.array([0.4, -0.65, 0.3]), 0.35
    spot = light + (centre - light) * (1.99 / 1.64)
    o, d = _pixel_rays(res)
    t_floor = np.where(d[..., 1] < 0, (-1.0 - o[1]) / np.minimum(d[..., 1], -1e-12), np.inf)
    p = o + t_floor[..., None] * d
    in_disk = np.hypot(p[..., 0] - spot[0], p[..., 2] - spot[2]) < r
    blocked = np.minimum(_sphere_t(o, d, centre, r), _sphere_t(o, d, (-0.4, -0.65, -0.35), r)) < t_floor
    expected = in_disk & ~blocked
    assert expected.sum() > 20
    assert np.count_nonzero(mask != expected) <= 1  # a pixel centre on the rim may fall either way in float32
    with pytest.raises(ValueError, match="no shape with id 'glass'.*'glass-sphere'"):
        nd.caustic_mask(scene, "glass", "light")


TINY = dict(
    scenes=nd._scenes(32),
    patches=256,
    lines=32,
    steps=10,
    display_spps=(1, 4),
    balanced_max_spp=64,
    converged_spp=16,
    ref_spp=128,
    path_spps=(1, 4, 16),
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("nondiffuse")
    sc = nd.QUICK.replace(**TINY)
    return out, sc, nd.scene_results(sc.scenes[0], sc, out)


def test_the_tiny_study_writes_its_pieces_and_reuses_them(tiny):
    out, sc, first = tiny
    assert (out / "curves_cornell_spheres.json").is_file() and not first["reused"]
    assert {p.name for p in out.glob("cornell_spheres_path_spp*.exr")} >= {
        f"cornell_spheres_path_spp{s}.exr" for s in sc.path_spps
    }
    again = nd.scene_results(sc.scenes[0], sc, out)
    assert again["reused"]
    assert again["si"]["displays"] == first["si"]["displays"]
    assert np.array_equal(again["reference"]["image"], first["reference"]["image"])


def test_the_tiny_studys_error_falls_with_the_steps_and_its_section_is_whole(tiny, monkeypatch):
    out, sc, r = tiny
    assert set(r["si"]["displays"]) == set(nd.DISPLAYS)
    for d, si in r["si"]["displays"].items():
        rows = si["rows"]
        for field in ("rmse", "caustic_rmse", "l1"):
            assert all(np.isfinite(x[field]) and x[field] > 0 for x in rows), (d, field)
        one = next(x for x in rows if x["steps"] == 1 and x["spp"] == 1)
        # 1 step, 1 spp against the last mean at 16 spp (measured: nee 0.40 -> 0.12 relative RMSE)
        assert si["converged"]["rmse"] < 0.7 * one["rmse"], d
        assert 0 < r["noise"]["rmse"] < si["converged"]["rmse"], d
    monkeypatch.setattr(nd, "QUICK", sc)
    monkeypatch.delenv(nd.DATA_VARIABLE, raising=False)
    (section,) = nd.run(out, full=False)
    assert all(Path(f.path).is_file() for f in section.figures) and len(section.figures) == 2
    # the collection's scenes, without MITSUBA_DATA: named in one line with how to get them
    assert "Skipped this run: matpreview (MITSUBA_DATA is not set), roughdielectric (" in section.text
    assert "git clone https://github.com/mitsuba-renderer/mitsuba-data" in section.text
    assert [f.claim.split(": ")[0] for f in section.findings] == [
        f"cornell_spheres, {d} display" for d in nd.DISPLAYS for _ in ("image", "caustic")
    ]
    cells = [str(c) for t in section.tables for row in t.rows for c in row] + [f.measured for f in section.findings]
    assert not [c for c in cells if "nan" in c.lower()], cells


def test_the_study_is_in_the_main_job():
    from experiments.run_all import STUDIES

    assert ("nondiffuse", "nondiffuse") in STUDIES


# ------------------------------------------------------------ Mitsuba's collection
def test_the_collections_scenes_are_found_under_mitsuba_data_or_named_as_skipped(tmp_path, monkeypatch):
    sc = nd.QUICK
    names = [e.name for e in sc.collection]
    assert names == ["matpreview", "roughdielectric", "roughplastic", "normalmap_roughconductor", "texturedprincipled"]
    monkeypatch.delenv(nd.DATA_VARIABLE, raising=False)
    entries, skipped = nd.scene_entries(sc)
    assert [e.name for e in entries] == ["cornell_spheres"]
    assert skipped == [(n, "MITSUBA_DATA is not set") for n in names]
    # a root holding two of the files: those two are measured (absolute paths), the others named as missing
    for e in sc.collection[1:3]:
        (tmp_path / e.file).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / e.file).write_text("<scene version='3.0.0'/>")
    monkeypatch.setenv(nd.DATA_VARIABLE, str(tmp_path))
    entries, skipped = nd.scene_entries(sc)
    assert [e.name for e in entries] == ["cornell_spheres", "roughdielectric", "roughplastic"]
    assert entries[1].file == str(tmp_path / sc.collection[1].file) and entries[1].displays == ("nee",)
    assert [n for n, _ in skipped] == ["matpreview", "normalmap_roughconductor", "texturedprincipled"]
    assert skipped[0][1] == f"{tmp_path / 'scenes/matpreview/matpreview.xml'} is missing"
    monkeypatch.setenv(nd.DATA_VARIABLE, str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="MITSUBA_DATA=.*nowhere.*is not a folder.*mitsuba-data"):
        nd.scene_entries(sc)


# A glossy scene standing in for the collection's rough-plastic spheres: a rough-plastic sphere on a diffuse
# floor under a small area light and a constant sky, 16 x 16 (the collection is not in this checkout).
GLOSSY_SCENE = """<scene version="3.0.0">
    <default name="spp" value="4"/>
    <shape type="rectangle">
        <transform name="to_world"><scale value="3"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.4, 0.3"/></bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="0" y="0" z="0.6"/><float name="radius" value="0.6"/>
        <bsdf type="roughplastic"><float name="alpha" value="0.2"/></bsdf>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale value="0.4"/><rotate x="1" angle="180"/><translate z="2.5"/></transform>
        <emitter type="area"><rgb name="radiance" value="20"/></emitter>
    </shape>
    <emitter type="constant"><rgb name="radiance" value="0.3"/></emitter>
    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0, -4, 2.5" target="0, 0, 0.5" up="0, 0, 1"/></transform>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
            <rfilter type="box"/></film>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    </sensor>
</scene>
"""


def test_a_glossy_collection_scene_runs_with_nee_alone_at_its_overrides(tmp_path, monkeypatch):
    root = tmp_path / "data"
    (entry,) = (e for e in nd.QUICK.collection if e.name == "roughplastic")
    (root / entry.file).parent.mkdir(parents=True)
    (root / entry.file).write_text(GLOSSY_SCENE)
    monkeypatch.setenv(nd.DATA_VARIABLE, str(root))
    tiny = dict(patches=64, steps=6, display_spps=(1,), balanced_max_spp=16, converged_spp=8, ref_spp=64)
    collection = (entry._replace(overrides={**tiny, "path_spps": (1, 4)}),)
    sc = nd.QUICK.replace(**{**TINY, "scenes": (), "collection": collection})
    (section,) = nd.run_scale(tmp_path / "out", sc, full=False)
    (conv,) = section.tables[0].rows
    assert conv[:4] == ("roughplastic", "nee", "image", "6 / 8")  # its overrides, not the scale's 10 steps
    rmse, beyond, ref_rmse = (float(conv[k]) for k in (4, 5, 7))
    assert 0 < ref_rmse < rmse < 1 and beyond == pytest.approx(math.sqrt(rmse**2 - ref_rmse**2), abs=1e-4)
    assert not section.findings  # the aims are the Cornell box's
    assert "Skipped this run" not in section.text
    assert all(Path(f.path).is_file() for f in section.figures)
    strip = next(f for f in section.figures if Path(f.path).name == "images_roughplastic.png")
    # a scene without a caustic region: its strip's caption names the display shown and no caustic crop
    assert "about the nee image's total time." in strip.caption and "caustic" not in strip.caption
