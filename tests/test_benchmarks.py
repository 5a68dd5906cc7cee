"""Every benchmark (benchmarks/*.py) runs at its tiny scale (``--tiny``, a
few seconds each) in its own process: it exits 0 and prints its table, so
none can rot unseen."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = sorted(p.stem for p in (ROOT / "benchmarks").glob("bench_*.py"))

# A line of each benchmark's table (its last section's, so the whole run printed).
TABLE = {
    "bench_adjoint": "peak RSS after prb",
    "bench_atlas": "with first shot",
    "bench_cluster_projection": "64 workers:",
    "bench_control_variate": "two plates (open)",
    "bench_cost": "[fit] directions: time ~ (lines^2 x depth)^k",
    "bench_delta": "glossy ",
    "bench_dense_meshes": "grouped / per triangle: patches",
    "bench_display": "[direct] one step with the direct-part accumulator",
    "bench_display_limits": "solution",
    "bench_emitter_shot": "shot / lines: error at equal time",
    "bench_glossy": "| cornell-sheen |",
    "bench_generators": "pcg32",
    "bench_gradient_gap": "gather",
    "bench_instances": "RMS per-shape mean difference",
    "bench_integrator": "[offset] two plates",
    "bench_media": "volpath/SI",
    "bench_mitsuba_scenes": "renders: 1",
    "bench_pace": "[best] furnace99",
    "bench_scalar": "vs pcg32",
    "bench_scene_loads": "one live load holds",
    "bench_shooting": "c =  0.001: relative error",
    "bench_stiff": "open Cornell box",
    "bench_step": "SI pace s",
    "bench_surface": "set(s)): prb / shot =",
    "bench_views": "    2 ",
    "bench_walls_gradient": "stays below from step",
}


def test_every_benchmark_has_a_tiny_run():
    assert sorted(TABLE) == BENCHMARKS


@pytest.mark.parametrize("name", BENCHMARKS)
def test_benchmark_runs_at_its_tiny_scale(name, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    run = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), "--tiny"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    assert TABLE[name] in run.stdout, run.stdout[-2000:]
    assert not any(tmp_path.iterdir()), f"{name} --tiny wrote into its working folder"
