"""The Sierpinski generator (scenes/sierpinski.py) and scene
(scenes/sierpinski.xml) against exact formulas: 4^(L+1) triangles, surface
area sqrt(3) e^2 at every level, every tetrahedron of volume
(e / 2^L)^3 / (6 sqrt 2) with outward faces, the PLY as Mitsuba reads it,
the scene's patch counts 10^3 .. 10^6 loading and stepping, and the refusal
of a level too large before anything is allocated."""

from __future__ import annotations

import math
import subprocess
import sys
import tracemalloc
import warnings
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scenes import sierpinski as sp  # noqa: E402
from si_mitsuba.transport.atlas.build import build_atlas  # noqa: E402
from si_mitsuba.transport.iteration.stochastic import StochasticIteration  # noqa: E402
from si_mitsuba.transport.operators.build import make_operator  # noqa: E402

SCENE = ROOT / "scenes" / "sierpinski.xml"
# The XML's placement: edge 1.3; the room's five 2 x 2 walls and the light
# (a rectangle of 2 * 0.23 by 2 * 0.19), all one-sided.
EDGE = 1.3
ROOM_AREA = 5 * 4.0 + 4 * 0.23 * 0.19


def _triangles(v, f):
    v = v.astype(np.float64)
    return v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]


@pytest.mark.parametrize("level", [0, 1, 3, 5])
def test_counts_area_and_volume_against_the_formulas(level):
    edge = 2.0
    v, f = sp.generate(level, edge=edge)
    assert f.shape == (4 ** (level + 1), 3) and v.shape == (4 ** (level + 1), 3)
    a, b, c = _triangles(v, f)
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    small = edge / 2**level
    np.testing.assert_allclose(areas, math.sqrt(3) / 4 * small**2, rtol=1e-5)
    assert areas.sum() == pytest.approx(math.sqrt(3) * edge**2, rel=1e-5)  # preserved
    # Signed volume per tetrahedron (divergence theorem over its 4 faces):
    # positive for outward faces, equal to a regular tetrahedron's.
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    vol = signed.reshape(-1, 4).sum(axis=1)
    np.testing.assert_allclose(vol, small**3 / (6 * math.sqrt(2)), rtol=1e-4)
    # The set stays inside the first tetrahedron and keeps its 4 corners.
    first = sp.base_tetrahedron(edge)
    for corner in first:
        assert np.min(np.linalg.norm(v - corner, axis=1)) < 1e-6
    assert v[:, 1].min() == pytest.approx(0.0, abs=1e-6)
    assert v[:, 1].max() == pytest.approx(edge * math.sqrt(2 / 3), rel=1e-6)


def test_estimate_size_matches_what_is_written(tmp_path):
    for level in (0, 2, 4):
        size = sp.estimate_size(level)
        path = sp.write_ply(level, tmp_path / f"s{level}.ply")
        assert path.stat().st_size == size.ply_bytes
        assert (size.triangles, size.vertices, size.tetrahedra) == (4 ** (level + 1), 4 ** (level + 1), 4**level)
        assert size.patches == size.triangles
    assert sp.estimate_size(9).triangles == 1_048_576


def test_ply_loads_in_mitsuba_with_the_right_faces(tmp_path):
    level = 3
    path = sp.write_ply(level, tmp_path / "s.ply", edge=1.5)
    mesh = mi.load_dict({"type": "ply", "filename": str(path), "face_normals": True})
    assert mesh.face_count() == 4 ** (level + 1)
    assert mesh.vertex_count() == 4 ** (level + 1)
    assert mesh.surface_area()[0] == pytest.approx(math.sqrt(3) * 1.5**2, rel=1e-5)
    v, f = sp.generate(level, edge=1.5)
    params = mi.traverse(mesh)
    np.testing.assert_array_equal(np.asarray(params["faces"]).reshape(-1, 3), f)
    np.testing.assert_allclose(np.asarray(params["vertex_positions"]).reshape(-1, 3), v, rtol=0, atol=1e-7)


