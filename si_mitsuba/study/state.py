"""Save and load the state of a ``stochastic_iteration`` integrator, and
export its patch solution (issue 4, part 3).

:func:`save_state` writes one ``.npz`` (atomically): the iterate ``L_m``
(float32), the float64 sum of the kept iterates, the step count, the
integrator's settings, a hash of the patch atlas (patch count, areas,
reflectances, emission) and the transport sampler's position. The
sampler's position is kept as its description (``to_string``) and the
number of steps it has served; :func:`load_state` prepares the integrator
for the scene (its sampler seeded ``seed(0, 1)``, as the integrator does),
then fast-forwards the sampler by replaying each step's draws
(``operator.draw`` then ``advance()``, exactly what a step takes, without
the line walk), and checks the next ``values_per_step`` values of a clone
of the sampler against those saved: a continuation after loading is
bit-identical to one that never stopped. A ``truerandom`` sampler reading
the operating system's entropy cannot be replayed; it is loaded without
the fast-forward and the result says ``exact: False``.

:func:`export_textures` writes the patch solution per shape and layer as
EXR images (analytic shapes: their ``n_v x n_u`` grid; meshes: one row per
triangle, its sub-triangles along the row in the atlas's order, padded
with zeros where a triangle has fewer), and the whole solution as
``solution.npz`` (radiance, areas, the patch's shape, the atlas hash).

The integrator does not (yet) offer public accessors for its iterate or
its transport operator; this module reads ``_iteration`` (``current``,
``total``, ``iterations``), ``_operator`` (``draw``) and ``_prepare`` by
``getattr``, and fails with a clear error if they change.

Usage::

    save_state(integrator, scene, out / "run.state.npz", extra={"errors": errs})
    info = load_state(fresh_integrator, scene, out / "run.state.npz")
    errs = info["extra"]["errors"]
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from .images import write_exr
from .output import atomic_write

FORMAT = "si_mitsuba.integrator_state/1"

# Generators whose stream cannot be replayed (os.urandom without a file).
_UNREPLAYABLE = ("truerandom",)


class StateError(ValueError):
    """A state file that does not fit the integrator or scene, or is damaged."""


# ----------------------------------------------------------------------
# Internals of the integrator, in one place
# ----------------------------------------------------------------------

def _internal(integrator, name: str):
    value = getattr(integrator, name, None)
    if value is None:
        raise StateError(f"the integrator has no {name!r} (not a stochastic_iteration integrator, "
                         "or no scene yet: call step(scene) first)")
    return value


def _prepare(integrator, scene) -> None:
    prepare = getattr(integrator, "_prepare", None)
    if prepare is None:
        raise StateError("the integrator has no _prepare(scene): not a stochastic_iteration integrator")
    prepare(scene)


def _settings(integrator) -> dict:
    return {"strategy": integrator.strategy, "lines": int(integrator.lines), "patches": int(integrator.patches),
            "directions": int(integrator.directions), "offset": integrator.offset,
            "burn_in": int(integrator.burn_in), "gather": bool(integrator.gather),
            "shooting_probability": float(integrator.shooting_probability), "bound": float(integrator.bound),
            "media_directions": int(integrator.media_directions), "media_resolution": integrator.media_resolution,
            "media_phase_bins": int(integrator.media_phase_bins),
            "sampler": _sampler_text(integrator.transport_sampler)}


def _sampler_text(sampler) -> str:
    # The description without the seeding state (s, W) that changes with use.
    text = str(sampler).splitlines()[0]
    return text.split(", s=")[0].split(", not seeded")[0]


def _generator(sampler) -> str:
    return getattr(sampler, "generator", type(sampler).__name__)


def _replayable(sampler) -> bool:
    return not (_generator(sampler) in _UNREPLAYABLE and getattr(sampler, "path", None) is None)


def atlas_hash(atlas) -> str:
    """SHA-256 of the atlas's patch count, areas, reflectances and emission."""
    h = hashlib.sha256()
    h.update(str(int(atlas.count)).encode())
    h.update(np.ascontiguousarray(atlas.area64, dtype=np.float64).tobytes())
    for values in (atlas.rho, atlas.emission):
        h.update(np.ascontiguousarray(np.asarray(values), dtype=np.float32).tobytes())
    return h.hexdigest()


