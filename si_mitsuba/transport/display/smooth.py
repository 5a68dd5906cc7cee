"""Smooth shading of per-patch values, as radiosity systems show their
solutions (Gouraud shading): a value at every patch corner, the area-weighted
average of the patches that share the corner, interpolated inside each patch
(docs/design.md section 5.10, the ``smooth`` display).

Which patches share a corner:

* **Meshes**: a patch is a sub-triangle of its triangle's ``n x n`` lattice
  (:mod:`~si_mitsuba.transport.atlas.geometry`); its three corners are lattice
  points. Corners are matched by position (float64, quantised to ``2^-20``
  of the scene's size), so the lattice points of neighbouring triangles
  of one mesh with the same resolution coincide: the shading is
  continuous across their shared edge. Triangles of different resolution
  share only the points that coincide (their vertices; elsewhere the edge
  shows a step, a T-junction), and different shapes never share corners.
  Inside a patch the corner values are interpolated barycentrically. A
  patch that is a group of a dense mesh's triangles shares no corner: it is
  shown flat.
* **Analytic shapes** (sphere, disk, cylinder): a patch is a cell of the
  shape's ``n_u x n_v`` grid; its four corners are grid points, matched by
  their indices, with ``u`` (the azimuth) wrapping round and the sphere's
  poles and the disk's centre one point each. Inside a cell the four corner
  values are interpolated bilinearly.

Only patches of one layer (side) whose normals are within 60 degrees of the
patch's own share a corner, so a crease (a cube's edge) stays sharp: light
on one face does not bleed onto the next. A corner on the border of a
surface averages only the patches on its side of it (what Gouraud shading
does too: a linear variation is flattened there by half a patch).

Usage::

    shading = vertex_shading(atlas)               # built once per atlas, on the host
    corners = shading.corner_values(values)       # Color3f over 4 slots per patch
    patch, ok, s, t = atlas.lookup_point(pi, ray, active)
    value = shading.interpolate(corners, patch, s, t, ok)
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..atlas import geometry as g

CORNERS = 4
"""Corner slots per patch (a sub-triangle uses the first three)."""

# Patches whose normals differ by more than this angle do not share a corner.
CREASE_COSINE = 0.5

# Corner positions are quantised to this fraction of the scene's size before
# they are matched; the lattice points two triangles compute for one point
# differ by float64 rounding only.
_QUANTUM = 2.0**-20


class VertexShading:
    """The corner tables of one atlas (module docstring): per corner slot
    ``4 p + c`` the patches whose values it averages, with their weights."""

    def __init__(self, atlas):
        P = int(atlas.count)
        self.count = P
        slot, member, weight, mesh = _corner_weights(atlas) if P else (np.zeros(0, np.int64),) * 3 + (np.zeros(0),)
        self._slot = mi.UInt32(slot.astype(np.uint32))
        self._member = mi.UInt32(member.astype(np.uint32))
        self._weight = mi.Float(weight.astype(np.float32))
        self._mesh = mi.Bool(mesh.astype(bool))
        dr.make_opaque(self._slot, self._member, self._weight, self._mesh)

    def corner_values(self, values: mi.Color3f) -> mi.Color3f:
        """The value at every corner slot (``4 P`` entries): the area-weighted
        average of ``values`` (per patch) over the patches sharing the corner."""
        out = dr.zeros(mi.Color3f, CORNERS * self.count)
        v = dr.gather(mi.Color3f, values, self._member) * self._weight
        dr.scatter_reduce(dr.ReduceOp.Add, out, v, self._slot)
        return out

    def interpolate(self, corners: mi.Color3f, patch: mi.UInt32, s: mi.Float, t: mi.Float, active) -> mi.Color3f:
        """The corner values of ``patch`` (from :meth:`corner_values`) at the
        patch parameters ``(s, t)`` (:meth:`PatchAtlas.lookup_point`):
        barycentric in a sub-triangle, bilinear in a grid cell; zero where
        not ``active``."""
        mesh = dr.gather(mi.Bool, self._mesh, patch, active)
        w = (
            dr.select(mesh, 1.0 - s - t, (1.0 - s) * (1.0 - t)),
            dr.select(mesh, s, s * (1.0 - t)),
            dr.select(mesh, t, (1.0 - s) * t),
            dr.select(mesh, 0.0, s * t),
        )
        base = patch * CORNERS
        value = mi.Color3f(0.0)
        for c in range(CORNERS):
            value += w[c] * dr.gather(mi.Color3f, corners, base + c, active)
        return dr.select(active, value, 0.0)


def vertex_shading(atlas) -> VertexShading:
    """The :class:`VertexShading` of ``atlas``, built on first use and kept
    with it (it depends on the geometry alone, which a new atlas brings)."""
    shading = getattr(atlas, "_vertex_shading", None)
    if shading is None:
        shading = VertexShading(atlas)
        atlas._vertex_shading = shading
    return shading


# ------------------------------------------------------------ the host build
def _corner_weights(atlas):
    """``(slot, member, weight, mesh)``: for every pair of a corner slot and
    a patch sharing that corner, the slot, the patch and its weight (the
    patch's area over the sharing patches' total); per patch whether it is a
    sub-triangle."""
    P = int(atlas.count)
    kind = atlas.patch_kind()
    shape = atlas.patch_shape().astype(np.int64)
    code = atlas.patch_code().astype(np.int64)
    layer = (code >> 31) & 1
    mesh = kind == g.KIND_MESH
    area = np.asarray(atlas.area64, np.float64)

    # Each slot's key: (shape, layer, three integers naming the point).
    key = np.full((P, CORNERS, 5), -1, np.int64)
    key[:, :, 0] = shape[:, None]
    key[:, :, 1] = layer[:, None]
    used = np.zeros((P, CORNERS), bool)
    if mesh.any():
        key[mesh, :3, 2:] = _mesh_corner_points(atlas, np.flatnonzero(mesh), code[mesh])
        used[mesh, :3] = True
    grid = ~mesh
    if grid.any():
        key[grid, :, 2:] = _grid_corner_points(atlas, kind[grid], shape[grid], code[grid])
        used[grid, :] = True
    # Unused slots (a sub-triangle's fourth) get keys of their own, never
    # shared; so do the corners of a group of triangles (it has no lattice
    # corners: it is shown flat, its own value at its corners).
    grouped = np.zeros((P, CORNERS), bool)
    grouped[atlas.patch_triangles()[0][:, 1] > 0, :3] = True
    own = np.flatnonzero(~used.ravel() | grouped.ravel())
    flat = key.reshape(-1, 5)
    flat[own, 2] = -2 - own

    # Group the slots by key; every slot of a group averages every patch of it.
    _, group = np.unique(flat, axis=0, return_inverse=True)
    group = group.ravel()
    order = np.argsort(group, kind="stable")
    sorted_group = group[order]
    starts = np.flatnonzero(np.r_[True, sorted_group[1:] != sorted_group[:-1]])
    sizes = np.diff(np.r_[starts, sorted_group.size])
    size_of = np.repeat(sizes, sizes)
    start_of = np.repeat(starts, sizes)
    slot = np.repeat(order, size_of)
    offsets = np.arange(slot.size) - np.repeat(np.cumsum(size_of) - size_of, size_of)
    member = order[np.repeat(start_of, size_of) + offsets] // CORNERS
    # A patch with two corners at one point (a cell at a pole) counts once.
    pairs = np.unique(np.stack([slot, member], axis=1), axis=0)
    slot, member = pairs[:, 0], pairs[:, 1]
    keep = used.ravel()[slot]
    # Creases: only patches facing within 60 degrees of the slot's own patch.
    normal = _patch_normals(atlas)
    keep &= np.einsum("ij,ij->i", normal[slot // CORNERS], normal[member]) > CREASE_COSINE
    slot, member = slot[keep], member[keep]
    total = np.bincount(slot, weights=area[member], minlength=P * CORNERS)
    # (every used slot holds its own patch, of area > 0: the guard never acts)
    weight = np.divide(area[member], total[slot], out=np.zeros(slot.size), where=total[slot] > 0)
    return slot, member, weight, mesh


def _mesh_corner_points(atlas, patches, code):
    """The quantised positions (P_mesh, 3, 3) of the corners of mesh patches,
    in the order of :func:`geometry.subtriangle_corners` (a, b, c)."""
    tri = atlas.patch_element()[patches].astype(np.int64)
    n, p0, e1, e2 = atlas.triangles()
    res, p0, e1, e2 = n[tri].astype(np.float64), p0[tri], e1[tri], e2[tri]
    i = (code & g.CELL_MAX).astype(np.float64)
    j = ((code >> g.CELL_BITS) & g.CELL_MAX).astype(np.float64)
    down = (code & g.DOWN_BIT) != 0
    # Up: (i, j), (i+1, j), (i, j+1); down: (i+1, j+1), (i, j+1), (i+1, j) (lattice units).
    corners = [
        (np.where(down, i + 1, i), np.where(down, j + 1, j)),
        (np.where(down, i, i + 1), np.where(down, j + 1, j)),
        (np.where(down, i + 1, i), np.where(down, j, j + 1)),
    ]
    lo, hi = atlas.extent.lo, atlas.extent.hi
    quantum = _QUANTUM * max(float(np.linalg.norm(hi - lo)), 1e-30)
    out = np.empty((patches.size, 3, 3), np.int64)
    for k, (a, b) in enumerate(corners):
        p = p0 + e1 * (a / res)[:, None] + e2 * (b / res)[:, None]
        out[:, k] = np.rint(p / quantum).astype(np.int64)
    return out


def _grid_corner_points(atlas, kind, shape, code):
    """The names (P_grid, 4, 3) of the corners of grid cells: the grid point
    ``(u mod n_u, v)``, one point at each pole of a sphere and at a disk's
    centre; corners ``(iu, iv), (iu+1, iv), (iu, iv+1), (iu+1, iv+1)``."""
    table = atlas.grid_sizes().astype(np.int64)
    nu, nv = table[shape, 0], table[shape, 1]
    iu = code & g.CELL_MAX
    iv = (code >> g.CELL_BITS) & g.CELL_MAX
    out = np.zeros((code.size, 4, 3), np.int64)
    for k, (du, dv) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
        u, v = (iu + du) % nu, iv + dv
        collapsed = ((kind == g.KIND_SPHERE) & ((v == 0) | (v == nv))) | ((kind == g.KIND_DISK) & (v == 0))
        out[:, k, 0] = np.where(collapsed, 0, u)
        out[:, k, 1] = v
    return out


def _patch_normals(atlas) -> np.ndarray:
    """numpy (P, 3): the normal of every patch's side at its centre."""
    P = int(atlas.count)
    patch = dr.arange(mi.UInt32, P)
    centre = mi.Float(np.where(atlas.patch_kind() == g.KIND_MESH, 1.0 / 3.0, 0.5).astype(np.float32))
    _, n, _, _ = atlas.locate(patch, centre, centre)
    return np.asarray(n, np.float64).reshape(3, P).T  # Dr.Jit's arrays come as (3, P)
