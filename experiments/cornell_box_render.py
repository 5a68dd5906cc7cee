"""Study: the Cornell box (scenes/cornell_box.xml) rendered by the
stochastic_iteration integrator with its default settings, beside Mitsuba's
`path` tracer on the same XML (as the paper's Fig. 4: after 100 steps and
after many).

Writes ``si_<steps>.exr/.png`` per checkpoint, ``path.exr/.png`` and
``result.json`` (settings, times, relative L1 error of each image against
the path image); a second run at the same scale reuses what is there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.files import atomic_write
from si_mitsuba.study.output import read_json_or_none, write_json
from si_mitsuba.study.report import Figure, Section, Table
from si_mitsuba.study.runner import signature
from si_mitsuba.study.scaffold import Scale
from si_mitsuba.study.timing import timed

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"


@dataclass(frozen=True)
class RenderScale(Scale):
    """The study's scale: the step counts whose images are kept, path's spp."""

    checkpoints: tuple
    path_spp: int


QUICK = RenderScale(checkpoints=(100, 400), path_spp=512)
FULL = RenderScale(checkpoints=(100, 1000), path_spp=4096)


def _save(image, path: Path) -> None:
    import mitsuba as mi

    from si_mitsuba.study.images import write_exr

    write_exr(path.with_suffix(".exr"), np.asarray(image))
    # Tone mapping: sRGB curve, clamped to [0, 1].
    atomic_write(path.with_suffix(".png"), lambda tmp: mi.util.write_bitmap(str(tmp), image, write_async=False))


def _path_image(out: Path):
    """The saved path image, or None when it is missing or damaged (warned)."""
    from si_mitsuba.study.images import ImageError, read_exr
    from si_mitsuba.study.output import warn

    file = out / "path.exr"
    if not file.is_file():
        return None
    try:
        return read_exr(file)[0]
    except ImageError as e:
        warn(f"{e}; rendering it again")
        return None


def run(out: Path, full: bool) -> list[Section]:
    import mitsuba as mi

    import si_mitsuba  # noqa: F401

    sc = FULL if full else QUICK
    checkpoints = sc.checkpoints
    result_file = out / "result.json"
    # Reused only when written at this scale (signature) and readable.
    sig = signature(sc, {"scene": SCENE.name})
    result = read_json_or_none(result_file) or {}
    if result.get("signature") != sig:
        result = {"signature": sig}

    scene = mi.load_file(str(SCENE))
    integ = scene.integrator()
    integ.display = "patch"  # the paper's display (Fig. 4: each hit shows its patch's mean)
    spp = scene.sensors()[0].sampler().sample_count()

    ref = _path_image(out) if "path" in result else None
    if ref is None:
        path = mi.load_dict({"type": "path", "max_depth": -1})
        image, seconds = timed(lambda: mi.render(scene, integrator=path, spp=sc.path_spp))
        _save(image, out / "path")
        result["path"] = {"spp": sc.path_spp, "max_depth": -1, "seconds": seconds}
        write_json(result_file, result)
        ref = _path_image(out)

    runs = result.setdefault("stochastic_iteration", {})
    if any(str(c) not in runs for c in checkpoints):
        # One continuous run; the images are its checkpoints (no resume
        # within the run: a short one, redone whole when incomplete).
        runs.clear()
        elapsed, done = 0.0, 0
        for c in checkpoints:
            image, seconds = timed(lambda n=c - 1 - done: integ.step(scene, n) or mi.render(scene))  # the c-th step
            elapsed += seconds
            done = c
            _save(image, out / f"si_{c}")
            err = float(np.abs(np.asarray(image) - ref).sum() / np.abs(ref).sum())
            runs[str(c)] = {"steps": c, "seconds": elapsed, "relative_l1_vs_path": err}
            write_json(result_file, result)
        result["settings"] = {
            "integrator": str(integ),
            "transport_sampler": str(integ.transport_sampler),
            "patches": integ.atlas.count,
            "display_spp": spp,
            "sampler_values_per_step": integ.values_per_step,
        }
        write_json(result_file, result)

    rows = [
        (f"stochastic iteration, {r['steps']} steps", f"{r['seconds']:.1f}", f"{r['relative_l1_vs_path']:.4f}")
        for r in runs.values()
    ]
    rows.append((f"path, {result['path']['spp']} spp (reference)", f"{result['path']['seconds']:.1f}", "0"))
    figures = [
        Figure(
            out / f"si_{c}.png",
            f"Stochastic iteration with the default settings after {c} steps "
            f"(one mi.render call per step; sRGB, clamped).",
        )
        for c in checkpoints
    ]
    figures.append(Figure(out / "path.png", f"Mitsuba's path tracer, {result['path']['spp']} spp, full depth."))
    settings = result.get("settings", {})
    text = (
        'The Cornell box of mi.cornell_box() as XML, rendered by <integrator type="stochastic_iteration"> '
        f"with its defaults ({settings.get('integrator', '')}; transport sampler "
        f"{settings.get('transport_sampler', '').splitlines()[0] if settings else ''}; "
        f"{settings.get('patches', '?')} patches). The image shows each visible patch's mean radiance: "
        "the blotches are the noise of the iterates' mean, which fades as steps accumulate. "
        "Times include the one-off JIT compilation of the first step."
    )
    return [
        Section(
            "Cornell box: stochastic iteration against path tracing",
            text,
            figures,
            [
                Table(
                    "Images and their relative L1 error against the path image",
                    ("image", "seconds", "relative L1 vs path"),
                    rows,
                )
            ],
        )
    ]
