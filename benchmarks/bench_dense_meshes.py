"""The patch budget on dense meshes: groups of triangles against one patch
(at least) per triangle, on Mitsuba's bunny (``docs/scenes/shape_ply_bunny.xml``)
and material-preview mesh (``scenes/matpreview/matpreview.xml``, glossy: taken
with ``diffuse_approximation``) from the ``mitsuba-data`` collection.

Per scene and way (``grouped``: the atlas's default; ``per triangle``:
``build_atlas(..., group_triangles=False)``, the atlas before grouping):
the patch count against the budget, the atlas's device tables
(``PatchAtlas.device_bytes``), the build's seconds (best of ``--repeat``,
first shot included), the pace the integrator then picks, and the relative
RMSE of the image against ``path`` (``max_depth`` -1, ``--ref-spp``) after
``--seconds`` of steps each (the image's own ``--spp`` included in the
time), the two ways run in the same process, in turn. ``path`` at the same
time is reported too.

    python benchmarks/bench_dense_meshes.py DATA_ROOT [--patches 16384] [--seconds 20] [--res 64]
        [--ref-spp 1024] [--spp 16] [--repeat 3]

``--tiny``: a dense sphere mesh written to a temporary folder, briefly.
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant, plugins)
from si_mitsuba.study.scaffold import load_integrator
from si_mitsuba.study.timing import step_for, timed
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.operators import build as operators_build

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mitsuba_scenes import rmse

SCENES = {"bunny": ("docs/scenes/shape_ply_bunny.xml", False), "matpreview": ("scenes/matpreview/matpreview.xml", True)}
WAYS = {"grouped": True, "per triangle": False}


@contextmanager
def grouping(group: bool):
    """The integrator's atlas built with ``group_triangles=group`` (the
    operators' build reads ``build_atlas`` from its module)."""
    original = operators_build.build_atlas
    operators_build.build_atlas = functools.partial(build_atlas, group_triangles=group)
    try:
        yield
    finally:
        operators_build.build_atlas = original


