"""Parametrisations of shapes into patches of exact area.

Two kinds of parametrisation, both with patch areas exact in closed form:

* **Triangles** (every Mitsuba mesh: ``rectangle``, ``cube``, ``obj``,
  ``ply``, ``serialized`` and merged meshes). Triangle ``t`` with
  resolution ``n`` is split into ``n^2`` congruent sub-triangles in
  barycentric coordinates ``(b1, b2)`` (Mitsuba's ``prim_uv``; the point is
  ``p0 + b1 (p1 - p0) + b2 (p2 - p0)``). Row ``j`` (``floor(n b2)``) holds
  ``n - j`` upward and ``n - j - 1`` downward sub-triangles, interleaved:
  cell ``(i, j)`` up has index ``j (2n - j) + 2i``, down ``j (2n - j) + 2i + 1``.
  Each has area ``A_t / n^2``.

* **Equal-area grids** of the analytic shapes, in parameters in which area is
  linear, so a uniform grid has equal cells and a uniform point in a cell is
  a uniform point on the surface:

  ======== ====================================== ==========================
  shape    grid parameters (local frame)           cell area
  ======== ====================================== ==========================
  sphere   ``phi / 2 pi`` (n_u), ``(z + 1) / 2`` (n_v) ``4 pi r^2 / (n_u n_v)``
           (zones of equal height: Archimedes)
  disk     ``phi / 2 pi`` (n_u), ``r^2`` (n_v)       ``pi a / (n_u n_v)``
           (annuli of equal area)
  cylinder ``phi / 2 pi`` (n_u), ``z`` (n_v)         ``2 pi r h / (n_u n_v)``
  ======== ====================================== ==========================

  (``a`` is the area scale of the disk's ``to_world``.) Cell ``(iu, iv)``
  has index ``iv n_u + iu``.

* **Groups of triangles** (dense meshes): triangles smaller than
  ``GROUP_BELOW`` times the target patch area are not patches of their
  own: :func:`group_triangles` cuts them into groups of near-equal area
  (a k-d bisection of their centroids by area), then splits each group
  into its pieces connected through shared edges whose two triangles'
  normals are within ``GROUP_NORMAL_COSINE``, and joins neighbouring pieces
  (the smallest joins first) until there are as many as cells. A group is one patch of
  area the sum of its triangles' (its own triangles at resolution 1).

This module holds the numpy code that builds the per-shape tables at build
time and the Dr.Jit closed forms that map a hit to its cell and a cell
parameter to a point (used inside symbolic loops, so no Python branching on
array values).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

# Shape kinds in the atlas's per-shape table.
KIND_NONE = 0
KIND_MESH = 1
KIND_SPHERE = 2
KIND_DISK = 3
KIND_CYLINDER = 4

KIND_NAMES = {KIND_MESH: "mesh", KIND_SPHERE: "sphere", KIND_DISK: "disk", KIND_CYLINDER: "cylinder"}

# Cell codes pack two 15-bit cell coordinates and a flag (the downward
# sub-triangle); bit 31 marks the back layer in per-patch codes.
CELL_BITS = 15
CELL_MAX = (1 << CELL_BITS) - 1
DOWN_BIT = 1 << 30
BACK_BIT = 1 << 31

# A triangle with area below this fraction of its longest edge squared is
# degenerate (zero area in float32 geometry).
DEGENERATE_RELATIVE_AREA = 1e-12

# Triangles with area below this fraction of the target patch area are
# grouped (a triangle above it is one patch or more: n = round(sqrt(A / a))).
GROUP_BELOW = 0.5
# Two triangles sharing an edge join one group only where their normals are
# within 30 degrees (so a crease is never inside a patch).
GROUP_NORMAL_COSINE = math.cos(math.radians(30.0))
# Neighbouring pieces of groups join while there are more than the cells and
# the join stays below this many target areas (pieces the bisection cut off:
# on a mesh of a few triangles per patch, a cell cut across a thin part or a
# crease often leaves two), in at most this many rounds.
_MERGED_MAX = 1.5
_MERGE_ROUNDS = 16
# Vertex positions are matched (shared edges found) after quantising to this
# fraction of the mesh's size (three 21-bit integers, one int64 key): meshes
# split vertices along uv seams.
_VERTEX_QUANTUM = 2.0**-20


# ------------------------------------------------------------ build time (numpy, float64)
@dataclass
class TriangleGrid:
    """Subdivision of a triangle mesh (numpy, one entry per triangle/patch)."""

    n: np.ndarray  # (T,) uint32 resolution per triangle (0: skipped)
    first: np.ndarray  # (T,) uint32 first sub-triangle (within the layer)
    area: np.ndarray  # (T,) float64 triangle areas
    normal: np.ndarray  # (T, 3) float64 unit normals (Mitsuba orientation)
    patch_tri: np.ndarray  # (P,) uint32 triangle of each patch
    patch_code: np.ndarray  # (P,) uint32 packed (i, j, down)
    patch_area: np.ndarray  # (P,) float64
    skipped: int  # zero-area triangles
    # Groups (patches of several triangles): per patch the first member and
    # the member count (0 for a sub-triangle); per member its triangle and
    # the cumulative area fraction of its group up to and including it.
    patch_members: np.ndarray = None  # (P, 2) uint32
    member_tri: np.ndarray = None  # (M,) uint32
    member_cdf: np.ndarray = None  # (M,) float64, 1 at each group's last member

    @property
    def count(self) -> int:
        return int(self.patch_tri.size)


def triangle_areas(v0, v1, v2):
    """Areas (float64) and unnormalised normals of triangles."""
    c = np.cross(v1 - v0, v2 - v0)
    return 0.5 * np.linalg.norm(c, axis=1), c


def triangle_grid(
    vertices: np.ndarray, faces: np.ndarray, flipped: bool, target_area: float, group: bool = True
) -> TriangleGrid:
    """Split every triangle into n^2 sub-triangles, n = round(sqrt(A / a));
    with ``group``, triangles below ``GROUP_BELOW a`` are grouped instead
    (:func:`group_triangles`). Sub-triangle patches come first (in triangle
    order), then the groups."""
    v = vertices.astype(np.float64)
    f = faces.astype(np.int64)
    v0, v1, v2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area, c = triangle_areas(v0, v1, v2)
    edge2 = np.max(np.stack([np.sum((v1 - v0) ** 2, 1), np.sum((v2 - v1) ** 2, 1), np.sum((v0 - v2) ** 2, 1)]), axis=0)
    good = (area > DEGENERATE_RELATIVE_AREA * edge2) & np.isfinite(area)
    safe = np.where(good, 2.0 * area, 1.0)
    normal = c / safe[:, None] * (-1.0 if flipped else 1.0)
    n = np.where(good, np.clip(np.rint(np.sqrt(area / target_area)), 1, CELL_MAX), 0).astype(np.int64)
    small = good & (area < GROUP_BELOW * target_area) if group else np.zeros(area.size, bool)
    label = np.full(area.size, -1, np.int64)
    if small.any():
        label[small] = group_triangles(v, f, area, normal, small, target_area)
        # A group of one triangle is that triangle's own patch.
        alone = np.bincount(label[small])[label] == 1
        small &= ~alone
        label[small] = np.unique(label[small], return_inverse=True)[1].ravel()
    n_sub = np.where(small, 0, n)
    counts = n_sub * n_sub
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    total = int(counts.sum())
    patch_tri = np.repeat(np.arange(f.shape[0], dtype=np.int64), counts)
    k = np.arange(total, dtype=np.int64) - np.repeat(first, counts)
    i, j, down = decode_subtriangle_numpy(k, n[patch_tri])
    code = i | (j << CELL_BITS) | (down.astype(np.int64) << 30)
    patch_area = area[patch_tri] / counts[patch_tri]
    members = np.zeros((total, 2), np.int64)
    member_tri, member_cdf = np.zeros(0, np.int64), np.zeros(0)
    if small.any():
        count = int(label[small].max()) + 1
        member_tri = np.flatnonzero(small)[np.argsort(label[small], kind="stable")]
        sizes = np.bincount(label[small], minlength=count)
        start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        group_area = np.bincount(label[small], weights=area[small], minlength=count)
        running = np.cumsum(area[member_tri]) - np.repeat(np.cumsum(group_area) - group_area, sizes)
        member_cdf = running / np.repeat(group_area, sizes)
        member_cdf[start + sizes - 1] = 1.0
        n[small] = 1
        first[small] = total + label[small]
        patch_tri = np.concatenate([patch_tri, member_tri[start]])
        code = np.concatenate([code, np.zeros(count, np.int64)])
        patch_area = np.concatenate([patch_area, group_area])
        members = np.concatenate([members, np.stack([start, sizes], 1)])
    return TriangleGrid(
        n=n.astype(np.uint32),
        first=first.astype(np.uint32),
        area=area,
        normal=normal,
        patch_tri=patch_tri.astype(np.uint32),
        patch_code=code.astype(np.uint32),
        patch_area=patch_area,
        skipped=int((~good).sum()),
        patch_members=members.astype(np.uint32),
        member_tri=member_tri.astype(np.uint32),
        member_cdf=member_cdf,
    )


def group_triangles(
    vertices: np.ndarray, faces: np.ndarray, area: np.ndarray, normal: np.ndarray, small: np.ndarray, target_area: float
) -> np.ndarray:
    """The group (0 .. G-1) of each triangle where ``small`` (module
    docstring). ``K = round(sum of their areas / target_area)`` cells of
    near-equal area by a k-d bisection of the centroids (each cell of ``k``
    leaves is cut across its longest side where the area reaches
    ``floor(k/2) / k`` of its own); each cell's triangles then split into
    the pieces connected through shared edges (vertices matched by
    position) whose normals are within ``GROUP_NORMAL_COSINE``; while
    there are more pieces than cells, neighbouring pieces join across such
    edges, the smallest joins first, none above ``_MERGED_MAX`` target
    areas (:func:`_merge_pieces`). Returns (count(small),) int64 in the
    order of ``np.flatnonzero(small)``."""
    idx = np.flatnonzero(small)
    a = area[idx]
    # Shared edges between small triangles, by quantised vertex positions.
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    quantum = _VERTEX_QUANTUM * max(float(np.linalg.norm(hi - lo)), 1e-30)
    q = np.clip(np.rint((vertices - lo) / quantum).astype(np.int64), 0, (1 << 21) - 1)
    _, vid = np.unique((q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2], return_inverse=True)
    vid = vid.ravel()
    fv = vid[faces[idx]]
    ends = np.sort(np.stack([fv[:, [0, 1]], fv[:, [1, 2]], fv[:, [2, 0]]], axis=1).reshape(-1, 2), axis=1)
    key = ends[:, 0] * (int(vid.max()) + 1) + ends[:, 1]
    tri = np.repeat(np.arange(idx.size), 3)
    order = np.argsort(key, kind="stable")
    same = np.flatnonzero(key[order[1:]] == key[order[:-1]])
    ea, eb = tri[order[same]], tri[order[same + 1]]
    n = normal[idx]
    smooth = np.einsum("ij,ij->i", n[ea], n[eb]) > GROUP_NORMAL_COSINE
    ea, eb = ea[smooth], eb[smooth]
    # A triangle without a neighbour to join stays alone (no bisection for it).
    joined = np.zeros(idx.size, bool)
    joined[ea] = joined[eb] = True
    leaf = np.arange(idx.size) + idx.size  # (the lone triangles: cells of their own)
    cells = int((~joined).sum())
    if joined.any():
        centre = (vertices[faces[idx, 0]] + vertices[faces[idx, 1]] + vertices[faces[idx, 2]]) / 3.0
        k = max(1, min(int(joined.sum()), int(round(a[joined].sum() / target_area))))
        leaf[joined] = _bisect_by_area(centre[joined], a[joined], k)
        cells += k
    inside = leaf[ea] == leaf[eb]
    piece = _components(idx.size, ea[inside], eb[inside])
    return _merge_pieces(np.unique(piece, return_inverse=True)[1].ravel(), a, ea, eb, cells, target_area)


def _merge_pieces(piece, area, ea, eb, wanted: int, target_area: float) -> np.ndarray:
    """Join neighbouring pieces (across the edges ``(ea, eb)`` between
    triangles) while there are more than ``wanted`` and a join stays within
    ``_MERGED_MAX`` target areas: in rounds, each piece picks the neighbour
    that makes the smallest join, pairs that pick each other join (the
    smallest joins first, no more than the excess). Returns the pieces
    numbered 0 .. G-1."""
    for _ in range(_MERGE_ROUNDS):
        count = int(piece.max()) + 1
        if count <= wanted:
            break
        piece_area = np.bincount(piece, weights=area, minlength=count)
        pa, pb = piece[ea], piece[eb]
        src, dst = np.concatenate([pa, pb]), np.concatenate([pb, pa])
        join = piece_area[src] + piece_area[dst]
        keep = (src != dst) & (join <= _MERGED_MAX * target_area)
        if not keep.any():
            break
        src, dst, join = src[keep], dst[keep], join[keep]
        order = np.lexsort((dst, join, src))
        first = order[np.unique(src[order], return_index=True)[1]]
        best = np.full(count, -1, np.int64)
        best[src[first]] = dst[first]
        p = np.flatnonzero(best >= 0)
        mutual = p[(best[best[p]] == p) & (p < best[p])]
        if mutual.size == 0:
            break
        size = piece_area[mutual] + piece_area[best[mutual]]
        mutual = mutual[np.argsort(size, kind="stable")[: count - wanted]]
        target = np.arange(count)
        target[best[mutual]] = mutual
        piece = np.unique(target[piece], return_inverse=True)[1].ravel()
    return piece


def _bisect_by_area(points: np.ndarray, weight: np.ndarray, leaves: int) -> np.ndarray:
    """Leaf (0 .. leaves-1) of each point of a k-d bisection into ``leaves``
    cells of near-equal total ``weight`` (:func:`group_triangles`), level by
    level over all cells at once (``leaves`` at most the points)."""
    count = points.shape[0]
    order = np.arange(count)
    seg = np.zeros(1, np.int64)  # where each cell starts in order
    want = np.array([leaves], np.int64)  # the leaves each cell is still to hold
    while (want > 1).any():
        size = np.diff(np.append(seg, count))
        cell = np.repeat(np.arange(seg.size), size)
        p = points[order]
        extent = np.maximum.reduceat(p, seg, axis=0) - np.minimum.reduceat(p, seg, axis=0)
        coordinate = p[np.arange(count), np.argmax(extent, axis=1)[cell]]
        order = order[np.lexsort((coordinate, cell))]
        cum = np.cumsum(weight[order])
        base = np.concatenate([[0.0], cum])[seg]
        left = want // 2
        goal = base + (cum[seg + size - 1] - base) * left / np.maximum(want, 1)
        # The left part ends where the running weight comes nearest the goal.
        end = np.minimum(np.searchsorted(cum, goal), count - 1)
        before = np.maximum(end - 1, 0)
        end = np.where(np.abs(cum[before] - goal) < np.abs(cum[end] - goal), before, end)
        left_size = np.clip(end - seg + 1, left, size - (want - left))
        split = want > 1
        copies = 1 + split.astype(np.int64)
        second = np.cumsum(copies) - 1
        first = second - split
        new_seg, new_want = np.repeat(seg, copies), np.repeat(want, copies)
        new_want[first[split]] = left[split]
        new_want[second[split]] = (want - left)[split]
        new_seg[second[split]] = (seg + left_size)[split]
        seg, want = new_seg, new_want
    label = np.empty(count, np.int64)
    label[order] = np.repeat(np.arange(seg.size), np.diff(np.append(seg, count)))
    return label


def _components(count: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The connected component of each of ``count`` nodes under the edges
    ``(a, b)``: the smallest node of each, by min-label propagation with
    pointer jumping."""
    label = np.arange(count)
    while True:
        low = np.minimum(label[a], label[b])
        new = label.copy()
        np.minimum.at(new, a, low)
        np.minimum.at(new, b, low)
        new = new[new]
        if np.array_equal(new, label):
            return label
        label = new