def test_too_large_level_refused_before_allocating(monkeypatch):
    tracemalloc.start()
    try:
        with pytest.raises(
            sp.SierpinskiSizeError, match=r"Sierpinski level 12 is too large for memory: level 12: 67,108,864 triangles"
        ):
            sp.generate(12, max_bytes=10**6)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 10**6  # the refusal came before the arrays
    with pytest.raises(sp.SierpinskiSizeError, match=r"level 12 .*GiB.*max_bytes.*levels up to 5 fit"):
        sp.check_size(12, max_bytes=10**6)
    with pytest.raises(sp.SierpinskiSizeError, match=r"level 15 .*int32"):
        sp.check_size(15, max_bytes=10**15)
    # Default limit: half the available memory.
    monkeypatch.setattr(sp, "available_bytes", lambda: 10**9)
    sp.check_size(10)  # 392 MiB < 476 MiB
    with pytest.raises(sp.SierpinskiSizeError, match=r"level 11 .*half the available memory"):
        sp.check_size(11)


@pytest.mark.parametrize("bad", [-1, 2.5, True, "3"])
def test_bad_level(bad):
    with pytest.raises(ValueError, match="level must be an integer >= 0"):
        sp.estimate_size(bad)


def test_bad_edge():
    with pytest.raises(ValueError, match="edge must be"):
        sp.generate(1, edge=0.0)


def test_command_line(tmp_path):
    out = tmp_path / "s2.ply"
    ok = subprocess.run(
        [sys.executable, str(ROOT / "scenes" / "sierpinski.py"), "--level", "2", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    assert out.stat().st_size == sp.estimate_size(2).ply_bytes
    bad = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scenes" / "sierpinski.py"),
            "--level",
            "11",
            "--max-bytes",
            "1e6",
            "--out",
            str(tmp_path / "big.ply"),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "level 11" in bad.stderr and "too large" in bad.stderr
    assert not (tmp_path / "big.ply").exists()


def test_committed_mesh_is_level_4():
    committed = (ROOT / "scenes" / "sierpinski_4.ply").read_bytes()
    v, f = sp.generate(4)
    assert committed == sp.ply_bytes(v, f)


def _scene(mesh: Path | None = None, **kw):
    params = {k: str(v) for k, v in kw.items()}
    if mesh is not None:
        params["mesh"] = str(mesh.resolve())
    return mi.load_file(str(SCENE), **params)


def test_scene_default_loads_with_exact_areas():
    scene = _scene()
    atlas = build_atlas(scene, patches=16384, first_shot=True)
    assert atlas.area64.sum() == pytest.approx(ROOM_AREA + math.sqrt(3) * EDGE**2, rel=1e-5)


@pytest.mark.parametrize("level", [4, 6, 9])
def test_levels_make_1e3_to_1e6_patches_and_step(level, tmp_path_factory):
    mesh = sp.ensure_ply(level, tmp_path_factory.mktemp("mesh"))
    scene = _scene(mesh, transport="independent")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*more triangles than the budget")
        atlas = build_atlas(scene, patches=4**level, first_shot=True)
    # One patch per triangle of the set, the room the rest of the budget.
    assert 4 ** (level + 1) < atlas.count < 1.5 * 4 ** (level + 1)
    assert atlas.area64.sum() == pytest.approx(ROOM_AREA + math.sqrt(3) * EDGE**2, rel=1e-4)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, 1)
    strategies = ("directions", "shooting") if level < 9 else ("directions",)
    for strategy in strategies:
        it = StochasticIteration(atlas.emission)
        it.step(make_operator(strategy, scene, atlas, lines=64), sampler, 2)
        L = it.mean_numpy()
        assert np.isfinite(L).all() and (L >= 0).all()
        # Light went somewhere beyond the emitter: more energy than Le alone.
        le = np.stack([np.asarray(atlas.emission[k]) for k in range(3)], 1)
        assert (atlas.area64[:, None] * L).sum() > 1.05 * (atlas.area64[:, None] * le).sum()
        del it


def test_image_brightness_against_path():
    """The integrator's mean image after 100 steps against Mitsuba's path
    tracer: total brightness within 5 %, per channel (measured: 1 to 3 %
    high with pcg32, rand and mt19937, the patch solution's bias and the
    mean's noise together)."""
    scene = _scene(transport="pcg32", resx=64, resy=64, spp=16)
    integ = scene.integrator()
    integ.step(scene, 100)
    si = np.asarray(integ.render_mean(scene), dtype=np.float64)
    ref = np.asarray(
        mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=256), dtype=np.float64
    )
    dr.sync_thread()
    ratio = si.sum(axis=(0, 1)) / ref.sum(axis=(0, 1))
    np.testing.assert_allclose(ratio, 1.0, atol=0.05)
