"""Save and load the state of a ``stochastic_iteration`` integrator, and
export its patch solution.

:func:`save_state` writes one ``.npz`` (atomically) from the integrator's
public API: the iteration's state (``integrator.iteration.state()``: the
iterate ``L_m`` in float32, the float64 sum of the kept iterates, the step
count), the integrator's settings (``integrator.settings``) with the
transport sampler's identity, a hash of the patch atlas (patch count,
areas, reflectances, emission) and the transport sampler's position.

The sampler's position: a sampler with a public ``state`` (si-mitsuba's
samplers: a tagged dict ``{"generator", "params", ...}``) is saved as that
state (its top-level numpy arrays as ``.npz`` entries ``sampler.<key>``,
the rest as JSON) and restored by ``sampler.state = saved``; its identity
is its type, sample count, generator and parameters. A sampler without
one (Mitsuba's ``independent``) is identified by its type name and sample
count, and :func:`load_state` fast-forwards it by replaying each step's
draws (``operator.draw`` then ``advance()``, exactly what a step takes,
without the line walk) from ``seed(0, 1)``, as the integrator seeds it.
Either way the next ``values_per_step`` values of a clone of the sampler
are checked against those saved: a continuation after loading is
bit-identical to one that never stopped. A ``truerandom`` sampler reading
the operating system's entropy cannot be restored; it is loaded without
either and the result says ``exact: False``.

:func:`export_textures` writes the patch solution per shape and layer as
EXR images (analytic shapes: their ``n_v x n_u`` grid; meshes: one row per
triangle, its sub-triangles along the row in the atlas's order, padded
with zeros where a triangle has fewer), and the whole solution as
``solution.npz`` (radiance, areas, the patch's shape, the atlas hash).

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

from ..checks import check_int
from ..errors import StateError
from ..files import atomic_write
from .images import write_exr

__all__ = ["FORMAT", "StateError", "atlas_hash", "export_textures", "load_solution", "load_state", "save_state"]

FORMAT = "si_mitsuba.integrator_state/2"

# Replaying a sampler without a public state (load_state) draws each saved step's values again:
# measured about 2700 steps a second on the Cornell box; a file of more steps than the limit is refused.
REPLAY_STEPS_PER_SECOND = 2700
REPLAY_LIMIT = 200_000  # about 74 s

# Generators whose stream cannot be replayed (os.urandom without a file).
_UNREPLAYABLE = ("truerandom",)

# The .npz entries of the sampler's numpy state: "sampler.<key>".
_SAMPLER_PREFIX = "sampler."


# ------------------------------------------------------------ the integrator and its sampler
def _iteration(integrator, scene, who: str):
    """The integrator's iteration for ``scene``, or a StateError."""
    if not hasattr(integrator, "settings") or not hasattr(integrator, "iteration"):
        raise StateError(f"{who}: not a stochastic_iteration integrator ({type(integrator).__name__})")
    if integrator.iteration is None or not integrator.prepared_for(scene):
        raise StateError(
            f"{who}: the integrator's state belongs to another scene or to none (step it on this scene first)"
        )
    return integrator.iteration


def _sampler_type(sampler) -> str:
    """The sampler's type: its Python class, or Mitsuba's class name for a built-in plugin."""
    import mitsuba as mi

    return sampler.class_name() if type(sampler) is mi.Sampler else type(sampler).__name__


def _has_state(sampler) -> bool:
    return hasattr(sampler, "state")


def _sampler_identity(sampler) -> dict:
    """What must match for a saved sampler position to apply: its type and
    sample count, and with a public ``state`` its generator and parameters."""
    identity = {"type": _sampler_type(sampler), "sample_count": int(sampler.sample_count())}
    if _has_state(sampler):
        state = sampler.state
        identity["generator"] = state.get("generator")
        identity["params"] = _jsonable(state.get("params"))
    return identity


