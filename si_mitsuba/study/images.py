"""Images of a study: EXR with metadata (through the ``OpenEXR`` package) and
tone-mapped PNG, both written atomically (:func:`si_mitsuba.files.atomic_write`), so a
crash never leaves a half-written image that looks complete.

EXR files hold one ``RGB`` layer in float32 (ZIP compression, lossless) and
any number of string attributes in the header (the study's settings), among
them :data:`CHECKSUM_ATTRIBUTE`, the SHA-256 of the pixels as written.
:func:`read_exr` checks it: EXR's ZIP compression stores a chunk that does
not shrink as it is, without a checksum of its own, so damaged bytes there
would otherwise read back as a valid image. A file without the attribute
(written by another program) is read unchecked.
PNGs are for looking at: exposure ``2^exposure``, the sRGB transfer curve,
clipped to [0, 1], 8 bits (matplotlib's ``imsave``).

Usage::

    write_exr("ref.exr", image, {"si_mitsuba.spp": "1024"})
    image, header = read_exr("ref.exr")       # header["si_mitsuba.spp"] == "1024"
    write_png("ref.png", image, exposure=1.0)
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..errors import StudyError
from ..files import atomic_write

CHECKSUM_ATTRIBUTE = "si_mitsuba.pixels_sha256"
"""The header attribute holding the SHA-256 of the float32 pixels (H x W x 3,
C order); :func:`read_exr` checks it and leaves it out of the header."""

# Header attributes OpenEXR itself writes; read_exr leaves them out of the
# metadata it returns.
_STANDARD_ATTRIBUTES = frozenset(
    (
        "channels",
        "compression",
        "dataWindow",
        "displayWindow",
        "lineOrder",
        "pixelAspectRatio",
        "screenWindowCenter",
        "screenWindowWidth",
        "type",
    )
)


class ImageError(StudyError):
    """Bad image, header or file (names the argument or file and why)."""


def pixels_digest(pixels: np.ndarray) -> str:
    """SHA-256 of an image's float32 pixels in C order."""
    return hashlib.sha256(np.ascontiguousarray(pixels, dtype=np.float32).tobytes()).hexdigest()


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
        if not isinstance(key, str) or not key or key in _STANDARD_ATTRIBUTES or key == CHECKSUM_ATTRIBUTE:
            raise ImageError(f"header key {key!r} must be a non-empty string other than OpenEXR's own attributes")
        meta[key] = str(value)
    meta[CHECKSUM_ATTRIBUTE] = pixels_digest(pixels)
    exr_header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **meta}

    def write(tmp: Path) -> None:
        with OpenEXR.File(exr_header, {"RGB": pixels}) as f:
            f.write(str(tmp))

    return atomic_write(path, write)


def read_exr(path: Path | str) -> tuple[np.ndarray, dict]:
    """``(image H x W x 3 float32, header)`` of an RGB EXR; ``header`` holds
    the file's own attributes (those :func:`write_exr` was given), not
    OpenEXR's standard ones nor the checksum, which is checked: a file that
    is missing, cannot be decoded (truncated) or fails its checksum raises
    :class:`ImageError` naming it."""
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
    recorded = header.get(CHECKSUM_ATTRIBUTE)
    if recorded is not None and recorded != pixels_digest(pixels):
        raise ImageError(f"EXR file {path} fails its pixel checksum: its data were damaged")
    meta = {k: v for k, v in header.items() if k not in _STANDARD_ATTRIBUTES and k != CHECKSUM_ATTRIBUTE}
    return pixels, meta


def tone_map(image, exposure: float = 0.0) -> np.ndarray:
    """H x W x 3 in [0, 1]: ``image * 2^exposure``, sRGB curve, clipped."""
    if not np.isfinite(exposure):
        raise ImageError(f"exposure must be finite, got {exposure}")
    linear = np.clip(as_rgb(image).astype(np.float64) * 2.0**exposure, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1.0 / 2.4) - 0.055)


def write_png(path: Path | str, image, exposure: float = 0.0) -> Path:
    """Write the tone-mapped ``image`` (see :func:`tone_map`) as an 8-bit PNG."""
    import matplotlib.image as mpimg

    rgb8 = np.round(tone_map(image, exposure) * 255.0).astype(np.uint8)
    return atomic_write(path, lambda tmp: mpimg.imsave(tmp, rgb8, format="png"))
