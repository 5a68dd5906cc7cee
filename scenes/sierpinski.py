"""Procedural Sierpinski tetrahedron as a binary PLY mesh (the paper's Fig. 6).

Level 0 is one regular tetrahedron of edge ``edge`` standing on the plane
``y = 0`` (base centred on the origin, apex on the +y axis). Level ``L + 1``
replaces every tetrahedron of level ``L`` by the four tetrahedra of half
the edge at its corners, so level ``L`` holds ``4^L`` tetrahedra and
``4^(L+1)`` triangles. Every sub-tetrahedron is a positive homothety of the
first, so all faces keep the first's outward winding (one-sided diffuse
shapes see the light from outside). The surface area is preserved:
``4^L * sqrt(3) (edge / 2^L)^2 = sqrt(3) edge^2`` at every level.

Each tetrahedron writes its own 4 vertices (tetrahedra touch only at
corners), so the file has ``4^(L+1)`` vertices and ``4^(L+1)`` faces, no
normals: load it with ``face_normals = true`` (flat faces).

:func:`estimate_size` tells what a level costs *before* anything is
allocated; :func:`generate` and :func:`write_ply` refuse a level whose
estimated memory exceeds ``max_bytes`` (default: half the memory the system
reports available) with :class:`SierpinskiSizeError` naming the level and
the size.

Usage::

    python scenes/sierpinski.py --level 4 --out scenes/sierpinski_4.ply
    python scenes/sierpinski.py --level 12 --estimate      # sizes only
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Faces of the level-0 tetrahedron as corner indices (the winding is made
# outward by _outward_faces, once).
_FACES = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]], dtype=np.int64)
# The PLY face record: a uchar count (always 3) then three int32 indices.
_FACE_DTYPE = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
# Vertex indices are int32 in the file: 4^(L+1) < 2^31.
MAX_INDEX_LEVEL = 14
# Bytes per tetrahedron at the generator's peak (see estimate_size).
_PEAK_BYTES_PER_TET = 4 * 3 * 8 * 2 + 4 * 12 + 4 * 13 + 4 * 25


class SierpinskiSizeError(ValueError):
    """A level too large to generate (names the level and its estimated size)."""


@dataclass(frozen=True)
class SierpinskiSize:
    level: int
    tetrahedra: int
    triangles: int
    vertices: int
    ply_bytes: int  # the binary PLY file
    memory_bytes: int  # the generator's peak (numpy arrays and the file's bytes)
    patches: int  # patches the mesh implies at least (one per triangle, one-sided)

    def describe(self) -> str:
        return (
            f"level {self.level}: {self.triangles:,} triangles, {self.vertices:,} vertices, "
            f"PLY {_human(self.ply_bytes)}, generator memory about {_human(self.memory_bytes)}, "
            f">= {self.patches:,} patches"
        )


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"


def _check_level(level) -> int:
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or level < 0:
        raise ValueError(f"level must be an integer >= 0, got {level!r}")
    return int(level)


def _header(vertices: int, faces: int) -> bytes:
    return (
        "ply\nformat binary_little_endian 1.0\n"
        "comment Sierpinski tetrahedron (si-mitsuba scenes/sierpinski.py)\n"
        f"element vertex {vertices}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {faces}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")


def estimate_size(level: int) -> SierpinskiSize:
    """Counts and sizes of a level, computed from the formulas alone."""
    level = _check_level(level)
    tets = 4**level
    tris = verts = 4 * tets
    ply = len(_header(verts, tris)) + 12 * verts + 13 * tris
    # Peak: the last subdivision's float64 corners, old and new (2 x 4 x 3 x
    # 8 per tetrahedron), the float32 vertices, the face records and the
    # file's bytes assembled in memory.
    memory = tets * _PEAK_BYTES_PER_TET
    return SierpinskiSize(level, tets, tris, verts, ply, memory, tris)


def available_bytes() -> int:
    """Memory the system reports available (``MemAvailable``), else total."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_size(level: int, max_bytes: int | None = None) -> SierpinskiSize:
    """:func:`estimate_size`, refusing a level that does not fit: more
    generator memory than ``max_bytes`` (default: half of
    :func:`available_bytes`) or more vertices than int32 indices address."""
    size = estimate_size(level)
    if size.level > MAX_INDEX_LEVEL:
        raise SierpinskiSizeError(
            f"Sierpinski level {size.level} is too large: {size.describe()}; "
            f"the PLY's int32 indices reach level {MAX_INDEX_LEVEL} at most"
        )
    limit = available_bytes() // 2 if max_bytes is None else int(max_bytes)
    if size.memory_bytes > limit:
        fits = max((L for L in range(MAX_INDEX_LEVEL + 1) if estimate_size(L).memory_bytes <= limit), default=None)
        hint = f"levels up to {fits} fit" if fits is not None else "no level fits"
        raise SierpinskiSizeError(
            f"Sierpinski level {size.level} is too large for memory: {size.describe()}, "
            f"over the limit of {_human(limit)} "
            f"({'max_bytes' if max_bytes is not None else 'half the available memory'}); "
            f"{hint}"
        )
    return size


