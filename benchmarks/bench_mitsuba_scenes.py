"""Mitsuba's own scene collection as an acceptance benchmark: every scene of
``mitsuba-renderer/mitsuba-data`` (``scenes/``, ``tests/scenes/``,
``docs/scenes/``; fragments and includes aside) loaded with its integrator
replaced by ``stochastic_iteration`` at its defaults, the film at most
``--res`` pixels on a side, classified as

* ``renders``: a finite image, with the kinds of its surfaces that are not
  diffuse (``delta``, ``glossy``, ``diffuse + glossy``: docs/design.md
  5.14-5.15; none: every surface diffuse); then its error against a path-traced
  reference (``path``, or ``volpath`` for a scene with a medium, both at
  ``max_depth`` -1, ``--ref-spp`` samples) after ``--seconds`` of steps: the
  mean's bias, the relative RMSE, the reference's own noise (from its two
  halves) and the equal-time ratio (our RMSE over ``path``'s at the spp that
  takes the same time);
  With ``--converge SECONDS``, a scene whose surfaces are all diffuse is
  also run ``SECONDS / 2`` more, and a twin solve of another seed
  ``SECONDS / 2``; then an image of each (``c0``, ``c1``: two solutions
  whose own noise is independent too) and two of ``path`` (``a``, ``b``),
  each at half of ``--converge-spp``, all of independent samples, give its
  *converged error*: the relative RMSE of the solution net of every
  image's and every solve's own noise, ``sqrt(mean((c0 - a) (c1 - b) +
  (c0 - b) (c1 - a)) / 2) / mean(ref)`` (the noise terms of the products
  have mean 0, so no noise is subtracted; a negative mean reads 0), and its
  resolution, ``sqrt(2 SE)`` of that mean (an error below it is not
  resolved), and the same over the pixels where no camera sample sees an
  emitter directly (where some do: a bright lamp's edge is the noisiest
  part of both images); ``a`` and ``b`` are the reference's two halves where
  ``--converge-spp`` is ``--ref-spp`` (the same seeds: independent of
  ours all the same);
* ``refused``: a ``SiMitsubaError`` (its message, which must name the culprit);
* ``crash``: any other exception (a defect);
* ``not loaded``: Mitsuba itself cannot load it in this variant (a spectral
  or polarized scene, a missing file of the collection).

Get the collection (the repository on GitHub; a few of its large files are
stored as absent blobs) and run:

    git clone https://github.com/mitsuba-renderer/mitsuba-data DATA_ROOT
    python benchmarks/bench_mitsuba_scenes.py DATA_ROOT [--only cbox,hello] [--seconds 6] [--res 64]
        [--ref-spp 1024] [--spp 64] [--converge 30 --converge-spp 2048] [--out table.md]

With ``--cache DIR`` the references' images are kept there (EXR, named by
a hash of the XML loaded, the integrator, spp and seed), so that a second
run, or one with ``--only`` the scenes to look at again, renders none of
them anew. The table is printed and, with ``--out FILE``, written as Markdown (a
refusal's whole message is printed, the table keeps its first 200
characters). ``surfaces``: ``diffuse``, ``delta`` or ``glossy`` (the atlas's
delta surfaces, glossy ones among them).
``--tiny`` runs this checkout's own two plates instead (the test suite's run).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import traceback
from pathlib import Path

import mitsuba as mi
import numpy as np

import si_mitsuba  # noqa: F401  (libLLVM, variant, plugins)
from si_mitsuba.errors import SiMitsubaError
from si_mitsuba.study.images import write_exr
from si_mitsuba.study.references import read_cached_image
from si_mitsuba.study.scaffold import load_integrator, sampler
from si_mitsuba.study.timing import step_for, timed
from si_mitsuba.transport.delta import KIND_NAMES
from si_mitsuba.transport.media.volume import scene_media

FOLDERS = ("scenes", "tests/scenes", "docs/scenes")
REPO = Path(__file__).resolve().parents[1]
SKIP = ("fragments", "include")
TWIN_SEED = 7  # the converged error's second solve (the first is the default sampler's)


def scene_files(root: Path, only: str | None):
    for folder in FOLDERS:
        if not (root / folder).is_dir():
            continue
        for path in sorted((root / folder).rglob("*.xml")):
            if any(part in SKIP for part in path.relative_to(root).parts) or path.name.startswith(".si_probe"):
                continue  # (a probe is another run's copy of a scene: load)
            if only is None or any(part in str(path.relative_to(root)) for part in only.split(",")):
                yield path


def film_size(text: str, name: str):
    """``(match, value)`` of the film's ``<integer name="width|height">``:
    its value, or that of the ``<default>`` its ``$name`` refers to (as
    ``scenes/cbox`` and ``matpreview`` give their size); None if neither is
    a number."""
    m = re.search(rf'<integer\s+name="{name}"\s+value="(\$?\w+)"', text)
    if m is None:
        return None
    value = m.group(1)
    if value.startswith("$"):
        d = re.search(rf'<default\s+name="{value[1:]}"\s+value="(\d+)"', text)
        value = d.group(1) if d else ""
    return (m, int(value)) if value.isdigit() else None


def small_film(text: str, res: int) -> str:
    """The scene's XML with its film at most ``res`` pixels on a side (the
    aspect kept; written as numbers where the scene gave ``$defaults``) and
    its integrator left to the caller."""
    w, h = film_size(text, "width"), film_size(text, "height")
    if not (w and h):
        return text
    (wm, W), (_, H) = w, h
    scale = min(1.0, res / max(W, H))
    nw, nh = max(1, round(W * scale)), max(1, round(H * scale))
    text = text[: wm.start(1)] + str(nw) + text[wm.end(1) :]
    hm, _ = film_size(text, "height")
    return text[: hm.start(1)] + str(nh) + text[hm.end(1) :]


# A scene's own integrator elements (the key of its references leaves them out: the peer replaces them, so
# scenes that differ in their integrator alone, as docs/scenes' integrator_depth_*, share their references).
INTEGRATOR = re.compile(r"<integrator\b[^>]*/>|<integrator\b.*?</integrator>", re.S)
INCLUDE = re.compile(r'<include\s+filename="([^"]+)"\s*/>')
SCENE = re.compile(r"<scene\b[^>]*>")
DEFAULT = re.compile(r"<default\s[^>]*?name=\"([^\"]+)\"[^>]*/>")


def inlined(text: str, folder: Path) -> str:
    """The XML with its ``<include filename=...>`` elements replaced by the
    included scenes' children (so that a film set in an included file, as
    ``docs/scenes`` does, is seen by :func:`small_film`), their
    ``<default>`` elements moved to the top (a default holds from where it
    is declared); an include that cannot be read is left to Mitsuba."""
    defaults, top = {}, folder

    def body(text: str, folder: Path, depth: int) -> str:
        def child(match):
            file = folder / match.group(1)
            if not file.is_file():  # (Mitsuba's resolver also looks beside the scene file itself)
                file = top / match.group(1)
            if depth > 8 or not file.is_file():
                return match.group(0)
            inner = file.read_text()
            opening = SCENE.search(inner)
            if opening is None:
                return match.group(0)
            inner = inner[opening.end() : inner.rfind("</scene>")]
            for d in DEFAULT.finditer(inner):
                defaults.setdefault(d.group(1), d.group(0))
            return body(DEFAULT.sub("", inner), file.parent, depth + 1)

        return INCLUDE.sub(child, text)

    text = body(text, folder, 0)
    opening = SCENE.search(text)
    own = {d.group(1) for d in DEFAULT.finditer(text)}
    hoisted = "".join(f"\n    {d}" for name, d in defaults.items() if name not in own)
    if opening is None or not hoisted:
        return text
    return text[: opening.end()] + hoisted + text[opening.end() :]


def load(path: Path, res: int):
    """``(scene, text)``: the scene with a small film (a copy of the XML
    beside it, its includes inlined, so that its relative paths resolve) and
    that XML's text, or raises what Mitsuba raised."""
    probe = path.with_name(f".si_probe_{os.getpid()}_{path.name}")  # (runs side by side do not collide)
    text = small_film(inlined(path.read_text(), path.parent), res)
    probe.write_text(text)
    try:
        return mi.load_file(str(probe)), text
    finally:
        probe.unlink()