def _next_values(sampler, n: int) -> np.ndarray:
    """The sampler's next ``n`` values, drawn from a clone (the sampler itself
    does not move)."""
    other = sampler.clone()
    return np.array([float(np.asarray(other.next_1d())[0]) for _ in range(n)], dtype=np.float64)


def _check_count(values_per_step) -> int:
    """How many next values to check after a replay: what every step takes
    at least (``combined`` reports a pair: a directions and a shooting step),
    so the check never reads past a one-step block of the sampler."""
    return int(min(values_per_step)) if isinstance(values_per_step, tuple) else int(values_per_step)


def _color_numpy(c) -> np.ndarray:
    return np.stack([np.asarray(c[k]) for k in range(3)], axis=0)


# ----------------------------------------------------------------------
# Save and load
# ----------------------------------------------------------------------

def save_state(integrator, scene, path: Path | str, extra: dict | None = None) -> Path:
    """Write the integrator's state for ``scene`` to ``path`` (.npz,
    atomically). ``extra``: the caller's own data to keep with it (a dict
    of JSON-able values under ``"json"`` and numpy arrays under any other
    key), returned by :func:`load_state`."""
    it = _internal(integrator, "_iteration")
    if getattr(integrator, "_scene", None) is not scene:
        raise StateError("save_state: the integrator's state belongs to another scene "
                         "(step it on this scene first)")
    sampler = integrator.transport_sampler
    meta = {"format": FORMAT, "settings": _settings(integrator), "atlas_hash": atlas_hash(integrator.atlas),
            "patches": int(integrator.atlas.count), "iterations": int(it.iterations),
            "generator": _generator(sampler), "replayable": _replayable(sampler),
            "values_per_step": _check_count(integrator.values_per_step)}
    arrays = {"current": _color_numpy(it.current).astype(np.float32),
              "total": _color_numpy(it.total).astype(np.float64),
              "next_values": _next_values(sampler, meta["values_per_step"])}
    extra = dict(extra or {})
    extra_json = extra.pop("json", None)
    for k, v in extra.items():
        if k in arrays or k in ("meta", "extra_json"):
            raise StateError(f"save_state: extra key {k!r} is reserved")
        arrays[k] = np.asarray(v)
    meta["extra_keys"] = sorted(extra)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), extra_json=np.array(json.dumps(extra_json)), **arrays)

    return atomic_write(path, write)


