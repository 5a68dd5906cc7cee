"""The study layer's references, metrics and images: EXR round trip with
header, tone-mapped PNG against the sRGB curve by hand, the path reference
cache (hit and miss on every setting), the reference against the closed
furnace's exact answer, Mitsuba path's error curve falling with spp, L1
metrics against hand-computed values, batch means against the known standard
error of i.i.d. and AR(1) sequences."""

import shutil
from pathlib import Path

import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.study import references as refs
from si_mitsuba.study.images import ImageError, read_exr, tone_map, write_exr, write_png
from si_mitsuba.study.metrics import (
    BatchMeans,
    MetricError,
    ZeroReferenceError,
    area_weighted_luminance,
    batch_means_stderr,
    expected_relative_l1,
    patch_relative_l1,
    relative_l1,
    relative_rmse,
    stays_below,
)

SCENES = Path(__file__).resolve().parents[1] / "scenes"
TINY = {"resx": 16, "resy": 16}  # the Cornell box at 16 x 16 px


# ------------------------------------------------------------ images
def test_exr_round_trip_with_header(tmp_path):
    rng = np.random.default_rng(3)
    image = (rng.random((5, 7, 3)) * 100).astype(np.float32)
    image[0, 0] = [0.0, 1e-30, 6.5e4]
    path = write_exr(tmp_path / "a.exr", image, {"si_mitsuba.spp": 1024, "note": "a b"})
    back, header = read_exr(path)
    assert back.dtype == np.float32 and back.shape == (5, 7, 3)
    assert np.array_equal(back, image)  # lossless float32
    assert header == {"si_mitsuba.spp": "1024", "note": "a b"}
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]  # no temporary left