def _outward_faces(corners: np.ndarray) -> np.ndarray:
    """_FACES with each winding flipped where its normal points inward."""
    faces = _FACES.copy()
    centre = corners.mean(axis=0)
    for k, (a, b, c) in enumerate(faces):
        n = np.cross(corners[b] - corners[a], corners[c] - corners[a])
        if np.dot(n, (corners[a] + corners[b] + corners[c]) / 3 - centre) < 0:
            faces[k] = (a, c, b)
    return faces


def base_tetrahedron(edge: float = 1.0) -> np.ndarray:
    """The level-0 corners (4 x 3 float64): base on y = 0, apex above."""
    r = edge / math.sqrt(3.0)  # circumradius of the base
    angles = np.deg2rad([90.0, 210.0, 330.0])
    base = np.stack([r * np.cos(angles), np.zeros(3), r * np.sin(angles)], axis=1)
    apex = np.array([[0.0, edge * math.sqrt(2.0 / 3.0), 0.0]])
    return np.concatenate([base, apex])


def generate(level: int, edge: float = 1.0, max_bytes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (4^(L+1), 3) float32, faces (4^(L+1), 3) int32)`` of the
    level-``level`` set, outward winding; refused before allocating when too
    large (see :func:`check_size`)."""
    if not (isinstance(edge, (int, float)) and math.isfinite(edge) and edge > 0):
        raise ValueError(f"edge must be a finite number > 0, got {edge!r}")
    size = check_size(level, max_bytes)
    first = base_tetrahedron(float(edge))
    faces = _outward_faces(first)
    corners = first[None]  # (tetrahedra, 4 corners, 3)
    for _ in range(size.level):
        # Sub-tetrahedron k of a tetrahedron: the midpoints of corner k with
        # every corner j (j = k gives corner k itself).
        corners = ((corners[:, :, None, :] + corners[:, None, :, :]) * 0.5).reshape(-1, 4, 3)
    vertices = corners.reshape(-1, 3).astype(np.float32)
    tri = (np.arange(size.tetrahedra, dtype=np.int64)[:, None, None] * 4 + faces[None]).reshape(-1, 3)
    return vertices, tri.astype(np.int32)


def ply_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A binary little-endian PLY of a triangle mesh."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices and faces must be (n, 3), got {v.shape} and {f.shape}")
    rec = np.empty(f.shape[0], dtype=_FACE_DTYPE)
    rec["n"] = 3
    rec["i"] = f
    return _header(v.shape[0], f.shape[0]) + v.tobytes() + rec.tobytes()


def write_ply(level: int, out: Path | str, edge: float = 1.0, max_bytes: int | None = None) -> Path:
    """Generate the level and write it to ``out`` (atomically: a temporary
    file beside it, renamed into place)."""
    vertices, faces = generate(level, edge, max_bytes)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(ply_bytes(vertices, faces))
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def ensure_ply(level: int, folder: Path | str, max_bytes: int | None = None) -> Path:
    """``folder/sierpinski_<level>.ply`` (unit edge), generated if missing."""
    path = Path(folder) / f"sierpinski_{_check_level(level)}.ply"
    if not path.is_file() or path.stat().st_size != estimate_size(level).ply_bytes:
        write_ply(level, path, max_bytes=max_bytes)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--level", type=int, required=True, help="subdivision level L (4^(L+1) triangles)")
    ap.add_argument("--out", type=Path, help="PLY file to write (default: sierpinski_<L>.ply here)")
    ap.add_argument("--edge", type=float, default=1.0, help="edge of the level-0 tetrahedron (default 1)")
    ap.add_argument(
        "--max-bytes",
        type=float,
        default=None,
        help="refuse levels whose generator needs more memory (default: half the available)",
    )
    ap.add_argument("--estimate", action="store_true", help="print the sizes only, write nothing")
    args = ap.parse_args(argv)
    max_bytes = None if args.max_bytes is None else int(args.max_bytes)
    try:
        if args.estimate:
            print(estimate_size(args.level).describe())
            return 0
        out = args.out or Path(f"sierpinski_{args.level}.ply")
        write_ply(args.level, out, args.edge, max_bytes)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{out}: {estimate_size(args.level).describe()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