def load_state(integrator, scene, path: Path | str) -> dict:
    """Restore a state written by :func:`save_state` into ``integrator``
    (the same settings and transport sampler) for ``scene`` (the same
    patches). Returns ``{"iterations", "exact", "extra"}``; raises
    :class:`StateError` when the file, settings or scene do not match."""
    import drjit as dr
    import mitsuba as mi

    path = Path(path)
    if not path.is_file():
        raise StateError(f"load_state: no state file {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k].copy() for k in z.files}
        meta = json.loads(str(data["meta"]))
    except Exception as e:  # a damaged or foreign file
        raise StateError(f"load_state: {path} is not a readable state file ({e})") from e
    if meta.get("format") != FORMAT:
        raise StateError(f"load_state: {path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta["settings"] != _settings(integrator):
        raise StateError(f"load_state: {path} was saved by an integrator with settings {meta['settings']}, "
                         f"this one has {_settings(integrator)}")

    _prepare(integrator, scene)
    atlas = integrator.atlas
    if int(atlas.count) != meta["patches"]:
        raise StateError(f"load_state: {path} holds {meta['patches']} patches, the scene's atlas has "
                         f"{int(atlas.count)}: another scene or patch budget")
    if atlas_hash(atlas) != meta["atlas_hash"]:
        raise StateError(f"load_state: {path} was saved for another scene (the atlas hash differs: "
                         "areas, reflectances or emission)")
    it = _internal(integrator, "_iteration")
    operator = _internal(integrator, "_operator")
    steps = int(meta["iterations"])
    # Patches, then (in a scene with a medium) every voxel's direction bins.
    size = dr.width(it.current)
    if data["current"].shape[-1] != size or data["total"].shape[-1] != size:
        raise StateError(f"load_state: {path} holds {data['current'].shape[-1]} values per channel, the "
                         f"integrator's state for this scene has {size}: another medium discretisation")

    # ---- the sampler: seeded as the integrator does, then replayed
    sampler = integrator.transport_sampler
    sampler.seed(0, 1)
    exact = bool(meta["replayable"])
    if exact:
        for _ in range(steps):
            operator.draw(sampler)
            sampler.advance()
        got = _next_values(sampler, int(meta["values_per_step"]))
        if not np.array_equal(got, data["next_values"]):
            raise StateError(f"load_state: the transport sampler replayed {steps} steps but its next values "
                             f"{got.tolist()} differ from the saved {data['next_values'].tolist()}: "
                             "another sampler, seed or version")

    # ---- the iterate and the float64 sum
    cur, tot = data["current"], data["total"]
    it.current = mi.Color3f(*(mi.Float(cur[k]) for k in range(3)))
    it.total = mi.Array3f64(*(mi.Float64(tot[k]) for k in range(3)))
    it.iterations = steps
    it._mean32 = None
    dr.eval(it.current, it.total)
    extra = {k: data[k] for k in meta["extra_keys"]}
    extra["json"] = json.loads(str(data["extra_json"]))
    return {"iterations": steps, "exact": exact, "extra": extra}


# ----------------------------------------------------------------------
# Export of the patch solution
# ----------------------------------------------------------------------

def _mesh_strip(values: np.ndarray, elem: np.ndarray) -> np.ndarray:
    """(triangles x max sub-triangles x 3): row t holds triangle t's patches."""
    tris, first = np.unique(elem, return_index=True)
    order = np.argsort(first)
    tris = tris[order]
    rows = [values[elem == t] for t in tris]
    width = max(len(r) for r in rows)
    img = np.zeros((len(rows), width, 3), np.float32)
    for k, r in enumerate(rows):
        img[k, :len(r)] = r
    return img


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def export_textures(integrator, scene, folder: Path | str) -> list[Path]:
    """Write the integrator's patch solution (its mean) as per-shape EXR
    textures and ``solution.npz`` into ``folder``; returns the files."""
    if getattr(integrator, "_scene", None) is not scene:
        raise StateError("export_textures: the integrator has no solution for this scene (step it first)")
    folder = Path(folder)
    atlas = integrator.atlas
    L = integrator.patch_radiance()
    elem_all = np.asarray(getattr(atlas, "_patch_elem"))
    files = []
    for rec in atlas.shapes:
        for k, layer in enumerate(rec.layers):
            lo = rec.first + k * rec.count
            values = L[lo:lo + rec.count].astype(np.float32)
            if rec.type == "mesh":
                img = _mesh_strip(values, elem_all[lo:lo + rec.count])
                layout = "triangle rows x sub-triangle columns (zero padded)"
            else:
                nu, nv = rec.resolution
                img = values.reshape(nv, nu, 3)
                layout = "v rows x u columns"
            name = f"{rec.index:03d}_{_safe(rec.name)}_{layer}.exr"
            files.append(write_exr(folder / name, img, {
                "si_mitsuba.shape": rec.name, "si_mitsuba.shape_index": rec.index, "si_mitsuba.layer": layer,
                "si_mitsuba.first_patch": lo, "si_mitsuba.patches": rec.count, "si_mitsuba.layout": layout,
                "si_mitsuba.iterations": integrator.iterations}))
    meta = {"atlas_hash": atlas_hash(atlas), "iterations": int(integrator.iterations),
            "settings": _settings(integrator)}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, radiance=L, areas=integrator.patch_areas(), shape=atlas.patch_shape(),
                     meta=np.array(json.dumps(meta)))

    files.append(atomic_write(folder / "solution.npz", write))
    return files


def load_solution(path: Path | str, integrator=None) -> np.ndarray:
    """The radiance (P x 3) of a ``solution.npz``; with ``integrator`` (on
    the scene) the atlas hash and patch count are checked."""
    path = Path(path)
    if not path.is_file():
        raise StateError(f"load_solution: no file {path}")
    with np.load(path, allow_pickle=False) as z:
        L, meta = z["radiance"].copy(), json.loads(str(z["meta"]))
    if integrator is not None:
        atlas = _internal(integrator, "atlas")
        if L.shape[0] != int(atlas.count):
            raise StateError(f"load_solution: {path} holds {L.shape[0]} patches, the atlas has {int(atlas.count)}")
        if meta["atlas_hash"] != atlas_hash(atlas):
            raise StateError(f"load_solution: {path} belongs to another scene (atlas hash differs)")
    return L