def test_exr_bad_input(tmp_path):
    with pytest.raises(ImageError, match=r"shape \(H, W, 3\)"):
        write_exr(tmp_path / "a.exr", np.zeros((4, 4)))
    bad = np.zeros((2, 2, 3), np.float32)
    bad[1, 1, 2] = np.nan
    with pytest.raises(ImageError, match="1 non-finite"):
        write_exr(tmp_path / "a.exr", bad)
    with pytest.raises(ImageError, match="does not exist"):
        read_exr(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    with pytest.raises(ImageError, match="cannot be read"):
        read_exr(tmp_path / "junk.exr")
    assert not (tmp_path / "a.exr").exists()


def test_exr_damaged_inside_an_uncompressed_chunk_fails_its_checksum(tmp_path):
    # Noise does not shrink under ZIP, so OpenEXR stores its chunks as they
    # are: damaged bytes there decode to another image without any error.
    import OpenEXR

    image = np.random.default_rng(5).random((16, 16, 3)).astype(np.float32)
    path = write_exr(tmp_path / "a.exr", image, {"si_mitsuba.spp": 4})
    data = bytearray(path.read_bytes())
    data[-100] ^= 0x40  # inside the last chunk's pixels
    path.write_bytes(bytes(data))
    with OpenEXR.File(str(path)) as f:  # OpenEXR itself reads it back as valid
        assert not np.array_equal(np.array(f.channels()["RGB"].pixels, np.float32), image)
    with pytest.raises(ImageError, match="a.exr fails its pixel checksum"):
        read_exr(path)


def test_png_tone_mapping_by_hand(tmp_path):
    import matplotlib.image as mpimg

    image = np.array([[[0.09, 0.5, 0.0], [0.001, 3.0, -1.0]]], np.float32)
    # exposure 1 doubles: 0.18 -> 1.055 * 0.18^(1/2.4) - 0.055 = 0.4613561;
    # 1.0 -> 1; 0.002 -> 12.92 * 0.002 (linear segment); clipped at 0 and 1.
    expected = np.array([[[0.4613561, 1.0, 0.0], [0.02584, 1.0, 0.0]]])
    assert np.allclose(tone_map(image, exposure=1.0), expected, atol=2e-6)
    png = mpimg.imread(write_png(tmp_path / "a.png", image, exposure=1.0))
    assert np.allclose(png[..., :3], np.round(expected * 255) / 255, atol=1e-6)


# ------------------------------------------------------------ metrics
def test_stays_below_is_strict_and_to_the_end():
    e = [0.5, 0.01, 0.03, 0.01, 0.015]
    assert stays_below(e, 0.02) == 3  # below from index 3 to the end
    assert stays_below(e, 0.02, stay=False) == 1  # its first touch
    assert stays_below(e, 0.001) is None and stays_below(e, 0.001, stay=False) is None
    assert stays_below([0.01, 0.03], 0.02) is None  # touched, then left
    # strictly below: an error equal to the threshold is not below it
    assert stays_below([0.5, 0.02, 0.01], 0.02) == 2
    assert stays_below([0.5, 0.02], 0.02) is None and stays_below([0.02], 0.02, stay=False) is None
    assert stays_below([0.5, np.nan, 0.01], 0.02) == 2  # a NaN is not below
    with pytest.raises(MetricError, match="infinite"):
        stays_below([0.1, np.inf], 0.02)
    with pytest.raises(MetricError, match="1-D"):
        stays_below([[0.1]], 0.02)


def test_relative_l1_by_hand():
    i = np.array([1.0, 2.0, 3.0]).reshape(1, 1, 3)
    r = np.full((1, 1, 3), 2.0)
    assert relative_l1(i, r) == pytest.approx(2.0 / 6.0, rel=1e-15)
    with pytest.raises(ZeroReferenceError, match="zero everywhere"):
        relative_l1(i, np.zeros_like(r))
    assert relative_l1(i, np.zeros_like(r), absolute_if_zero=True) == 6.0
    with pytest.raises(MetricError, match="shape"):
        relative_l1(i, np.zeros((1, 2, 3)))
    with pytest.raises(MetricError, match="non-finite"):
        relative_l1(i, np.full((1, 1, 3), np.inf))


def test_relative_rmse_and_the_region_mask_are_exact():
    ref = np.ones((2, 2, 3))
    img = ref.copy()
    img[0, 0] = 3.0  # one pixel off by 2 in every channel
    assert relative_rmse(img, ref) == pytest.approx(1.0)  # sqrt(12 / 12)
    mask = np.array([[True, True], [False, False]])
    assert relative_rmse(img, ref, mask=mask) == pytest.approx(np.sqrt(2.0))  # sqrt(12 / 6)
    assert relative_l1(img, ref, mask=mask) == pytest.approx(6 / 6)
    assert relative_l1(img, ref, mask=~mask) == 0.0
    with pytest.raises(MetricError, match="mask selects no pixel"):
        relative_rmse(img, ref, mask=np.zeros((2, 2), bool))
    with pytest.raises(MetricError, match="boolean array of the image's shape"):
        relative_rmse(img, ref, mask=np.ones((3, 2), bool))
    with pytest.raises(ZeroReferenceError, match="zero everywhere it is measured"):
        relative_rmse(img, np.zeros_like(ref))


def test_patch_relative_l1_by_hand():
    L = np.array([[1.0, 1.0, 1.0], [4.0, 4.0, 4.0]])
    R = np.full((2, 3), 2.0)
    A = np.array([3.0, 1.0])
    # (3 * 3 * 1 + 1 * 3 * 2) / (3 * 6 + 1 * 6) = 15 / 24
    assert patch_relative_l1(L, R, A) == pytest.approx(0.625, rel=1e-15)
    assert patch_relative_l1(L, 0 * R, A, absolute_if_zero=True) == pytest.approx(3 * 3 + 12)
    with pytest.raises(ZeroReferenceError):
        patch_relative_l1(L, R, np.zeros(2))
    with pytest.raises(MetricError, match=r"areas must have shape \(2,\)"):
        patch_relative_l1(L, R, np.ones(3))
    # luminance weights sum to 1: grey 2 and 4 on areas 3 and 1 -> 2.5
    assert area_weighted_luminance(np.array([[2.0] * 3, [4.0] * 3]), A) == pytest.approx(2.5, rel=1e-6)


def test_batch_means_iid_and_ar1():
    rng = np.random.default_rng(11)
    n, sigma = 102400, 2.0
    x = rng.normal(5.0, sigma, n)
    assert batch_means_stderr(x, batches=100) == pytest.approx(sigma / np.sqrt(n), rel=0.2)
    # AR(1), phi = 0.9, unit innovations: the mean's standard error is
    # 1 / ((1 - phi) sqrt(n)) = 10 / sqrt(n); the i.i.d. formula is wrong by
    # sqrt((1 + phi) / (1 - phi)) = 4.4 and batch means must not be.
    phi, e = 0.9, rng.normal(0.0, 1.0, n)
    y = np.empty(n)
    y[0] = e[0] / np.sqrt(1 - phi**2)
    for k in range(1, n):
        y[k] = phi * y[k - 1] + e[k]
    truth = 1.0 / ((1.0 - phi) * np.sqrt(n))
    assert batch_means_stderr(y, batches=100) == pytest.approx(truth, rel=0.2)
    assert y.std(ddof=1) / np.sqrt(n) < 0.5 * truth
    # per-element (M, P): columns independent
    se = batch_means_stderr(np.stack([x, 3 * x[::-1]], axis=1), batches=100)
    assert se.shape == (2,) and se[1] == pytest.approx(3 * se[0], rel=0.25)
    with pytest.raises(MetricError, match="at least 2 \\* batches"):
        batch_means_stderr(x[:10], batches=8)
    with pytest.raises(MetricError, match="batches must be an integer >= 2"):
        batch_means_stderr(x, batches=1)


def test_batch_means_streaming_matches_batch_formula():
    rng = np.random.default_rng(5)
    x = rng.normal(1.0, 1.0, (5000, 4))
    bm = BatchMeans(batches=16)
    for k, v in enumerate(x):
        bm.add(v)
        if k == 2999:
            bm = BatchMeans.from_state(bm.state())  # resumption loses nothing
    assert 16 <= bm.complete < 32 and bm.count == 5000
    used = bm.complete * bm.length
    first = x[:used]
    expect = first.reshape(bm.complete, bm.length, 4).mean(axis=1).std(axis=0, ddof=1) / np.sqrt(bm.complete)
    assert np.allclose(bm.stderr(), expect, rtol=1e-12)
    assert np.allclose(bm.mean(), first.mean(axis=0), rtol=1e-12)
    # the predicted L1 error of a normal mean: sqrt(2/pi) se / |mean|
    assert expected_relative_l1(np.array([2.0]), np.array([0.1])) == pytest.approx(np.sqrt(2 / np.pi) * 0.05, rel=1e-12)
    with pytest.raises(MetricError, match="shape"):
        bm.add(np.zeros(3))


# ------------------------------------------------------------ references
def test_path_reference_cache_hit_and_miss(tmp_path, monkeypatch):
    scene = tmp_path / "box.xml"
    shutil.copy(SCENES / "cornell_box.xml", scene)
    cache = tmp_path / "cache"
    a = refs.path_reference(scene, spp=4, seed=1, params=TINY, cache_dir=cache)
    assert a.image.shape == (16, 16, 3) and a.image.mean() > 0
    h = a.header
    assert h["si_mitsuba.spp"] == "4" and h["si_mitsuba.seed"] == "1"
    assert h["si_mitsuba.max_depth"] == "-1" and h["si_mitsuba.variant"] == "llvm_ad_rgb"
    assert h["si_mitsuba.scene_hash"] == refs.scene_hash(scene)
    assert float(h["si_mitsuba.seconds"]) == a.seconds > 0
    image, header = read_exr(a.path)
    assert np.array_equal(image, a.image) and header == h

    renders = []
    real = refs.render_path
    monkeypatch.setattr(refs, "render_path", lambda *x, **k: renders.append(x[2]) or real(*x, **k))
    b = refs.path_reference(scene, spp=4, seed=1, params=TINY, cache_dir=cache)
    assert renders == [] and b.path == a.path and np.array_equal(b.image, a.image)

    c = refs.path_reference(scene, spp=8, seed=1, params=TINY, cache_dir=cache)  # spp
    d = refs.path_reference(scene, spp=4, seed=2, params=TINY, cache_dir=cache)  # seed
    e = refs.path_reference(scene, spp=4, seed=1, params=TINY, cache_dir=cache, max_depth=2)
    f = refs.path_reference(scene, spp=4, seed=1, params={**TINY, "resx": 8}, cache_dir=cache)
    assert renders == [8, 4, 4, 4]
    assert f.image.shape == (16, 8, 3)
    assert e.image.mean() < a.image.mean()  # fewer bounces, less light
    scene.write_text(scene.read_text().replace('value="pcg32"', 'value="mt19937"'))  # the file changes
    g = refs.path_reference(scene, spp=4, seed=1, params=TINY, cache_dir=cache)
    assert renders == [8, 4, 4, 4, 4] and g.path != a.path
    assert len({r.path for r in (a, c, d, e, f, g)}) == 6
    # a cached file whose header disagrees is not trusted
    write_exr(a.path, a.image, {**h, "si_mitsuba.mitsuba_version": "0.0"})
    scene.write_text((SCENES / "cornell_box.xml").read_text())
    refs.path_reference(scene, spp=4, seed=1, params=TINY, cache_dir=cache)
    assert renders[-1] == 4 and len(renders) == 6


def test_path_reference_rerenders_a_damaged_or_truncated_cache(tmp_path, monkeypatch):
    from si_mitsuba.study.output import StudyWarning

    a = refs.path_reference(SCENES / "furnace_cube.xml", spp=4, params={"rho": 0.5}, cache_dir=tmp_path)
    renders = []
    real = refs.render_path
    monkeypatch.setattr(refs, "render_path", lambda *x, **k: renders.append(x[2]) or real(*x, **k))
    good = a.path.read_bytes()
    damaged = bytearray(good)
    damaged[-40] ^= 0x01
    a.path.write_bytes(bytes(damaged))
    with pytest.warns(StudyWarning, match=f"{a.path.name}"):
        b = refs.path_reference(SCENES / "furnace_cube.xml", spp=4, params={"rho": 0.5}, cache_dir=tmp_path)
    assert renders == [4] and b.path == a.path and np.array_equal(b.image, a.image)
    a.path.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.warns(StudyWarning, match="cannot be read"):
        c = refs.path_reference(SCENES / "furnace_cube.xml", spp=4, params={"rho": 0.5}, cache_dir=tmp_path)
    assert renders == [4, 4] and np.array_equal(c.image, a.image)
    assert np.array_equal(read_exr(a.path)[0], a.image)  # the cache is whole again
    refs.path_reference(SCENES / "furnace_cube.xml", spp=4, params={"rho": 0.5}, cache_dir=tmp_path)
    assert renders == [4, 4]


def test_path_reference_furnace_exact(tmp_path):
    # rho = 0.5 closed furnace: L = 1 / (1 - 0.5) = 2 everywhere; 80 spp is
    # two passes (64 + 16) weighted by their spp.
    ref = refs.path_reference(SCENES / "furnace_cube.xml", spp=80, params={"rho": 0.5}, cache_dir=tmp_path)
    assert ref.image.mean() == pytest.approx(2.0, rel=0.01)
    one = refs.path_reference(SCENES / "furnace_cube.xml", spp=16, params={"rho": 0.5}, cache_dir=tmp_path)
    assert one.image.std() > ref.image.std()


def test_path_error_curve_decreases(tmp_path):
    scene = SCENES / "cornell_box.xml"
    ref = refs.path_reference(scene, spp=1024, seed=0, params=TINY, cache_dir=tmp_path)
    out = tmp_path / "curve.json"
    curve = refs.path_error_curve(scene, spps=(1, 4, 16, 64), seeds=(1, 2, 3, 4), reference=ref, params=TINY, out=out)
    err = curve["median_error"]
    # Noise falls like 1/sqrt(spp): each 4x halves it (the reference's own
    # noise at 1024 spp adds at most 25 % at 64 spp).
    for lo, hi in zip(err[1:], err[:-1]):
        assert lo < 0.75 * hi
    assert err[-1] < 0.2 * err[0]
    assert curve["compile_seconds"] > 0 and all(t > 0 for row in curve["seconds"] for t in row)
    again = refs.path_error_curve(scene, spps=(1, 4, 16, 64), seeds=(1, 2, 3, 4), reference=ref, params=TINY, out=out)
    assert again == curve  # read back, not re-rendered
    with pytest.raises(refs.PathReferenceError, match="reference's seed"):
        refs.path_error_curve(scene, spps=(1,), seeds=(0,), reference=ref, params=TINY)


def test_reference_bad_arguments(tmp_path):
    with pytest.raises(refs.PathReferenceError, match="does not exist"):
        refs.path_reference(tmp_path / "none.xml", spp=4, cache_dir=tmp_path)
    with pytest.raises(refs.PathReferenceError, match="spp must be an integer >= 1"):
        refs.path_reference(SCENES / "furnace_cube.xml", spp=0, cache_dir=tmp_path)
    with pytest.raises(refs.PathReferenceError, match="max_depth"):
        refs.path_reference(SCENES / "furnace_cube.xml", spp=4, max_depth=-2, cache_dir=tmp_path)
    with pytest.raises(refs.PathReferenceError, match="params"):
        refs.path_reference(SCENES / "furnace_cube.xml", spp=4, params=[1], cache_dir=tmp_path)
    with pytest.raises(refs.PathReferenceError, match="sensor 3 out of range"):
        refs.path_reference(SCENES / "furnace_cube.xml", spp=4, sensor=3, cache_dir=tmp_path)
    assert not list(tmp_path.iterdir())
