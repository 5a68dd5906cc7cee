"""Images of a study: EXR with metadata (through the ``OpenEXR`` package) and
tone-mapped PNG, both written atomically (:func:`output.atomic_write`), so a
crash never leaves a half-written image that looks complete.

EXR files hold one ``RGB`` layer in float32 (ZIP compression, lossless) and
any number of string attributes in the header (the study's settings).
PNGs are for looking at: exposure ``2^exposure``, the sRGB transfer curve,
clipped to [0, 1], 8 bits (matplotlib's ``imsave``).

Usage::

    write_exr("ref.exr", image, {"si_mitsuba.spp": "1024"})
    image, header = read_exr("ref.exr")       # header["si_mitsuba.spp"] == "1024"
    write_png("ref.png", image, exposure=1.0)
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from .output import atomic_write

# Header attributes OpenEXR itself writes; read_exr leaves them out of the
# metadata it returns.
_STANDARD_ATTRIBUTES = frozenset((
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder",
    "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type"))


class ImageError(ValueError):
    """Bad image, header or file (names the argument or file and why)."""


def as_rgb(image, name: str = "image") -> np.ndarray:
    """``image`` (numpy, ``mi.TensorXf`` or ``mi.Bitmap``) as a finite H x W x 3
    float32 array; a clear error for any other shape or non-finite values."""
    a = np.asarray(image, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ImageError(f"{name} must have shape (H, W, 3), got {a.shape}")
    if not np.isfinite(a).all():
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise ImageError(f"{name} has {bad} non-finite values (NaN or Inf)")
    return np.ascontiguousarray(a)


def write_exr(path: Path | str, image, header: Mapping[str, object] | None = None) -> Path:
    """Write ``image`` (H x W x 3) as an RGB float32 EXR with ``header``'s
    entries as string attributes (values converted with ``str``)."""
    import OpenEXR

    pixels = as_rgb(image)
    meta = {}
    for key, value in (header or {}).items():
        if not isinstance(key, str) or not key or key in _STANDARD_ATTRIBUTES:
            raise ImageError(f"header key {key!r} must be a non-empty string "
                             f"other than OpenEXR's own attributes")
        meta[key] = str(value)
    exr_header = {"compression": OpenEXR.ZIP_COMPRESSION,
                  "type": OpenEXR.scanlineimage, **meta}

    def write(tmp: Path) -> None:
        with OpenEXR.File(exr_header, {"RGB": pixels}) as f:
            f.write(str(tmp))

    return atomic_write(path, write)


def read_exr(path: Path | str) -> tuple[np.ndarray, dict]:
    """``(image H x W x 3 float32, header)`` of an RGB EXR; ``header`` holds
    the file's own attributes (those :func:`write_exr` was given), not
    OpenEXR's standard ones."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"EXR file {path} does not exist")
    try:
        with OpenEXR.File(str(path)) as f:
            header = dict(f.header())
            channels = f.channels()
            if "RGB" not in channels:
                raise ImageError(f"EXR file {path} has no RGB layer (channels: {sorted(channels)})")
            pixels = np.array(channels["RGB"].pixels, dtype=np.float32)
    except ImageError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError/OSError on bad files
        raise ImageError(f"EXR file {path} cannot be read: {e}") from e
    meta = {k: v for k, v in header.items() if k not in _STANDARD_ATTRIBUTES}
    return pixels, meta


def tone_map(image, exposure: float = 0.0) -> np.ndarray:
    """H x W x 3 in [0, 1]: ``image * 2^exposure``, sRGB curve, clipped."""
    if not np.isfinite(exposure):
        raise ImageError(f"exposure must be finite, got {exposure}")
    linear = np.clip(as_rgb(image).astype(np.float64) * 2.0 ** exposure, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear,
                    1.055 * np.power(linear, 1.0 / 2.4) - 0.055)


def write_png(path: Path | str, image, exposure: float = 0.0) -> Path:
    """Write the tone-mapped ``image`` (see :func:`tone_map`) as an 8-bit PNG."""
    import matplotlib.image as mpimg

    rgb8 = np.round(tone_map(image, exposure) * 255.0).astype(np.uint8)
    return atomic_write(path, lambda tmp: mpimg.imsave(tmp, rgb8, format="png"))