def _settings(integrator) -> dict:
    if not hasattr(integrator, "settings"):
        raise StateError(f"not a stochastic_iteration integrator ({type(integrator).__name__})")
    return {"integrator": integrator.settings.as_dict(), "sampler": _sampler_identity(integrator.transport_sampler)}


def _generator(sampler) -> str:
    return getattr(sampler, "generator", _sampler_type(sampler))


def _replayable(sampler) -> bool:
    return not (_generator(sampler) in _UNREPLAYABLE and getattr(sampler, "path", None) is None)


def _jsonable(value):
    """``value`` with numpy scalars and arrays below the top level as Python values."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _split_sampler_state(state: dict) -> tuple[dict, dict]:
    """A sampler state as (JSON part, {npz entry: array}) for its top-level numpy arrays."""
    plain, arrays = {}, {}
    for k, v in state.items():
        if isinstance(v, np.ndarray):
            arrays[_SAMPLER_PREFIX + str(k)] = v
        else:
            plain[str(k)] = _jsonable(v)
    return plain, arrays


def _join_sampler_state(plain: dict, data: dict) -> dict:
    state = dict(plain)
    for k in data:
        if k.startswith(_SAMPLER_PREFIX):
            state[k[len(_SAMPLER_PREFIX) :]] = data[k]
    return state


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


def _check_count(values_per_step: int) -> int:
    """How many next values to check after a restore: what every step takes
    at least (two: a direction of the paper's one-direction step; ``combined``
    reports the most a step can take), so the check never reads past a
    one-step block of the sampler."""
    return min(int(values_per_step), 2)


# ------------------------------------------------------------ a state file's fields
def _duration(seconds: float) -> str:
    for unit, scale in (("days", 86400), ("hours", 3600), ("minutes", 60)):
        if seconds >= 2 * scale:
            return f"{seconds / scale:.1f} {unit}"
    return f"{seconds:.0f} s"


def _check_fields(meta: dict, data: dict, path: Path) -> None:
    """Refuse a state file whose fields do not have the types, shapes and
    finite values :func:`save_state` writes: a StateError naming the file
    and the field (the file's format tag alone does not vouch for them)."""

    def bad(field: str, why: str) -> StateError:
        return StateError(f"load_state: {path}: field {field!r} {why}")

    def need(field, types, what):
        if field not in meta:
            raise bad(field, "is missing (a damaged or hand-made file)")
        value, types = meta[field], types if isinstance(types, tuple) else (types,)
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise bad(field, f"must be {what}, got {value!r} ({type(value).__name__})")
        return value

    settings = need("settings", dict, "a dict of the integrator's and sampler's settings")
    for part in ("integrator", "sampler"):
        if not isinstance(settings.get(part), dict):
            raise bad("settings", f"lacks its {part!r} part (a dict), got {settings.get(part)!r}")
    need("atlas_hash", str, "a string")
    for field, lo in (("patches", 0), ("iterations", 0), ("values_per_step", 0)):
        check_int(need(field, int, "an integer"), f"load_state: {path}: field {field!r}", lo, error=StateError)
    need("replayable", bool, "true or false")
    if need("sampler_state", (dict, type(None)), "a dict or null") is not None and not meta["replayable"]:
        raise bad("sampler_state", "is set, but the file says its sampler is not replayable")
    extra_keys = need("extra_keys", list, "a list of entry names")
    if "auto" in meta and not isinstance(meta["auto"], dict):
        raise bad("auto", f"must be a dict (the burn-in rule's state), got {meta['auto']!r}")

    def array(key, float_kind=True, finite=True):
        if key not in data:
            raise bad(key, "is missing (a damaged or hand-made file)")
        a = data[key]
        if float_kind and a.dtype.kind != "f":
            raise bad(key, f"must hold floating-point numbers, got dtype {a.dtype}")
        if finite and float_kind and not np.all(np.isfinite(a)):
            n = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
            raise bad(key, f"holds {n} non-finite values (NaN or infinite)")
        return a

    size = None
    for key in ("current", "total", *(k for k in _DIRECT_KEYS[:2] if k in data)):
        a = array(key)
        if a.ndim != 2 or a.shape[0] != 3 or (size is not None and a.shape[1] != size):
            want = "(3, P)" if size is None else f"(3, {size})"
            raise bad(key, f"has shape {a.shape}, expected {want}")
        size = a.shape[1]
    nv = array("next_values")
    if nv.shape != (meta["values_per_step"],) or np.any((nv < 0) | (nv > 1)):
        raise bad("next_values", f"must hold {meta['values_per_step']} values in [0, 1], got {nv.tolist()!r}")
    for key in ("auto_snapshot", "auto_direct_snapshot"):
        if key in data:
            a = array(key)
            if a.ndim != 2 or a.shape[0] != 3 or a.shape[1] not in (0, size):
                raise bad(key, f"has shape {a.shape}, expected (3, 0) or (3, {size})")
    if "auto" in meta and "auto_snapshot" not in data:
        raise bad("auto_snapshot", "is missing (the file has a burn-in rule's state)")
    for key in extra_keys:
        if not isinstance(key, str) or key not in data:
            raise bad("extra_keys", f"names {key!r}, which the file does not hold")
    if "extra_json" not in data:
        raise bad("extra_json", "is missing (a damaged or hand-made file)")


# ------------------------------------------------------------ save and load
# The iteration's direct part (StochasticIteration with direct: the smooth display).
_DIRECT_KEYS = ("direct_current", "direct_total", "auto_direct_snapshot")


def _control(integrator):
    """The integrator's control variate, or None (its operator has none)."""
    from ..transport.operators.control import ControlVariate

    operator = integrator.operator
    return operator if isinstance(operator, ControlVariate) else None


def save_state(integrator, scene, path: Path | str, extra: dict | None = None) -> Path:
    """Write the integrator's state for ``scene`` to ``path`` (.npz,
    atomically). ``extra``: the caller's own data to keep with it (a dict
    of JSON-able values under ``"json"`` and numpy arrays under any other
    key), returned by :func:`load_state`."""
    it = _iteration(integrator, scene, "save_state")
    sampler = integrator.transport_sampler
    state = it.state()
    meta = {
        "format": FORMAT,
        "settings": _settings(integrator),
        "atlas_hash": atlas_hash(integrator.atlas),
        "patches": int(integrator.atlas.count),
        "iterations": state["iterations"],
        "generator": _generator(sampler),
        "replayable": _replayable(sampler),
        "values_per_step": _check_count(integrator.values_per_step),
        "sampler_state": None,
        "pace": getattr(integrator, "pace", None),
    }
    arrays = {
        "current": state["current"],
        "total": state["total"],
        "next_values": _next_values(sampler, meta["values_per_step"]),
    }
    if "auto" in state:  # burn_in = "auto": the rule's own state (a resumed run decides alike)
        meta["auto"] = state["auto"]
        arrays["auto_snapshot"] = state["auto_snapshot"]
    for key in _DIRECT_KEYS:  # the direct part (display smooth), where the iteration keeps one
        if key in state:
            arrays[key] = state[key]
    control = _control(integrator)
    if control is not None:  # its escape stream and learned sums
        meta["control"], arrays["control_sums"] = control.state()
    if meta["replayable"] and _has_state(sampler):
        meta["sampler_state"], sampler_arrays = _split_sampler_state(sampler.state)
        arrays.update(sampler_arrays)
    extra = dict(extra or {})
    extra_json = extra.pop("json", None)
    for k, v in extra.items():
        if (
            k in arrays
            or k in ("meta", "extra_json", "auto_snapshot", "control_sums", *_DIRECT_KEYS)
            or k.startswith(_SAMPLER_PREFIX)
        ):
            raise StateError(f"save_state: extra key {k!r} is reserved")
        arrays[k] = np.asarray(v)
    meta["extra_keys"] = sorted(extra)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), extra_json=np.array(json.dumps(extra_json)), **arrays)

    return atomic_write(path, write)


