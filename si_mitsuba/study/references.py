"""Path-traced references and Mitsuba ``path``'s error curve (docs/design.md
section 6).

:func:`path_reference` renders a scene file with Mitsuba's ``path``
integrator (``max_depth`` -1 by default) and caches the image as EXR with
its settings in the header: spp, seed, variant, max_depth, sensor, render
time, the Mitsuba version, a SHA-256 of the scene file (and of the files it
names by ``filename``) and of the XML parameters given to ``load_file``. A
cached file is reused only when every one of these matches; otherwise the
image is rendered again; so is a cached file that is damaged or truncated
(its pixel checksum, :data:`images.CHECKSUM_ATTRIBUTE`, fails or it cannot be
decoded), with a warning naming it. High spp is rendered in passes of at most
``PASS_SPP`` samples per pixel (one ``mi.render`` each, seeds
``seed * 2^16 + pass``), averaged in float64, so memory stays bounded; a
tqdm bar shows long ones.

:func:`path_error_curve` measures ``path``'s relative L1 error against a
reference at a list of spp and its wall time (render only; a warm-up render
first takes the JIT compilation, reported apart), per seed: the curve the
studies plot beside stochastic iteration's error against time.

Usage::

    ref = path_reference("scenes/cornell_box.xml", spp=4096, cache_dir=out)
    curve = path_error_curve("scenes/cornell_box.xml", spps=(1, 4, 16),
                             seeds=range(4), reference=ref, out=out / "path_curve.json")
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checks import check_int
from ..errors import StudyError
from .images import read_exr, write_exr
from .metrics import relative_l1
from .output import read_json_if, write_json
from .timing import timed

# Samples per pixel of one mi.render call: bounds the wavefront (and memory).
PASS_SPP = 64
# A pass's seed is seed * SEED_STRIDE + pass index, so seeds never share passes.
SEED_STRIDE = 1 << 16
# Base seed of path_error_curve's warm-up render (no caller seed may equal it).
_WARM_UP_SEED = 2**32 // SEED_STRIDE - 1
# Reference renders longer than this many passes show a progress bar.
_PROGRESS_PASSES = 4
# Header attributes of a reference (prefix keeps them apart from others).
_PREFIX = "si_mitsuba."
_KEYS = ("spp", "seed", "variant", "max_depth", "sensor", "mitsuba_version", "scene_hash", "params_hash", "params")


class PathReferenceError(StudyError):
    """Bad argument or scene file for a reference (names it and why)."""


@dataclass
class Reference:
    """A path-traced reference image and where it came from."""

    image: np.ndarray  # H x W x 3 float32
    seconds: float  # render time when it was made (not load time)
    path: Path  # the cached EXR
    header: dict  # the EXR's settings (strings)


# ------------------------------------------------------------ hashing of what determines an image


def scene_hash(scene_file: Path | str) -> str:
    """SHA-256 of the scene file's bytes and of every file it names with a
    ``filename`` attribute (meshes, textures; resolved beside the scene)."""
    scene_file = Path(scene_file)
    if not scene_file.is_file():
        raise PathReferenceError(f"scene_file {scene_file} does not exist")
    data = scene_file.read_bytes()
    h = hashlib.sha256(data)
    text = data.decode("utf-8", errors="replace")
    for name in sorted(set(re.findall(r'name="filename"\s+value="([^"$]+)"', text))):
        dep = scene_file.parent / name
        h.update(name.encode())
        h.update(dep.read_bytes() if dep.is_file() else b"<missing>")
    return h.hexdigest()


def params_text(params) -> str:
    if params is None:
        return "{}"
    if not isinstance(params, dict):
        raise PathReferenceError(f"params must be a dict of XML parameters, got {type(params).__name__}")
    for k, v in params.items():
        if not isinstance(k, str) or not isinstance(v, (str, int, float, bool)):
            raise PathReferenceError(f"params entry {k!r}: {v!r} must map a string to a str/int/float/bool")
    return json.dumps({k: params[k] for k in sorted(params)}, sort_keys=True)


def _check_int(name, value, minimum):
    return check_int(value, name, minimum, error=PathReferenceError)


def _check_seed(name, value):
    # The largest base seed is kept for the warm-up render of path_error_curve.
    value = _check_int(name, value, 0)
    if value >= _WARM_UP_SEED:
        raise PathReferenceError(
            f"{name} must be below {_WARM_UP_SEED} (passes use seed * {SEED_STRIDE} + pass), got {value}"
        )
    return value


def _settings(scene_file, spp, seed, params, max_depth, sensor) -> dict:
    import mitsuba as mi

    spp = _check_int("spp", spp, 1)
    seed = _check_seed("seed", seed)
    if -(-spp // PASS_SPP) > SEED_STRIDE:
        raise PathReferenceError(f"spp {spp} needs more than {SEED_STRIDE} passes")
    if isinstance(max_depth, bool) or not isinstance(max_depth, (int, np.integer)) or max_depth < -1:
        raise PathReferenceError(f"max_depth must be an integer >= -1, got {max_depth!r}")
    sensor = _check_int("sensor", sensor, 0)
    ptext = params_text(params)
    return {
        "spp": str(spp),
        "seed": str(seed),
        "variant": mi.variant(),
        "max_depth": str(int(max_depth)),
        "sensor": str(sensor),
        "mitsuba_version": mi.__version__,
        "scene_hash": scene_hash(scene_file),
        "params_hash": hashlib.sha256(ptext.encode()).hexdigest(),
        "params": ptext,
    }


# ------------------------------------------------------------ rendering


def load_scene(scene_file: Path | str, params=None):
    """``mi.load_file`` with the XML parameters ``params`` (a dict)."""
    import mitsuba as mi

    import si_mitsuba  # noqa: F401  (registers the plugins the XML may name)

    scene_file = Path(scene_file)
    if not scene_file.is_file():
        raise PathReferenceError(f"scene_file {scene_file} does not exist")
    params_text(params)

    def xml(v):
        return ("true" if v else "false") if isinstance(v, bool) else str(v)

    return mi.load_file(str(scene_file), **{k: xml(v) for k, v in (params or {}).items()})


def path_integrator(max_depth: int = -1):
    import mitsuba as mi

    return mi.load_dict({"type": "path", "max_depth": int(max_depth)})


def render_path(
    scene, integrator, spp: int, seed: int = 0, sensor: int = 0, progress: bool | None = None
) -> tuple[np.ndarray, float]:
    """``(image H x W x 3 float32, seconds)``: ``spp`` samples per pixel of
    ``integrator`` in passes of at most :data:`PASS_SPP`, averaged in
    float64 with weights by the pass's spp. ``seconds`` is the rendering
    time (each pass evaluated and synchronised)."""
    import mitsuba as mi

    spp = _check_int("spp", spp, 1)
    if seed != _WARM_UP_SEED:
        seed = _check_seed("seed", seed)
    sensors = scene.sensors()
    if not 0 <= sensor < len(sensors):
        raise PathReferenceError(f"sensor {sensor} out of range: the scene has {len(sensors)} sensors")
    passes = [PASS_SPP] * (spp // PASS_SPP) + ([spp % PASS_SPP] if spp % PASS_SPP else [])
    if progress is None:
        progress = len(passes) > _PROGRESS_PASSES
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spp, unit="spp", desc="path reference", leave=False)
    total = None
    seconds = 0.0
    try:
        for k, n in enumerate(passes):
            img, dt = timed(
                lambda k=k, n=n: mi.render(
                    scene, sensor=sensors[sensor], integrator=integrator, seed=seed * SEED_STRIDE + k, spp=n
                )
            )
            seconds += dt
            a = np.asarray(img, dtype=np.float64)
            total = a * n if total is None else total + a * n
            if bar is not None:
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
    image = (total / spp).astype(np.float32)
    if image.ndim != 3 or image.shape[2] != 3:
        raise PathReferenceError(
            f"the sensor's film gives shape {image.shape}, "
            f"expected (H, W, 3) RGB (use an hdrfilm with rgb pixel format)"
        )
    if not np.isfinite(image).all():
        raise PathReferenceError("the path-traced image has non-finite values")
    return image, seconds


def _cache_file(cache_dir: Path, scene_file: Path, settings: dict) -> Path:
    key = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir / (f"{scene_file.stem}_path_spp{settings['spp']}_seed{settings['seed']}_{key}.exr")


def path_reference(
    scene_file: Path | str,
    *,
    spp: int,
    seed: int = 0,
    params=None,
    cache_dir: Path | str,
    max_depth: int = -1,
    sensor: int = 0,
    progress: bool | None = None,
) -> Reference:
    """Mitsuba ``path``'s image of ``scene_file`` at ``spp``, from the cache
    in ``cache_dir`` when a file with all the same settings is there (see the
    module docstring), else rendered and cached (atomically)."""
    scene_file = Path(scene_file)
    settings = _settings(scene_file, spp, seed, params, max_depth, sensor)
    cache_file = _cache_file(Path(cache_dir), scene_file, settings)
    wanted = {_PREFIX + k: v for k, v in settings.items()}
    cached = read_cached_image(cache_file, wanted)
    if cached is not None:
        image, header = cached
        return Reference(image, float(header[_PREFIX + "seconds"]), cache_file, header)

    scene = load_scene(scene_file, params)
    image, seconds = render_path(scene, path_integrator(max_depth), spp, seed, sensor, progress)
    header = dict(wanted)
    header[_PREFIX + "seconds"] = repr(seconds)
    header[_PREFIX + "integrator"] = "path"
    header[_PREFIX + "scene_file"] = str(scene_file)
    write_exr(cache_file, image, header)
    return Reference(image, seconds, cache_file, header)


def read_cached_image(path: Path, wanted: dict) -> tuple[np.ndarray, dict] | None:
    """``(image, header)`` of the cached EXR ``path`` when it is there, reads
    back whole with its pixel checksum, and its header holds every entry of
    ``wanted`` and a render time; else ``None`` (the caller renders again).
    A file that is there but damaged or truncated is named in a warning."""
    from .images import ImageError
    from .output import warn

    path = Path(path)
    if not path.is_file():
        return None
    try:
        image, header = read_exr(path)
    except ImageError as e:
        warn(f"cached image unusable, rendering it again: {e}")
        return None
    if any(header.get(k) != v for k, v in wanted.items()) or _PREFIX + "seconds" not in header:
        return None
    return image, header


# ------------------------------------------------------------ error against spp and time


def path_error_curve(
    scene_file: Path | str,
    spps=tuple(2**k for k in range(11)),
    seeds=range(4),
    reference=None,
    *,
    params=None,
    max_depth: int = -1,
    sensor: int = 0,
    out: Path | str | None = None,
) -> dict:
    """Mitsuba ``path``'s relative L1 error against ``reference`` (a
    :class:`Reference` or an H x W x 3 array) at each spp of ``spps``, per
    seed of ``seeds``, with its render time.

    The seeds must differ from the reference's (checked when ``reference``
    is a :class:`Reference`): the same seed renders the same passes, and the
    error would be correlated with the reference's own noise.

    Returns a dict: ``spp`` (list), ``seeds``, ``error[i][s]`` and
    ``seconds[i][s]`` (spp i, seed s), ``median_error`` and ``median_seconds``
    per spp, ``compile_seconds`` (the warm-up render at 1 spp: it includes
    the JIT compilation unless Dr.Jit's kernel cache already holds the
    kernels), and the settings. With ``out`` it is written there
    as JSON (atomically) and a later call with the same settings returns the
    file's content instead of rendering again.
    """
    if reference is None:
        raise PathReferenceError("reference must be given (a Reference or an H x W x 3 array)")
    ref_image = reference.image if isinstance(reference, Reference) else np.asarray(reference)
    spps = [_check_int("spps entry", s, 1) for s in spps]
    seeds = [_check_seed("seeds entry", s) for s in seeds]
    if not spps or not seeds:
        raise PathReferenceError("spps and seeds must not be empty")
    if isinstance(reference, Reference) and reference.header.get(_PREFIX + "seed") in map(str, seeds):
        raise PathReferenceError(
            f"seeds {seeds} include the reference's seed "
            f"{reference.header[_PREFIX + 'seed']}: its passes would be reused"
        )
    settings = _settings(scene_file, 1, 0, params, max_depth, sensor)
    for k in ("spp", "seed"):
        settings.pop(k)
    settings["spps"], settings["seeds"] = spps, seeds
    settings["reference_sha256"] = hashlib.sha256(
        np.ascontiguousarray(ref_image, dtype=np.float32).tobytes()
    ).hexdigest()
    cached = read_json_if(out, settings) if out is not None else None
    if cached is not None:
        return cached

    scene = load_scene(scene_file, params)
    integrator = path_integrator(max_depth)
    _, compile_seconds = render_path(scene, integrator, 1, seed=_WARM_UP_SEED, sensor=sensor, progress=False)
    error = [[0.0] * len(seeds) for _ in spps]
    seconds = [[0.0] * len(seeds) for _ in spps]
    total = sum(spps) * len(seeds)
    from tqdm import tqdm

    with tqdm(
        total=total, unit="spp", desc="path error curve", leave=False, disable=total <= _PROGRESS_PASSES * PASS_SPP
    ) as bar:
        for i, spp in enumerate(spps):
            for j, seed in enumerate(seeds):
                image, t = render_path(scene, integrator, spp, seed, sensor, progress=False)
                if image.shape != ref_image.shape:
                    raise PathReferenceError(
                        f"reference shape {ref_image.shape} differs from the rendered image's {image.shape}"
                    )
                error[i][j] = relative_l1(image, ref_image)
                seconds[i][j] = t
                bar.update(spp)
    result = {
        "spp": spps,
        "seeds": seeds,
        "error": error,
        "seconds": seconds,
        "median_error": [float(np.median(e)) for e in error],
        "median_seconds": [float(np.median(s)) for s in seconds],
        "compile_seconds": compile_seconds,
        "settings": settings,
    }
    if out is not None:
        write_json(out, result)
    return result