def dense_sphere(folder: Path) -> Path:
    """A UV sphere mesh of 2 x 48 x 96 triangles in a box (the --tiny scene)."""
    nu, nv = 96, 48
    th, ph = np.meshgrid(np.linspace(0, np.pi, nv + 1), np.linspace(0, 2 * np.pi, nu + 1), indexing="ij")
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    idx = np.arange((nv + 1) * (nu + 1)).reshape(nv + 1, nu + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate([np.stack([a, d, c], -1)[:-1].reshape(-1, 3), np.stack([a, c, b], -1)[1:].reshape(-1, 3)])
    obj = folder / "ball.obj"
    obj.write_text(
        "".join(f"v {x:.7f} {y:.7f} {z:.7f}\n" for x, y, z in v)
        + "".join(f"f {p + 1} {q + 1} {r + 1}\n" for p, q, r in f)
    )
    xml = folder / "ball.xml"
    xml.write_text(
        f"""<scene version="3.0.0">
    <shape type="obj"><string name="filename" value="{obj}"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.5, 0.3"/></bsdf></shape>
    <shape type="rectangle"><transform name="to_world"><scale value="4"/><translate z="-1.5"/></transform>
        <bsdf type="diffuse"/></shape>
    <shape type="rectangle"><transform name="to_world"><rotate x="1" angle="180"/><translate z="3"/></transform>
        <emitter type="area"><rgb name="radiance" value="10"/></emitter></shape>
    <sensor type="perspective"><float name="fov" value="50"/>
        <transform name="to_world"><lookat origin="0, -5, 2" target="0, 0, -0.3" up="0, 0, 1"/></transform>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/></film></sensor>
</scene>"""
    )
    return xml


def small_sensor(scene, res: int):
    """The scene's first camera with a film of at most ``res`` pixels on a
    side (both scenes' films are set in XML the collection includes, which
    a rewrite of the scene's own file does not reach)."""
    sensor = scene.sensors()[0]
    params = mi.traverse(sensor)
    w, h = (int(x) for x in sensor.film().size())
    scale = min(1.0, res / max(w, h))
    return mi.load_dict(
        {
            "type": "perspective",
            "fov": float(params["x_fov"][0]),
            "fov_axis": "x",
            "to_world": mi.ScalarTransform4f(np.asarray(params["to_world"].matrix, np.float64).reshape(4, 4)),
            "film": {"type": "hdrfilm", "width": max(1, round(w * scale)), "height": max(1, round(h * scale))},
        }
    )


def atlas_costs(scene, patches: int, approximate: bool, group: bool, repeat: int) -> dict:
    times = []
    for _ in range(repeat):
        atlas, t = timed(
            lambda: build_atlas(scene, patches=patches, diffuse_approximation=approximate, group_triangles=group)
        )
        times.append(t)
    return {"count": atlas.count, "bytes": atlas.device_bytes(), "build": min(times)}


def run_for(scene, sensor, integ, seconds: float, spp: int):
    steps, stepped = step_for(integ, scene, seconds, min_steps=2)
    image, shown = timed(lambda: integ.render_mean(scene, sensor=sensor, spp=spp))
    return np.asarray(image)[..., :3], steps, stepped + shown


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, nargs="?", help="a checkout of mitsuba-data")
    ap.add_argument("--patches", type=int, default=16384)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tiny", action="store_true", help="a dense sphere, briefly")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.tiny:
            scenes = {"tiny sphere": (dense_sphere(Path(tmp)), False)}
            args.patches, args.seconds, args.ref_spp, args.spp, args.repeat, args.res = 256, 0.5, 16, 2, 1, 16
        elif args.root is None:
            ap.error("DATA_ROOT (a checkout of mitsuba-data) is needed without --tiny")
        else:
            scenes = {name: (args.root / path, approx) for name, (path, approx) in SCENES.items()}
        for name, (path, approximate) in scenes.items():
            scene = mi.load_file(str(path))
            sensor = small_sensor(scene, args.res)
            peer = mi.load_dict({"type": "path", "max_depth": -1})
            ref = np.asarray(mi.render(scene, sensor=sensor, integrator=peer, spp=args.ref_spp, seed=11))[..., :3]
            scale = float(ref.mean())
            print(f"{name}: budget {args.patches} patches, {args.seconds:g} s of steps, reference {args.ref_spp} spp")
            results = {}
            for way, group in WAYS.items():
                costs = atlas_costs(scene, args.patches, approximate, group, args.repeat)
                with grouping(group):
                    integ = load_integrator(patches=args.patches, diffuse_approximation=approximate)
                    image, steps, spent = run_for(scene, sensor, integ, args.seconds, args.spp)
                results[way] = {**costs, "steps": steps, "spent": spent, "pace": integ.pace}
                results[way]["rmse"] = rmse(image, ref, scale)
            # path at the same time as the grouped run
            _, t4 = timed(lambda: mi.render(scene, sensor=sensor, integrator=peer, spp=4, seed=13))
            spp = max(1, int(round(4 * results["grouped"]["spent"] / max(t4, 1e-9))))
            equal = np.asarray(mi.render(scene, sensor=sensor, integrator=peer, spp=spp, seed=14))[..., :3]
            for way, r in results.items():
                print(
                    f"  {way:12s}: {r['count']:7d} patches ({r['count'] / args.patches:.2f} x budget), "
                    f"atlas {r['bytes'] / 2**20:7.2f} MiB, build {r['build']:6.2f} s, pace {r['pace']}, "
                    f"{r['steps']} steps in {r['spent']:.1f} s, rel. RMSE {r['rmse']:.2%}",
                    flush=True,
                )
            g, p = results["grouped"], results["per triangle"]
            print(
                f"  grouped / per triangle: patches {g['count'] / p['count']:.3f}, "
                f"memory {g['bytes'] / p['bytes']:.3f}, "
                f"build {g['build'] / p['build']:.2f}, error at equal time {g['rmse'] / p['rmse']:.2f}; "
                f"path at {spp} spp: rel. RMSE {rmse(equal, ref, scale):.2%}"
            )


if __name__ == "__main__":
    main()