def load_state(integrator, scene, path: Path | str, *, max_replay_steps: int = REPLAY_LIMIT) -> dict:
    """Restore a state written by :func:`save_state` into ``integrator``
    (the same settings and transport sampler) for ``scene`` (the same
    patches). Returns ``{"iterations", "exact", "extra"}``; raises
    :class:`StateError` when the file, settings or scene do not match, a
    field has the wrong type, shape or a non-finite value, or a sampler
    without a public state would be replayed over more than
    ``max_replay_steps`` steps (the message gives the estimated time)."""
    max_replay_steps = check_int(max_replay_steps, "load_state: max_replay_steps", 0, error=StateError)
    path = Path(path)
    if not path.is_file():
        raise StateError(f"load_state: no state file {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k].copy() for k in z.files}
        meta = json.loads(str(data["meta"]))
    except Exception as e:  # a damaged or foreign file
        raise StateError(f"load_state: {path} is not a readable state file ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else meta
        raise StateError(f"load_state: {path} has format {found!r}, expected {FORMAT!r}")
    _check_fields(meta, data, path)
    settings = _settings(integrator)
    if meta["settings"] != settings:
        raise StateError(
            f"load_state: {path} was saved by an integrator with settings {meta['settings']}, this one has {settings}"
        )

    integrator.prepare(scene)
    atlas = integrator.atlas
    if int(atlas.count) != meta["patches"]:
        raise StateError(
            f"load_state: {path} holds {meta['patches']} patches, the scene's atlas has "
            f"{int(atlas.count)}: another scene or patch budget"
        )
    if atlas_hash(atlas) != meta["atlas_hash"]:
        raise StateError(
            f"load_state: {path} was saved for another scene (the atlas hash differs: areas, reflectances or emission)"
        )
    it = integrator.iteration
    steps = int(meta["iterations"])
    # Patches, then (in a scene with a medium) every voxel's direction bins.
    if data["current"].shape[-1] != it.size or data["total"].shape[-1] != it.size:
        raise StateError(
            f"load_state: {path} holds {data['current'].shape[-1]} values per channel, the "
            f"integrator's state for this scene has {it.size}: another medium discretisation"
        )

    # ------------------------------------------------------------ the sampler: its state, or a replay
    sampler = integrator.transport_sampler
    sampler.seed(0, 1)
    exact = bool(meta["replayable"])
    if exact:
        if meta["sampler_state"] is not None:
            try:
                sampler.state = _join_sampler_state(meta["sampler_state"], data)
            except (ValueError, TypeError, KeyError) as e:
                raise StateError(
                    f"load_state: the transport sampler refused the state saved in {path} ({e}): "
                    "another sampler or settings"
                ) from e
        else:
            if steps > max_replay_steps:
                raise StateError(
                    f"load_state: {path} holds {steps} steps of a transport sampler without a public state "
                    f"({meta['settings']['sampler']['type']}), which is restored by replaying every step's "
                    f"draws: about {_duration(steps / REPLAY_STEPS_PER_SECOND)} at about "
                    f"{REPLAY_STEPS_PER_SECOND} steps a second, more than the limit of {max_replay_steps} steps; "
                    "use one of si-mitsuba's samplers (they save their state), or pass a larger max_replay_steps"
                )
            operator = integrator.operator
            for _ in range(steps):
                operator.draw(sampler)
                sampler.advance()
        got = _next_values(sampler, int(meta["values_per_step"]))
        if not np.array_equal(got, data["next_values"]):
            raise StateError(
                f"load_state: after {steps} steps the transport sampler's next values "
                f"{got.tolist()} differ from the saved {data['next_values'].tolist()}: its settings "
                "(seed) differ, or another version"
            )

    # ------------------------------------------------------------ the iterate and the float64 sum
    restored = {"iterations": steps, "current": data["current"], "total": data["total"]}
    if "auto" in meta:
        restored.update(auto=meta["auto"], auto_snapshot=data["auto_snapshot"])
    restored.update({key: data[key] for key in _DIRECT_KEYS if key in data})
    it.set_state(restored)
    control = _control(integrator)
    if control is not None:
        if "control" not in meta or "control_sums" not in data:
            raise StateError(
                f"load_state: {path} holds no control variate state, which this integrator's operator needs"
            )
        try:
            control.set_state(meta["control"], data["control_sums"])
        except (ValueError, KeyError, TypeError) as e:
            raise StateError(f"load_state: the control variate state in {path} does not fit ({e})") from e
    extra = {k: data[k] for k in meta["extra_keys"]}
    extra["json"] = json.loads(str(data["extra_json"]))
    return {"iterations": steps, "exact": exact, "extra": extra}


# ------------------------------------------------------------ export of the patch solution


def _mesh_strip(values: np.ndarray, elem: np.ndarray) -> np.ndarray:
    """(triangles x max sub-triangles x 3): row t holds triangle t's patches."""
    tris, first = np.unique(elem, return_index=True)
    order = np.argsort(first)
    tris = tris[order]
    rows = [values[elem == t] for t in tris]
    width = max(len(r) for r in rows)
    img = np.zeros((len(rows), width, 3), np.float32)
    for k, r in enumerate(rows):
        img[k, : len(r)] = r
    return img


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def export_textures(integrator, scene, folder: Path | str) -> list[Path]:
    """Write the integrator's patch solution (its mean) as per-shape EXR
    textures and ``solution.npz`` into ``folder``; returns the files."""
    if getattr(integrator, "scene", None) is not scene or integrator.iteration is None:
        raise StateError("export_textures: the integrator has no solution for this scene (step it first)")
    folder = Path(folder)
    atlas = integrator.atlas
    L = integrator.patch_radiance()
    elem_all = np.asarray(atlas.patch_element())
    files = []
    for rec in atlas.shapes:
        for k, layer in enumerate(rec.layers):
            lo = rec.first + k * rec.count
            values = L[lo : lo + rec.count].astype(np.float32)
            if rec.type == "mesh":
                img = _mesh_strip(values, elem_all[lo : lo + rec.count])
                layout = "triangle rows x sub-triangle columns (zero padded)"
            else:
                nu, nv = rec.resolution
                img = values.reshape(nv, nu, 3)
                layout = "v rows x u columns"
            name = f"{rec.index:03d}_{_safe(rec.name)}_{layer}.exr"
            files.append(
                write_exr(
                    folder / name,
                    img,
                    {
                        "si_mitsuba.shape": rec.name,
                        "si_mitsuba.shape_index": rec.index,
                        "si_mitsuba.layer": layer,
                        "si_mitsuba.first_patch": lo,
                        "si_mitsuba.patches": rec.count,
                        "si_mitsuba.layout": layout,
                        "si_mitsuba.iterations": integrator.iterations,
                    },
                )
            )
    meta = {
        "atlas_hash": atlas_hash(atlas),
        "iterations": int(integrator.iterations),
        "settings": _settings(integrator),
    }

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                radiance=L,
                areas=integrator.patch_areas(),
                shape=atlas.patch_shape(),
                meta=np.array(json.dumps(meta)),
            )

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
        atlas = getattr(integrator, "atlas", None)
        if atlas is None:
            raise StateError("load_solution: the integrator has no atlas (no scene yet: call step(scene) first)")
        if L.shape[0] != int(atlas.count):
            raise StateError(f"load_solution: {path} holds {L.shape[0]} patches, the atlas has {int(atlas.count)}")
        if meta["atlas_hash"] != atlas_hash(atlas):
            raise StateError(f"load_solution: {path} belongs to another scene (atlas hash differs)")
    return L