class Peer:
    """The reference integrator of a scene (``path``, or ``volpath`` with a
    medium, at ``max_depth`` -1) and its images, kept in ``cache`` (a
    folder, or None) as EXR files whose header names the scene's XML (a hash
    of the text loaded, its own integrator left out), the integrator, spp,
    seed and Mitsuba's version: a second run of the benchmark renders none
    of them again."""

    def __init__(self, scene, text: str = "", cache: Path | None = None):
        self.scene, self.cache = scene, cache
        self.name = "volpath" if has_medium(scene) else "path"
        self.integrator = mi.load_dict({"type": self.name, "max_depth": -1})
        self.key = hashlib.sha256(INTEGRATOR.sub("", text).encode()).hexdigest()[:16]

    def image(self, spp: int, seed: int) -> np.ndarray:
        wanted = {
            "bench.scene": self.key,
            "bench.integrator": self.name,
            "bench.spp": str(spp),
            "bench.seed": str(seed),
            "bench.mitsuba": mi.__version__,
        }
        file = None if self.cache is None else self.cache / f"{self.key}_{self.name}_{spp}_{seed}.exr"
        cached = None if file is None else read_cached_image(file, wanted)
        if cached is not None:
            return cached[0][..., :3]
        render = lambda: np.asarray(mi.render(self.scene, integrator=self.integrator, spp=spp, seed=seed))
        image, seconds = timed(render)
        image = np.asarray(image, dtype=np.float32)[..., :3]
        if file is not None:
            file.parent.mkdir(parents=True, exist_ok=True)
            write_exr(file, image, {**wanted, "si_mitsuba.seconds": repr(seconds)})
        return image


