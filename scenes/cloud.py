"""A procedural cloud: a density grid written as a Mitsuba ``.vol`` file.

The ``.vol`` format read by Mitsuba's ``gridvolume``: the bytes ``VOL``,
the version byte 3, then little-endian int32 encoding (1: float32), int32
``xres``, ``yres``, ``zres``, ``channels``, six float32 (the bounding box,
min then max corner) and the data as float32, ``x`` fastest, then ``y``,
then ``z``, channels innermost. ``tests/test_media.py`` reads a written
file back with Mitsuba's own ``mi.VolumeGrid``.

The cloud: a few overlapping soft spheres (smoothstep falloff) modulated by
value noise from a seeded numpy generator, so the file is reproducible, in
[0, 1]; the medium's ``scale`` sets the extinction. Run
``python scenes/cloud.py`` to write ``scenes/cloud.vol`` (the file
``cloud.xml`` loads).
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np

# Bytes per voxel of the written file (float32, one channel).
_BYTES_PER_VALUE = 4
# Largest grid this script writes (about 512 MiB).
MAX_VOXELS = 2**27


def write_vol(path, data: np.ndarray, bbox=((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))) -> Path:
    """Write ``data`` (``(zres, yres, xres)`` or ``(zres, yres, xres,
    channels)``, indexed ``[z, y, x]``) as a float32 ``.vol`` file."""
    a = np.asarray(data, dtype=np.float32)
    if a.ndim == 3:
        a = a[..., None]
    if a.ndim != 4 or min(a.shape) < 1:
        raise ValueError(f"data must have shape (zres, yres, xres[, channels]), got {np.shape(data)}")
    if not np.all(np.isfinite(a)):
        raise ValueError("data contains NaN or infinite values")
    lo, hi = (np.asarray(c, dtype=np.float64) for c in bbox)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"bbox must be two 3D corners with max > min, got {bbox!r}")
    zres, yres, xres, channels = a.shape
    header = b"VOL" + bytes([3]) + struct.pack("<5i", 1, xres, yres, zres, channels) + struct.pack("<6f", *lo, *hi)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(header)
        f.write(np.ascontiguousarray(a).astype("<f4").tobytes())
    tmp.replace(path)
    return path


def cloud_density(resolution: int = 32, seed: int = 7) -> np.ndarray:
    """The cloud's density in [0, 1] on a ``resolution^3`` grid, ``[z, y, x]``."""
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    if resolution**3 > MAX_VOXELS:
        raise ValueError(
            f"resolution {resolution}: {resolution**3 * _BYTES_PER_VALUE / 2**20:.0f} MiB, "
            f"more than the {MAX_VOXELS * _BYTES_PER_VALUE / 2**20:.0f} MiB this script writes"
        )
    rng = np.random.default_rng(seed)
    c = (np.arange(resolution) + 0.5) / resolution
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    blobs = [
        ((0.5, 0.45, 0.5), 0.30),
        ((0.32, 0.40, 0.45), 0.20),
        ((0.68, 0.42, 0.55), 0.22),
        ((0.5, 0.60, 0.45), 0.20),
        ((0.42, 0.35, 0.65), 0.16),
    ]
    d = np.zeros_like(x)
    for (bx, by, bz), r in blobs:
        q = np.sqrt((x - bx) ** 2 + (y - by) ** 2 + (z - bz) ** 2) / r
        s = np.clip(1 - q, 0, 1)
        d = np.maximum(d, s * s * (3 - 2 * s))
    # Value noise: a coarse random lattice, trilinearly upsampled.
    n = 6
    lattice = rng.random((n, n, n))
    g = c * (n - 1)
    i0 = np.minimum(g.astype(int), n - 2)
    f = g - i0
    noise = np.zeros_like(x)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                w = (
                    np.where(dz, f, 1 - f)[:, None, None]
                    * np.where(dy, f, 1 - f)[None, :, None]
                    * np.where(dx, f, 1 - f)[None, None, :]
                )
                noise += w * lattice[np.ix_(i0 + dz, i0 + dy, i0 + dx)]
    return np.clip(d * (0.55 + 0.9 * noise), 0, 1)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path(__file__).with_name("cloud.vol")
    resolution = int(argv[1]) if len(argv) > 1 else 32
    write_vol(out, cloud_density(resolution), ((-1, -1, -1), (1, 1, 1)))
    print(f"wrote {out} ({resolution}^3)")


if __name__ == "__main__":
    main()