def decode_subtriangle_numpy(k, n):
    """Sub-triangle index k of resolution n -> (i, j, down), exactly."""
    k = np.asarray(k, dtype=np.int64)
    n = np.asarray(n, dtype=np.int64)
    # Row j starts at j (2n - j) = n^2 - (n - j)^2.
    j = np.floor(n - np.sqrt(np.maximum(n * n - k, 0))).astype(np.int64)
    j = np.clip(j, 0, n - 1)
    # Fix float rounding of the square root by one row either way.
    start = j * (2 * n - j)
    j = np.where(start > k, j - 1, j)
    start = j * (2 * n - j)
    nxt = (j + 1) * (2 * n - j - 1)
    j = np.where(k >= nxt, j + 1, j)
    start = j * (2 * n - j)
    r = k - start
    return r // 2, j, (r % 2) == 1


def subtriangle_index_numpy(b1, b2, n):
    """Reference (numpy) of :func:`subtriangle_index`, for tests."""
    n = np.asarray(n, dtype=np.int64)
    x, y = np.asarray(b1) * n, np.asarray(b2) * n
    i = np.clip(np.floor(x), 0, n - 1).astype(np.int64)
    j = np.clip(np.floor(y), 0, n - 1).astype(np.int64)
    over = i + j > n - 1
    i = np.where(over, n - 1 - j, i)
    down = (~over) & ((x - i) + (y - j) >= 1) & (i + j <= n - 2)
    return j * (2 * n - j) + 2 * i + down


