"""The cloud study (experiments/cloud.py, Fig. 7) at a tiny scale: it writes
its pieces and images, reuses them when run again, and its error against
Mitsuba's volpath falls from 10 to 90 iterations."""

import sys
from pathlib import Path

import numpy as np
import pytest

import si_mitsuba  # noqa: F401

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import cloud
from si_mitsuba.study.images import read_exr
from si_mitsuba.study.scaffold import checkpoints

TINY = dict(
    resolution=16, directions=8, steps=90, width=16, patches=64, ref_spp=1024, volpath_spps=[1, 4, 16], volpath_seeds=1
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("cloud")
    first = cloud.run_curves(out, dict(TINY), progress=False)
    return out, first


def test_pieces_and_images_are_written(tiny):
    out, (results, reference, _, vcurve) = tiny
    assert set(results) == set(cloud.GENERATORS)
    for gen in cloud.GENERATORS:
        assert len(list(out.glob(f"curves_*/{gen}.json"))) == 1
        for m in cloud.FIG7_STEPS:
            img, header = read_exr(out / "images" / f"{gen}_{m}.exr")
            assert img.shape == (16, 16, 3) and header["si_mitsuba.steps"] == str(m)
        assert results[gen]["at"] == checkpoints(TINY["steps"], None, cloud.CHECKPOINTS)
    assert reference.shape == (16, 16, 3)
    assert len(vcurve["median_error"]) == len(TINY["volpath_spps"])


def test_second_run_reuses_every_piece_and_the_reference(tiny):
    out, (results, reference, ref_seconds, _) = tiny
    again, ref2, ref_seconds2, _ = cloud.run_curves(out, dict(TINY), progress=False)
    assert all(r["reused"] for r in again.values())
    assert np.array_equal(ref2, reference) and ref_seconds2 == ref_seconds
    for gen in cloud.GENERATORS:
        assert again[gen]["error"] == results[gen]["error"]


def test_errors_are_finite_and_fall_from_10_to_90_iterations(tiny):
    # The mean keeps every iterate from L_0 = Le, so after 10 iterations it
    # still lacks most multiple scattering (measured: 3.1-3.8 % at 10,
    # 1.4 % at 90 with 16^3 voxels and 8 directions).
    _, (results, _, _, vcurve) = tiny
    for gen in cloud.GENERATORS:
        e = results[gen]
        assert np.all(np.isfinite(e["error"])) and min(e["error"]) > 0
        assert cloud.error_at(e, 90) < 0.6 * cloud.error_at(e, 10), gen
        assert cloud.error_at(e, 90) < 0.03, gen
    # volpath's own curve falls with its spp (1 -> 16 spp: 4x less noise).
    assert vcurve["median_error"][-1] < 0.5 * vcurve["median_error"][0]


def test_bad_scale_is_refused(tmp_path):
    with pytest.raises(ValueError, match="steps must be >= 90"):
        cloud.run_curves(tmp_path, dict(TINY, steps=50), progress=False)
    with pytest.raises(ValueError, match="missing directions"):
        cloud.run_curves(tmp_path, {k: v for k, v in TINY.items() if k != "directions"}, progress=False)


def test_the_sun_lit_hg_cloud_runs_and_converges(tmp_path):
    # scenes/cloud_sun.xml: Henyey-Greenstein on 96 bins per voxel, the sun as
    # first-shot light. Tiny scale (8^3 voxels, 8 directions): the 8^3
    # voxels' discretization is the floor (measured: 17-20 % after 1
    # iteration, 10-11 % after 10, 8.8-9.2 % after 90).
    sc = dict(TINY, scene=cloud.SUN_SCENE.name, resolution=8)
    results, reference, _, _ = cloud.run_curves(tmp_path, sc, progress=False)
    assert reference.shape == (16, 16, 3) and np.isfinite(reference).all()
    for gen in cloud.GENERATORS:
        e = results[gen]
        assert np.all(np.isfinite(e["error"])), gen
        assert cloud.error_at(e, 90) < 0.6 * cloud.error_at(e, 1), gen
        assert cloud.error_at(e, 90) < cloud.error_at(e, 10), gen
        assert cloud.error_at(e, 90) < 0.12, gen
    with pytest.raises(ValueError, match="scene .*nothing.xml does not exist"):
        cloud.run_curves(tmp_path, dict(TINY, scene="nothing.xml"), progress=False)