def has_medium(scene) -> bool:
    return scene_media(scene)[0] is not None


def rmse(a, b, scale):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)) / scale) if scale > 0 else float("nan")


def surfaces(atlas) -> str:
    """``diffuse``, or the kinds of the scene's non-diffuse surfaces (``delta``, ``glossy``, ``mixed``)."""
    kinds = sorted({s.kind for s in atlas.delta.shapes}) if atlas.delta is not None else []
    return ", ".join(KIND_NAMES[k] for k in kinds) or "diffuse"


def converged_error(ours, refs, scale: float, keep=None) -> tuple[float, float]:
    """``(error, resolution)`` of two images of ours and two references,
    all of independent samples (module docstring): the relative RMSE of what
    they share, from the cross products of their differences (over the
    pixels ``keep`` (H x W booleans) where given)."""
    (c0, c1), (a, b) = ours, refs
    cross = 0.5 * ((c0 - a) * (c1 - b) + (c0 - b) * (c1 - a))
    if keep is not None:
        cross = cross[keep]
    mean, se = float(cross.mean()), float(cross.std() / np.sqrt(cross.size))
    return float(np.sqrt(max(mean, 0.0))) / scale, float(np.sqrt(2 * se)) / scale


def off_emitters(scene) -> np.ndarray | None:
    """The pixels where no camera sample sees an emitter directly (``path``
    at ``max_depth`` 1 gives them 0), or None where every pixel is such.
    An emitter seen directly is exact in both images, but the edge of a
    bright lamp, as a box filter's random positions cover more or less of
    it, gives the pixels there a noise that can hide the transport's error."""
    direct = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 1}), spp=64, seed=41))
    keep = np.all(direct[..., :3] == 0, axis=-1)
    return None if keep.all() or not keep.any() else keep