def grid_resolution(patches: float, aspect: float) -> tuple[int, int]:
    """(n_u, n_v) with n_u n_v ~ patches and n_u / n_v ~ aspect."""
    patches = max(1.0, patches)
    n_v = int(np.clip(round(math.sqrt(patches / max(aspect, 1e-9))), 1, CELL_MAX))
    n_u = int(np.clip(round(patches / n_v), 1, CELL_MAX))
    return n_u, n_v


# ------------------------------------------------------------ Dr.Jit closed forms (usable in symbolic loops)
def subtriangle_index(b1: mi.Float, b2: mi.Float, n: mi.UInt32) -> mi.UInt32:
    """Index of the sub-triangle holding barycentric (b1, b2) at resolution n.

    Points slightly outside the triangle (rounding) go to the nearest
    sub-triangle of the border, never to a neighbour's index range.
    """
    nf = mi.Float(n)
    x, y = b1 * nf, b2 * nf
    nm1 = mi.Int32(n) - 1
    i = dr.clip(mi.Int32(dr.floor(x)), 0, nm1)
    j = dr.clip(mi.Int32(dr.floor(y)), 0, nm1)
    over = (i + j) > nm1
    i = dr.select(over, nm1 - j, i)
    down = ~over & ((x - mi.Float(i)) + (y - mi.Float(j)) >= 1) & ((i + j) < nm1)
    row = j * (2 * mi.Int32(n) - j)
    return mi.UInt32(row + 2 * i + dr.select(down, 1, 0))


