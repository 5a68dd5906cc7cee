"""The converged patch solution: the closed furnace (F's rows sum to one, so
L = Le / (1 - rho) exactly whatever F's noise), two facing unit squares at
unit distance (form factor 0.199825, Howell's catalogue C-11), the Jacobi
solve against the dense one on the Cornell box, the .npz cache, bad input."""

from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.study.patch_solve import (
    PatchSolveError,
    converged_patch_solution,
    form_factors,
    non_emitting,
    solve_patch_system,
)
from si_mitsuba.transport.atlas.build import build_atlas

SCENES = Path(__file__).resolve().parents[1] / "scenes"
PLATES_F = 0.199825


@pytest.mark.parametrize("rho", [0.9, 0.999])
def test_closed_furnace_exact(rho):
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho=str(rho))
    atlas = build_atlas(scene, patches=300)
    L, info = converged_patch_solution(scene, atlas, rays_per_patch=64, seed=2)
    rho32 = float(np.float32(rho))  # the atlas holds rho in float32
    assert L.shape == (atlas.count, 3)
    assert np.allclose(L, 1.0 / (1.0 - rho32), rtol=1e-9, atol=0)
    assert info["escape_mean"] == 0.0 and info["method"] == "dense"
    assert info["relative_error_bound"] < 1e-6  # every ray sees the same L
    assert info["relative_error_estimate"] < 1e-9


def test_two_plates_form_factor():
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho="0.5")
    atlas = build_atlas(scene, patches=512)
    src, rec = (next(s for s in atlas.shapes if s.name == n) for n in ("source", "receiver"))
    F = form_factors(scene, atlas, rays_per_patch=256, seed=4)
    Fd, A = F.dense(), np.asarray(atlas.area64)
    r = slice(rec.first, rec.first + rec.count)
    s = slice(src.first, src.first + src.count)
    rec_to_src = A[r] @ Fd[r, s].sum(axis=1) / A[r].sum()
    src_to_rec = A[s] @ Fd[s, r].sum(axis=1) / A[s].sum()
    assert rec_to_src == pytest.approx(PLATES_F, rel=0.01)
    assert src_to_rec == pytest.approx(PLATES_F, rel=0.01)
    # each row: what does not reach the other plate escapes (flat plates)
    assert np.allclose(F.row_sums() + F.escape, 1.0, atol=1e-12)
    rho = atlas.to_numpy(atlas.rho).reshape(-1, 3)
    L, info = solve_patch_system(F, rho, atlas.to_numpy(atlas.emission).reshape(-1, 3))
    assert np.allclose(L[s], 1.0)
    assert A[r] @ L[r, 0] / A[r].sum() == pytest.approx(0.5 * PLATES_F, rel=0.01)
    # the stated Monte Carlo bound holds against 16x the rays (per patch)
    F16 = form_factors(scene, atlas, rays_per_patch=4096, seed=5)
    L16, _ = solve_patch_system(F16, rho, atlas.to_numpy(atlas.emission).reshape(-1, 3))
    bound = info["stderr_bound"][r]
    assert (bound > 0).all() and (np.abs(L[r] - L16[r]) <= 2 * bound).all()


def test_replica_error_estimate_against_many_rays():
    # The pooled solution of 2 x 64 rays per patch on the Cornell box, its
    # replica-based estimate of its relative L1 error against the actual
    # error measured with 2 x 4096 rays (whose own error is 8x smaller).
    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    atlas = build_atlas(scene, patches=200)
    A = np.asarray(atlas.area64)
    L, info = converged_patch_solution(scene, atlas, 64, 3)
    Lr, _ = converged_patch_solution(scene, atlas, 4096, 4)
    actual = float(A @ np.abs(L - Lr).sum(axis=1) / (A @ Lr.sum(axis=1)))
    assert 0.5 * actual < info["relative_error_estimate"] < 2.0 * actual
    assert info["relative_error_bound"] > actual
    # over the patches that do not emit (a per-patch error without the lamp): the lamp's radiance, 0.9 % of
    # the area, fills most of the all-patch figure's denominator, which is why that figure is the lower one
    lit = non_emitting(atlas)
    lit_actual = float(A[lit] @ np.abs(L - Lr)[lit].sum(axis=1) / (A[lit] @ Lr[lit].sum(axis=1)))
    assert 0.5 * lit_actual < info["relative_error_estimate_non_emitting"] < 2.0 * lit_actual
    assert info["relative_error_estimate_non_emitting"] > 1.5 * info["relative_error_estimate"]


def test_jacobi_equals_dense_and_cache(tmp_path):
    scene_file = SCENES / "cornell_box.xml"
    scene = mi.load_file(str(scene_file))
    atlas = build_atlas(scene, patches=400)
    L, info = converged_patch_solution(scene, atlas, 64, 1, cache_dir=tmp_path, scene_file=scene_file)
    assert info["method"] == "dense" and not info["cached"] and info["contraction"] < 1
    Lj, infoj = converged_patch_solution(scene, atlas, 64, 1, dense_limit=0, tol=1e-12)
    assert infoj["method"] == "jacobi" and infoj["iterations"] > 10
    assert np.allclose(Lj, L, rtol=1e-9, atol=1e-12)
    # L = Le + rho F L with everything non-negative: L >= Le, > Le where light arrives
    le = atlas.to_numpy(atlas.emission).reshape(-1, 3)
    assert (L >= le).all() and np.mean(L.sum(axis=1) > le.sum(axis=1)) > 0.9
    again, info2 = converged_patch_solution(scene, atlas, 64, 1, cache_dir=tmp_path, scene_file=scene_file)
    assert info2["cached"] and np.array_equal(again, L)
    assert np.array_equal(info2["stderr_bound"], info["stderr_bound"])
    other, info3 = converged_patch_solution(scene, atlas, 16, 1, cache_dir=tmp_path, scene_file=scene_file)
    assert not info3["cached"] and not np.array_equal(other, L)
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_bad_input():
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    atlas = build_atlas(scene, patches=64)
    with pytest.raises(PatchSolveError, match="perfect square"):
        form_factors(scene, atlas, rays_per_patch=200)
    with pytest.raises(PatchSolveError, match="needs scene_file"):
        converged_patch_solution(scene, atlas, 16, cache_dir="/tmp/x")
    F = form_factors(scene, atlas, rays_per_patch=16)
    with pytest.raises(PatchSolveError, match=r"rho must be a finite"):
        solve_patch_system(F, np.ones((3, 3)), np.zeros((atlas.count, 3)))


def test_a_damaged_or_truncated_cache_is_solved_again(tmp_path):
    from si_mitsuba.study.output import StudyWarning

    scene_file = SCENES / "cornell_box.xml"
    scene = mi.load_file(str(scene_file))
    atlas = build_atlas(scene, patches=200)
    L, info = converged_patch_solution(scene, atlas, 16, 1, cache_dir=tmp_path, scene_file=scene_file)
    (cache,) = tmp_path.glob("*.npz")
    good = cache.read_bytes()
    for bad in (good[: len(good) // 2], good[:200] + bytes([good[200] ^ 0xFF]) + good[201:]):
        cache.write_bytes(bad)
        with pytest.warns(StudyWarning, match=cache.name):
            again, info2 = converged_patch_solution(scene, atlas, 16, 1, cache_dir=tmp_path, scene_file=scene_file)
        assert not info2["cached"] and np.array_equal(again, L)
    assert converged_patch_solution(scene, atlas, 16, 1, cache_dir=tmp_path, scene_file=scene_file)[1]["cached"]
