"""Study: the Cornell box (scenes/cornell_box.xml) rendered by the
stochastic_iteration integrator with its default settings, beside Mitsuba's
`path` tracer on the same XML (as the paper's Fig. 4: after 100 steps and
after many).

Writes ``si_<steps>.exr/.png`` per checkpoint, ``path.exr/.png`` and
``result.json`` (settings, times, relative L1 error of each image against
the path image); a second run reuses what is there.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from si_mitsuba.study.output import atomic_write, read_json, write_json
from si_mitsuba.study.report import Figure, Section, Table

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"


def _save(image, path: Path) -> None:
    import mitsuba as mi

    atomic_write(path.with_suffix(".exr"), lambda tmp: mi.Bitmap(image).write(str(tmp)))
    # Tone mapping: sRGB curve, clamped to [0, 1].
    atomic_write(path.with_suffix(".png"), lambda tmp: mi.util.write_bitmap(str(tmp), image, write_async=False))


def run(out: Path, full: bool) -> list[Section]:
    import drjit as dr
    import mitsuba as mi
    import si_mitsuba  # noqa: F401

    checkpoints = (100, 1000) if full else (100, 400)
    path_spp = 4096 if full else 512
    result_file = out / "result.json"
    result = read_json(result_file) if result_file.exists() else {}

    scene = mi.load_file(str(SCENE))
    integ = scene.integrator()
    spp = scene.sensors()[0].sampler().sample_count()

    if "path" not in result:
        t0 = time.perf_counter()
        ref = mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=path_spp)
        dr.eval(ref)
        dr.sync_thread()
        _save(ref, out / "path")
        result["path"] = {"spp": path_spp, "max_depth": -1, "seconds": time.perf_counter() - t0}
        write_json(result_file, result)
    ref = np.asarray(mi.Bitmap(str(out / "path.exr")))

    runs = result.setdefault("stochastic_iteration", {})
    if any(str(c) not in runs for c in checkpoints):
        # One continuous run; the images are its checkpoints (no resume
        # within the run: a short one, redone whole when incomplete).
        runs.clear()
        elapsed, done = 0.0, 0
        for c in checkpoints:
            t0 = time.perf_counter()
            integ.step(scene, c - 1 - done)
            image = mi.render(scene)                     # the c-th step and its image
            dr.eval(image)
            dr.sync_thread()
            elapsed += time.perf_counter() - t0
            done = c
            _save(image, out / f"si_{c}")
            err = float(np.abs(np.asarray(image) - ref).sum() / np.abs(ref).sum())
            runs[str(c)] = {"steps": c, "seconds": elapsed, "relative_l1_vs_path": err}
            write_json(result_file, result)
        result["settings"] = {"integrator": str(integ), "transport_sampler": str(integ.transport_sampler),
                              "patches": integ.atlas.count, "display_spp": spp,
                              "sampler_values_per_step": integ.values_per_step}
        write_json(result_file, result)

    rows = [(f"stochastic iteration, {r['steps']} steps", f"{r['seconds']:.1f}", f"{r['relative_l1_vs_path']:.4f}")
            for r in runs.values()]
    rows.append((f"path, {result['path']['spp']} spp (reference)", f"{result['path']['seconds']:.1f}", "0"))
    figures = [Figure(out / f"si_{c}.png", f"Stochastic iteration with the default settings after {c} steps "
                      f"(one mi.render call per step; sRGB, clamped).") for c in checkpoints]
    figures.append(Figure(out / "path.png", f"Mitsuba's path tracer, {result['path']['spp']} spp, full depth."))
    settings = result.get("settings", {})
    text = ("The Cornell box of mi.cornell_box() as XML, rendered by <integrator type=\"stochastic_iteration\"> "
            f"with its defaults ({settings.get('integrator', '')}; transport sampler "
            f"{settings.get('transport_sampler', '').splitlines()[0] if settings else ''}; "
            f"{settings.get('patches', '?')} patches). The image shows each visible patch's mean radiance: "
            "the blotches are the noise of the iterates' mean, which fades as steps accumulate. "
            "Times include the one-off JIT compilation of the first step.")
    return [Section("Cornell box: stochastic iteration against path tracing", text, figures,
                    [Table("Images and their relative L1 error against the path image",
                           ("image", "seconds", "relative L1 vs path"), rows)])]