def subtriangle_corners(code: mi.UInt32):
    """(A, B, C) of a packed sub-triangle cell, in units of 1/n barycentric."""
    i = mi.Float(code & CELL_MAX)
    j = mi.Float((code >> CELL_BITS) & CELL_MAX)
    down = (code & DOWN_BIT) != 0
    # Up: (i, j), (i+1, j), (i, j+1); down: (i+1, j+1), (i, j+1), (i+1, j).
    a = mi.Point2f(dr.select(down, i + 1, i), dr.select(down, j + 1, j))
    b = mi.Point2f(dr.select(down, i, i + 1), dr.select(down, j + 1, j))
    c = mi.Point2f(dr.select(down, i + 1, i), dr.select(down, j, j + 1))
    return a, b, c


def grid_cell(su: mi.Float, sv: mi.Float, n_u: mi.UInt32, n_v: mi.UInt32):
    """Cell index of grid parameters (su, sv) in [0, 1]^2 (clamped)."""
    iu = dr.clip(mi.Int32(dr.floor(su * mi.Float(n_u))), 0, mi.Int32(n_u) - 1)
    iv = dr.clip(mi.Int32(dr.floor(sv * mi.Float(n_v))), 0, mi.Int32(n_v) - 1)
    return mi.UInt32(iv) * n_u + mi.UInt32(iu)


def azimuth_fraction(x: mi.Float, y: mi.Float) -> mi.Float:
    """phi / (2 pi) in [0, 1) of a local point, Mitsuba's u convention."""
    phi = dr.atan2(y, x)
    phi = dr.select(phi < 0, phi + dr.two_pi, phi)
    return phi * dr.inv_two_pi
