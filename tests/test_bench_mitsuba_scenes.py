"""The collection benchmark's film shrinking (benchmarks/bench_mitsuba_scenes.py):
a film whose size is a ``$default``, also one declared in an include of an
include resolved beside the scene file (as Mitsuba's collection writes
them), is loaded at most ``res`` pixels on a side."""

from __future__ import annotations

import sys
from pathlib import Path

import si_mitsuba  # noqa: F401  (variant)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_mitsuba_scenes as bench

SENSOR = """<scene version="3.0.0">
    <include filename="include/preamble.xml"/>
    <sensor type="perspective">
        <film type="hdrfilm"><integer name="width" value="$resx"/><integer name="height" value="$resy"/></film>
    </sensor>
</scene>
"""


def test_a_film_sized_by_defaults_in_nested_includes_is_shrunk(tmp_path):
    (tmp_path / "include").mkdir()
    # the base names "include/preamble.xml" from include/ itself: Mitsuba finds it beside the scene file
    (tmp_path / "include" / "base.xml").write_text(SENSOR)
    (tmp_path / "include" / "preamble.xml").write_text(
        '<scene version="3.0.0"><default name="resx" value="512"/><default name="resy" value="128"/></scene>'
    )
    scene = tmp_path / "scene.xml"
    scene.write_text('<scene version="3.0.0"><include filename="include/base.xml"/></scene>')
    loaded, text = bench.load(scene, 64)
    assert loaded.sensors()[0].film().size().numpy().tolist() == [64, 16]
    assert bench.film_size(text, "width")[1] == 64 and bench.film_size(text, "height")[1] == 16
    assert not list(tmp_path.glob(".si_probe_*"))  # the probe copy is removed
    direct = tmp_path / "direct.xml"
    direct.write_text(SENSOR)  # the defaults in an include beside it
    assert bench.load(direct, 1000)[0].sensors()[0].film().size().numpy().tolist() == [512, 128]  # never enlarged
