"""The data of a Mitsuba object's textures and volumes (bitmaps, grid
volumes), read through ``mi.traverse``, and the check of all of it.

The values are the ones Mitsuba's own ``eval`` gives at the texels: Mitsuba
3.9 keeps an 8-bit bitmap as its raw codes (0-255, a ``TensorXu8``) and
converts them when it evaluates (sRGB to linear, or ``code / 255`` with
``raw``), so those are converted here the same way (:func:`texel_values`);
16-bit and float bitmaps are stored converted already (as float16 or
float32) and grids as float32.

The atlas and the volume elements evaluate materials at a limited set of
points (patch samples, voxel centres); a bad value between those points
would pass unseen. So every texel or voxel of every ``.data`` parameter is
checked before any is evaluated (:func:`check_data`): cheap, and stricter
than checking only what the points cover.

Usage::

    for parameter, source, data in data_parameters(bsdf):
        check_data(data, f"shape 'floor': texture '{parameter}' ({source})", AtlasError, lo=0.0, hi=1.0)
"""

from __future__ import annotations

import re

import drjit as dr
import mitsuba as mi
import numpy as np

__all__ = ["check_data", "data_parameters", "is_spatially_varying", "texel_count", "texel_values"]

# The suffix mi.traverse gives the array of a bitmap texture or grid volume.
_DATA = ".data"


def data_parameters(obj) -> list:
    """``[(parameter, source, data)]``: every bitmap or grid array of ``obj``
    (its traversed parameters ending in ``.data``, nested ones too): the
    parameter's path (``reflectance``, ``brdf_0.reflectance``, ``sigma_t``),
    the texture or volume (its id, else its file) and the data as a numpy
    float64 array of the values Mitsuba evaluates (:func:`texel_values`;
    ``(H, W, C)`` for a bitmap, ``(Z, Y, X, C)`` for a grid)."""
    if obj is None:
        return []
    params = mi.traverse(obj)
    found = []
    for key in params.keys():
        if not key.endswith(_DATA):
            continue
        node = params.properties[key][2]
        found.append((key[: -len(_DATA)], _describe(node), texel_values(params[key], node)))
    return found


def texel_values(data, node) -> np.ndarray:
    """numpy float64: the values Mitsuba's ``eval`` gives at the texels of
    ``data``, the ``.data`` parameter of ``node`` (a bitmap texture or a
    grid volume). 8-bit codes are converted as Mitsuba converts them: sRGB
    to linear (``mi.math.srgb_to_linear`` of ``code / 255``), or ``code /
    255`` for a ``raw`` bitmap; anything else is stored as its values."""
    if dr.type_v(data) != dr.VarType.UInt8:
        return np.asarray(data, np.float64)
    codes = np.asarray(data)
    table = np.arange(256, dtype=np.float32) / np.float32(255)
    if not _is_raw(node):
        table = np.asarray(mi.math.srgb_to_linear(mi.Float(table)), np.float32)
    return table.astype(np.float64)[codes]


def is_spatially_varying(obj) -> bool:
    """Whether ``obj`` (a BSDF or emitter) has a texture that varies over the
    surface: a bitmap, or any texture with a uv transform (checkerboard and
    other procedural ones). A uniform ``rgb`` value has neither."""
    if obj is None:
        return False
    return any(k.endswith(_DATA) or k.endswith(".to_uv") for k in mi.traverse(obj).keys())


def texel_count(obj) -> int:
    """Texels of ``obj``'s largest bitmap (0 without one): how finely its
    textures vary over the uv square."""
    counts = [int(np.prod(data.shape[:2])) for _, _, data in data_parameters(obj) if data.ndim == 3]
    return max(counts, default=0)


def check_data(
    data: np.ndarray, what: str, error: type[Exception], lo: float | None = None, hi: float | None = None
) -> None:
    """Refuse ``data`` unless every entry is finite and in ``[lo, hi]``
    (``None``: unbounded); the message starts with ``what`` and says how
    many entries are bad, where the first is and its value."""
    finite = np.isfinite(data)
    rules = [(~finite, "NaN or infinite", None)]
    if lo is not None:
        below = finite & (data < lo)
        rules.append((below, "negative" if lo == 0 else f"below {lo:g}", f"minimum {data[below].min(initial=0):g}"))
    if hi is not None:
        above = finite & (data > hi)
        rules.append((above, f"above {hi:g}", f"maximum {data[above].max(initial=0):g}"))
    for bad, rule, extreme in rules:
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            extreme = f"{extreme}; " if extreme else ""
            raise error(
                f"{what}: {int(bad.sum())} of its {data.size} values are {rule} ({extreme}the first at "
                f"index {first}); every value is used, so fix the data"
            )


def _is_raw(node) -> bool:
    """Whether a bitmap texture was loaded with ``raw`` (its to_string says
    ``raw = 1``; the plugin has no accessor)."""
    match = re.search(r"\braw = (\w+)", str(node))
    return match is not None and match.group(1) not in ("0", "false")


def _describe(node) -> str:
    """A texture's or volume's id, else the file it was read from, else its class."""
    if node is None:
        return "unnamed"
    if node.id():
        return f"id '{node.id()}'"
    # The plugins print their file name in to_string ("name = ..." or "filename = ...").
    match = re.search(r'(?:file)?name = "?([^",\n]+)"?', str(node))
    if match:
        return f"file '{match.group(1).strip()}'"
    return node.class_name()