def measure(
    scene,
    seconds: float,
    ref_spp: int,
    spp: int,
    converge: float = 0.0,
    converge_spp: int = 0,
    settings=None,
    peer: Peer | None = None,
) -> dict:
    peer = Peer(scene) if peer is None else peer
    integ = load_integrator(**(settings or {}))
    steps, stepped = step_for(integ, scene, seconds, min_steps=4)
    ours, shown = timed(lambda: integ.render_mean(scene, spp=spp))
    spent = stepped + shown
    ours = np.asarray(ours)[..., :3]
    if not np.isfinite(ours).all():
        return {"class": "silent wrong", "note": "non-finite pixels"}
    half = max(ref_spp // 2, 1)
    a, b = peer.image(half, 11), peer.image(half, 12)
    ref = 0.5 * (a + b)
    scale = float(ref.mean())
    # path at equal time: spp from the time one sample per pixel takes
    _, t1 = timed(lambda: mi.render(scene, integrator=peer.integrator, spp=4, seed=13))
    spp = max(1, int(round(4 * spent / max(t1, 1e-9))))
    equal, _ = timed(lambda: mi.render(scene, integrator=peer.integrator, spp=min(spp, ref_spp), seed=14))
    ours_err = rmse(ours, ref, scale)
    path_err = rmse(np.asarray(equal)[..., :3], ref, scale)
    ref_noise = rmse(a, b, scale) / 2
    kind = surfaces(integ.atlas)
    converged = None
    if converge > 0 and kind == "diffuse":
        twin = load_integrator(sampler=sampler("pcg32", TWIN_SEED), **(settings or {}))
        more, _ = step_for(integ, scene, converge / 2, min_steps=1)
        steps += more
        step_for(twin, scene, converge / 2, min_steps=1)
        n = max(converge_spp // 2, 1)
        c = [np.asarray(solve.render_mean(scene, seed=21 + k, spp=n))[..., :3] for k, solve in enumerate((integ, twin))]
        r = [peer.image(n, 11 + k) for k in range(2)]  # (a and b again where n is their spp)
        scale = float(np.mean(r))
        converged = converged_error(c, r, scale)
        keep = off_emitters(scene)
        if keep is not None:
            converged += converged_error(c, r, scale, keep[..., None] & np.ones(3, bool))
    return {
        "class": "renders",
        "surfaces": kind,
        "converged": converged,
        "patches": int(integ.atlas.count),
        "steps": steps,
        "seconds": spent,
        "bias": float(ours.mean()) / scale - 1 if scale > 0 else float("nan"),
        "rmse": ours_err,
        "ref_noise": ref_noise,
        "path_spp": spp,
        "ratio": ours_err / path_err if path_err > 0 else float("nan"),
    }


def classify(path: Path, args) -> dict:
    try:
        scene, text = load(path, args.res)
    except Exception as e:  # Mitsuba's own refusal: another variant, a missing file
        return {"class": "not loaded", "note": str(e).splitlines()[0][:160]}
    try:
        peer = Peer(scene, text, args.cache)
        return measure(scene, args.seconds, args.ref_spp, args.spp, args.converge, args.converge_spp, args.set, peer)
    except SiMitsubaError as e:
        return {"class": "refused", "note": str(e).splitlines()[0][:200], "message": str(e)}
    except Exception as e:
        return {
            "class": "crash",
            "note": f"{type(e).__name__}: {str(e).splitlines()[0][:160]}",
            "tb": traceback.format_exc(),
        }


def row(name: str, r: dict) -> str:
    if r["class"] == "renders":
        converged = "" if r["converged"] is None else f"{r['converged'][0]:.1%} (res. {r['converged'][1]:.1%})"
        if r["converged"] is not None and len(r["converged"]) > 2:
            converged += f"; off the emitters {r['converged'][2]:.1%} (res. {r['converged'][3]:.1%})"
        return (
            f"| {name} | renders | {r['surfaces']} | {r['patches']} | {r['bias']:+.1%} | {r['rmse']:.1%} "
            f"| {r['ref_noise']:.1%} | {r['ratio']:.2f} ({r['path_spp']} spp) | {converged} | |"
        )
    return f"| {name} | {r['class']} | | | | | | | | {r.get('note', '').replace('|', '/')} |"


def setting(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of ``--set``: the value as an int or float where it reads as one."""
    name, _, value = text.partition("=")
    for kind in (int, float):
        try:
            return name, kind(value)
        except ValueError:
            pass
    return name, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, nargs="?", help="a checkout of mitsuba-data")
    ap.add_argument("--only", help="scenes whose path contains this (or one of these, comma-separated)")
    ap.add_argument("--seconds", type=float, default=6.0, help="our steps' wall time per scene")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--spp", type=int, default=64, help="our display's samples per pixel (its own noise)")
    ap.add_argument(
        "--converge",
        type=float,
        default=0.0,
        help="seconds more of steps for the converged error of scenes with diffuse surfaces (0: none)",
    )
    ap.add_argument("--converge-spp", type=int, help="spp of the converged error's images (default 4 x --ref-spp)")
    ap.add_argument(
        "--set",
        type=setting,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an integrator setting instead of its default (e.g. media_resolution=32); repeatable",
    )
    ap.add_argument("--out", type=Path)
    ap.add_argument("--cache", type=Path, help="a folder that keeps the references' images between runs")
    ap.add_argument("--tiny", action="store_true", help="this checkout's two plates, briefly")
    args = ap.parse_args()
    args.set = dict(args.set)
    if args.tiny:
        args.root, args.only, args.seconds, args.ref_spp, args.spp, args.res = REPO, "two_plates", 0.2, 8, 2, 16
        args.converge = 0.2
    elif args.root is None:
        ap.error("DATA_ROOT (a checkout of mitsuba-data) is needed without --tiny")
    if args.converge_spp is None:
        args.converge_spp = 4 * args.ref_spp
    if (args.root / "common").is_dir():
        # common/ on the file resolver's path: docs/scenes' include/sensor_scene.xml sets no <path>
        # and names common/'s textures and meshes as if it did.
        mi.file_resolver().append(str(args.root / "common"))

    lines = [
        "| scene | class | surfaces | patches | mean bias | rel. RMSE | reference noise | equal-time RMSE ratio "
        "| converged error | note |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    counts = {}
    for path in scene_files(args.root, args.only):
        name = str(path.relative_to(args.root))
        r = classify(path, args)
        counts[r["class"]] = counts.get(r["class"], 0) + 1
        lines.append(row(name, r))
        print(lines[-1], flush=True)
        if r["class"] == "crash":
            print(r["tb"], flush=True)
        if r["class"] == "refused":
            print(f"    refused: {r['message']}", flush=True)
    summary = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))
    print(summary)
    if args.out:
        args.out.write_text("\n".join(lines + ["", summary, ""]))


if __name__ == "__main__":
    main()
