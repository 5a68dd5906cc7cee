"""Volume elements: the voxel grid of a scene's participating medium, how
the medium is found, and the 3D DDA that steps lines through the voxels
(docs/design.md section 5, the paper's Fig. 7; the operator that carries
light through them is :mod:`si_mitsuba.transport.operators.media`).

**The medium.** A scene may hold one medium (``homogeneous``, or
``heterogeneous`` with any volume, e.g. a ``gridvolume`` density), attached
to one or more shapes, its *carriers*, as ``interior`` or ``exterior``
(:func:`scene_media`). Where it is: the side of a shape that names it
(``interior`` behind the normal, ``exterior`` on its side, as Mitsuba's
``target_medium``). A shape with a ``null`` BSDF and a medium is an
index-matched boundary (:func:`is_medium_boundary`): lines cross it
unchanged and the atlas gives it no patches. A shape inside a medium must
therefore name the medium on its outer side, as in Mitsuba.

**The voxels.** The medium is discretised on a regular grid of cubic voxels,
``resolution`` along the longest axis (cell size ``h``; by default the
``gridvolume``'s own resolution, else ``DEFAULT_RESOLUTION``) over the
bounding box of the carriers. A ``gridvolume`` extinction of cubic cells
at its own resolution (or ``k`` times it) gives the voxels its own cells
instead (each cut into ``k^3``): side and lattice the grid's, over the
carriers' box cut to the grid's box (the medium is empty outside it), so
a ``nearest`` grid is held exactly (every voxel centre is a grid point at
``k = 1``)
(a grid offset from the carriers' box by part of a cell, as Mitsuba's
``participating_media`` test scenes, was otherwise resampled between its
points, a bias where the grid varies from cell to cell). Each voxel holds ``sigma_t`` and the
single-scattering ``albedo`` (RGB), read from Mitsuba by
``Medium.get_scattering_coefficients`` at the voxel centre (a resampling of
a gridvolume: the midpoint rule), and the phase function's direction bins
(:class:`~si_mitsuba.transport.media.phase.PhaseKernel`: one bin when isotropic,
``K = 6 n^2`` for Henyey-Greenstein). The medium's region is what the
surfaces delimit: a voxel cut by the boundary only scatters on the part of
the lines inside. A grid whose state would not fit in ``max_bytes`` is
refused before anything is allocated, with its size.

**The DDA** (Amanatides and Woo: :meth:`VolumeElements.cells` and
:meth:`VolumeElements.advance`) steps a line from voxel face to voxel face,
so every step lies in one voxel and its optical depth is exact for the
voxels' piecewise-constant ``sigma_t``.

Every voxel of the medium's grids is checked before resampling (finite,
``sigma_t >= 0``, ``albedo`` in [0, 1]), so a bad value between the coarse
voxel centres is refused too, naming the medium and the parameter.

What it leaves out: more than one medium, a sensor in a medium that no
shape carries, or whose ``medium`` is not the one the shapes put at the
camera (:func:`check_sensor_media`), spectrally varying extinction
(refused) and phase functions other than isotropic and Henyey-Greenstein
(refused by name, :func:`~si_mitsuba.transport.media.phase.describe_phase`).
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from ...checks import check_int
from ...errors import MediaError
from ..lines import ShapeSlots, is_instance, shape_label, walk_lines
from ..textures import check_data, data_parameters
from .phase import DEFAULT_PHASE_BINS, PhaseKernel, describe_phase

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DEFAULT_RESOLUTION",
    "MediaError",
    "VolumeElements",
    "check_sensor_media",
    "grid_resolution",
    "is_medium_boundary",
    "scene_media",
    "state_bytes",
]

DEFAULT_RESOLUTION = 16

# Bytes per voxel and bin: the collided light, the iterate, the operator's
# output and the contraction's sum (float32 RGB), the running float64 sum
# and the float32 mean; and per voxel sigma_t, albedo and the optical depth.
_BYTES_PER_BIN = 4 * 3 * 5 + 8 * 3
_BYTES_PER_VOXEL = 4 * (1 + 3 + 1)
DEFAULT_MAX_BYTES = 2**31


def is_medium_boundary(shape) -> bool:
    """Whether ``shape`` is an index-matched boundary of a medium (a ``null``
    BSDF and a medium on a side): light crosses it unchanged."""
    bsdf = shape.bsdf()
    if bsdf is None or (shape.interior_medium() is None and shape.exterior_medium() is None):
        return False
    sides = int(mi.BSDFFlags.FrontSide) | int(mi.BSDFFlags.BackSide)
    return int(bsdf.flags()) & ~sides == int(mi.BSDFFlags.Null)


def medium_sides(scene: mi.Scene) -> mi.Vector3u:
    """Per shape of ``scene.shapes()``: whether its interior carries a medium,
    whether its exterior does, and whether it is an index-matched boundary
    (:func:`is_medium_boundary`), as 0 / 1."""
    table = np.zeros((len(scene.shapes()), 3), dtype=np.uint32)
    for i, shape in enumerate(scene.shapes()):
        table[i] = (shape.interior_medium() is not None, shape.exterior_medium() is not None, is_medium_boundary(shape))
    return mi.Vector3u(table[:, 0], table[:, 1], table[:, 2])


def first_transition(scene: mi.Scene, sides: mi.Vector3u, o: mi.Point3f, w: mi.Vector3f, active, eps: float):
    """``(found, inside, slot, front)`` along the rays ``o + t w``: whether
    they meet a medium transition (a surface that names a medium on either
    side, as Mitsuba's ``is_medium_transition``; surfaces naming none are
    passed: ``volpath``'s rays keep their medium at them), whether the side
    of the first one that they arrive on carries the medium (so whether
    ``o`` lies in it), its slot (``lines.ShapeSlots``) and whether that side
    is its exterior (the side its normal faces). ``sides``: :func:`medium_sides`."""
    slots = ShapeSlots(scene)

    def visit(ray, pi, hit, state):
        found, inside, slot, front = state
        index = slots.of(pi, hit)
        carries = dr.gather(mi.Vector3u, sides, index, hit)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.Minimal, hit)
        arrives_front = dr.dot(si.n, ray.d) < 0
        first = hit & ~found & ((carries.x != 0) | (carries.y != 0))
        inside = dr.select(first, dr.select(arrives_front, carries.y, carries.x) != 0, inside)
        slot = dr.select(first, index, slot)
        front = dr.select(first, arrives_front, front)
        return found | first, inside, slot, front

    state = (mi.Bool(False), mi.Bool(False), mi.UInt32(0), mi.Bool(False))
    # (nothing of it is differentiated: a shape's interaction would otherwise record another live scene's
    # parameters with gradients, as the operators' walks would, design 5.13)
    with dr.suspend_grad():
        return walk_lines(scene, mi.Point3f(o), mi.Vector3f(w), mi.Bool(active), eps, visit, state)


def scene_media(scene: mi.Scene):
    """``(medium, carriers)``: the scene's one medium and the indices (into
    ``scene.shapes()``) of the shapes it is attached to; ``(None, [])`` for a
    scene without a medium."""
    found, carriers = {}, []
    for index, shape in enumerate(scene.shapes()):
        for m in (shape.interior_medium(), shape.exterior_medium()):
            if m is not None:
                found[m.ptr] = m
                carriers.append(index)
    if len(found) > 1:
        names = ", ".join(m.id() or m.class_name() for m in found.values())
        raise MediaError(f"the scene has {len(found)} media ({names}); the volume elements support one")
    if not found:
        return None, []
    medium = next(iter(found.values()))
    for shape in scene.shapes():
        if is_instance(shape):
            # A hit on an instance reports its shape's index within the group
            # (lines.ShapeSlots), which the medium's tables do not read.
            raise MediaError(
                f"{shape_label(shape)}: instances of shape groups are not supported in a scene with a medium "
                f"('{medium.id() or medium.class_name()}'); flatten the instance (copies of the group's shapes, "
                "each with to_world = the instance's to_world times its own)"
            )
    return medium, sorted(set(carriers))


def check_sensor_media(scene: mi.Scene, medium) -> None:
    """Refuse a sensor placed in a medium (its ``medium`` parameter) other
    than ``medium``, the one the shapes carry (None: no shape carries one).
    The view marches through the medium the shapes delimit, so a medium
    named by the sensor alone would be ignored: the image would show the
    surfaces as if the camera sat in vacuum. With a medium, refuse too a
    sensor whose ``medium`` (the one, or none) differs from where the
    shapes put the camera (:func:`_check_camera_side`): Mitsuba's
    ``volpath`` follows the sensor's, the view the shapes', so the scene
    is ambiguous."""
    for index, sensor in enumerate(scene.sensors()):
        own = sensor.get_medium()
        if own is None or (medium is not None and own.ptr == medium.ptr):
            continue
        sensor_name = sensor.id() or f"{sensor.class_name()} {index}"
        own_name = own.id() or own.class_name()
        carried = (
            f"which is not the medium the shapes carry ('{medium.id() or medium.class_name()}')"
            if medium is not None
            else "which no shape carries"
        )
        raise MediaError(
            f"sensor '{sensor_name}': it sits in medium '{own_name}', {carried}; a sensor in a medium "
            f"that no shape delimits is not supported yet (the view would ignore the medium around "
            f"the camera): attach '{own_name}' to the shape enclosing the sensor as its interior or "
            f"exterior"
        )
    if medium is not None:
        for index, sensor in enumerate(scene.sensors()):
            _check_camera_side(scene, sensor, index, medium)


# Camera rays per side of the film that the sensor's medium is checked on.
_CAMERA_GRID = 8


def _check_camera_side(scene: mi.Scene, sensor, index: int, medium) -> None:
    """Refuse a sensor whose ``medium`` (the fog, or none) is not the one the
    shapes put at the camera: the side of the first surface each camera ray
    meets (:data:`_CAMERA_GRID` squared rays over the film), as the view
    judges it. Mitsuba's ``volpath`` starts the camera's rays in the
    sensor's medium, the transport in the shapes', so such a scene has two
    answers."""
    n = _CAMERA_GRID
    u = ((np.arange(n * n) % n + 0.5) / n).astype(np.float32)
    v = ((np.arange(n * n) // n + 0.5) / n).astype(np.float32)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(u, v), mi.Point2f(0.5, 0.5))
    ray = mi.Ray3f(ray)
    eps = 1e-5 * max(float(dr.norm(scene.bbox().extents())), 1e-6)
    found, inside, slot, front = first_transition(scene, medium_sides(scene), ray.o, ray.d, True, eps)
    # (the first surface that names a medium; surfaces naming none are passed, as volpath's rays do)
    hit, inside, shape, front = (np.asarray(x) for x in (found, inside, slot, front))
    shapes = scene.shapes()
    named = sensor.get_medium() is not None
    wrong = np.flatnonzero(inside != named)
    if wrong.size == 0:
        return
    sensor_name = sensor.id() or f"{sensor.class_name()} {index}"
    fog = medium.id() or medium.class_name()
    first = wrong[0]
    if not hit[first]:
        where = "its rays leave the scene without meeting a shape that names a medium"
        fix = f"if the camera sits in '{fog}', enclose it in a shape carrying '{fog}' on the side facing it"
    else:
        culprit = shape_label(shapes[int(shape[first])])  # (its id, or where a shape without one is)
        side, other = ("exterior", "interior") if front[first] else ("interior", "exterior")
        facing = "the side its normals face" if side == "exterior" else "behind its normals"
        held = f"carries '{fog}'" if inside[first] else f"carries no medium ('{fog}' is its {other})"
        where = f"its rays first meet {culprit} on its {side} ({facing}), which {held}"
        fix = f"if the camera sits in '{fog}', make '{fog}' the {side} of {culprit}"
    if named:
        said = f"sits in medium '{fog}' (its 'medium' parameter), but the shapes put the camera outside it: {where}"
        fix += "; if not, drop the sensor's medium"
    else:
        said = f"names no medium, but the shapes put the camera in '{fog}': {where}"
        ref = f'<ref name="medium" id="{fog}"/>'
        fix = f"give the sensor the medium '{fog}' ({ref}), or take '{fog}' off the {side} of {culprit}"
    raise MediaError(
        f"sensor '{sensor_name}' {said}. Mitsuba's volpath starts camera rays in the sensor's medium and the "
        f"transport where the shapes put it, so the scene is ambiguous: {fix}"
    )


def grid_resolution(medium) -> int | None:
    """The longest axis of the medium's ``sigma_t`` grid (a ``gridvolume``),
    or None when its extinction is not a grid."""
    params = mi.traverse(medium)
    if "sigma_t.data" not in params.keys():
        return None
    shape = params["sigma_t.data"].shape
    return int(max(shape[:3])) if len(shape) == 4 else None


def grid_lattice(medium):
    """``(lo, hi, resolution)`` of the medium's ``sigma_t`` grid (a
    ``gridvolume``: its box in world space and its voxels per axis, numpy),
    or None when its extinction is not a grid."""
    params = mi.traverse(medium)
    if "sigma_t.data" not in params.keys():
        return None
    shape = params["sigma_t.data"].shape
    volume = params.properties["sigma_t.data"][2]  # (the GridVolume holding the data)
    if len(shape) != 4 or not hasattr(volume, "bbox"):
        return None
    box = volume.bbox()
    res = np.array([shape[2], shape[1], shape[0]], dtype=np.int64)  # the data is [z, y, x, channels]
    return np.array(box.min, np.float64), np.array(box.max, np.float64), res


def _aligned(lo, hi, grid_lo, grid_hi, grid_res, k: int = 1):
    """``(lo, h, res)``: voxels that are the grid's own cells cut into ``k^3``
    (side ``h``, corners on its lattice) over the carriers' box ``lo``..``hi``
    cut to the grid's box (outside it the medium is empty), or None when the
    grid's cells are not cubes or the boxes do not overlap."""
    cell = (grid_hi - grid_lo) / grid_res
    if not (cell.max() > 0 and np.allclose(cell, cell.max(), rtol=1e-5)):
        return None
    h = float(cell.max()) / k
    a, b = np.maximum(lo, grid_lo), np.minimum(hi, grid_hi)
    if np.any(b <= a):
        return None
    first = np.floor((a - grid_lo) / h + 1e-6)
    last = np.ceil((b - grid_lo) / h - 1e-6)
    return grid_lo + first * h, h, np.maximum(last - first, 1).astype(np.int64)


def state_bytes(res, bins: int = 1) -> int:
    """Bytes the volume state of a grid of ``res`` voxels with ``bins``
    direction bins each takes (voxel tables, iterate, sums, mean)."""
    return int(np.prod(res, dtype=np.int64)) * (_BYTES_PER_VOXEL + int(bins) * _BYTES_PER_BIN)


def _check_grids(medium, name: str) -> None:
    """Every voxel of the medium's grids (``gridvolume`` data, before
    resampling and before ``scale``): finite, ``sigma_t`` >= 0 and ``albedo``
    in [0, 1]. The voxel centres of a coarser grid would miss a bad value
    between them."""
    bounds = {"sigma_t": (0.0, None), "albedo": (0.0, 1.0)}
    for parameter, source, data in data_parameters(medium):
        lo, hi = bounds.get(parameter.split(".")[0], (None, None))
        check_data(
            data, f"medium '{name}': parameter '{parameter}' (volume {source}, before resampling)", MediaError, lo, hi
        )


class CellWalk(NamedTuple):
    """The start of a 3D DDA through the voxels (:meth:`VolumeElements.cells`)."""

    t: mi.Float  # where the segment enters the grid (clipped)
    t_end: mi.Float  # where it leaves it
    cell: mi.Vector3i  # the voxel at the start
    t_next: mi.Vector3f  # where the line crosses each axis' next face
    t_delta: mi.Vector3f  # the distance between faces along each axis
    step: mi.Vector3i  # +1 or -1 per axis
    active: mi.Bool  # the segments that cross the grid


class CellStep(NamedTuple):
    """One DDA step (:meth:`VolumeElements.advance`)."""

    exit: mi.Float  # where the line leaves voxel ``voxel``
    voxel: mi.UInt32  # the flat index of the voxel left
    cell: mi.Vector3i  # the next voxel
    t_next: mi.Vector3f
    inside: mi.Bool  # whether the next voxel is in the grid


class VolumeElements:
    """The voxels of the scene's medium (module docstring): ``count``,
    ``resolution`` (3 ints), ``lo``/``hi`` corners, ``cell`` (3 floats),
    ``sigma_t`` (``mi.Float``), ``albedo`` (``mi.Color3f``), ``centres``
    (numpy ``(V, 3)``, x fastest) and ``phase`` (the ``PhaseKernel``:
    ``phase.count`` direction bins per voxel)."""

    def __init__(
        self,
        scene: mi.Scene,
        resolution: int | None = None,
        max_bytes: int = DEFAULT_MAX_BYTES,
        phase_bins: int = DEFAULT_PHASE_BINS,
    ):
        medium, carriers = scene_media(scene)
        if medium is None:
            raise MediaError("scene: no medium (attach one to a shape as interior or exterior)")
        if resolution is None:
            resolution = grid_resolution(medium) or DEFAULT_RESOLUTION
        resolution = check_int(resolution, "parameter media_resolution", 1, error=MediaError)
        self.medium, self.carriers = medium, carriers
        name = medium.id() or medium.class_name()
        self.name = name
        g, isotropic, bins = describe_phase(medium, phase_bins)
        _check_grids(medium, name)

        # ------------------------------------------------------------ grid over the carriers' bounding box
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for i in carriers:
            b = scene.shapes()[i].bbox()
            lo = np.minimum(lo, np.array(b.min, dtype=np.float64))
            hi = np.maximum(hi, np.array(b.max, dtype=np.float64))
        extent = hi - lo
        if not (np.all(np.isfinite(extent)) and extent.max() > 0):
            raise MediaError(f"medium '{name}': the shapes carrying it have an empty or infinite bounding box")
        h = float(extent.max()) / int(resolution)
        res = np.maximum(np.ceil(extent / h - 1e-9).astype(np.int64), 1)
        lattice = grid_lattice(medium)
        if lattice is not None:
            # the grid's own cells, or each cut into k^3 where the resolution is k times the grid's
            k, rest = divmod(int(resolution), int(lattice[2].max()))
            if k >= 1 and rest == 0:
                lo, h, res = _aligned(lo, hi, *lattice, k) or (lo, h, res)
        size = state_bytes(res, bins)
        if size > int(max_bytes):
            state = (
                ""
                if isotropic
                else (
                    f" with Henyey-Greenstein (g = {g:g}) state in {bins} direction "
                    f"bins per voxel (media_phase_bins {phase_bins})"
                )
            )
            advice = "lower media_resolution" + ("" if isotropic else " or media_phase_bins")
            raise MediaError(
                f"medium '{name}': a {res[0]} x {res[1]} x {res[2]} grid{state} needs about "
                f"{size / 2**20:.0f} MiB, more than the limit (max_bytes) of "
                f"{int(max_bytes) / 2**20:.0f} MiB; {advice}"
            )
        self.phase = PhaseKernel() if isotropic else PhaseKernel(g, phase_bins, isotropic=False)
        self.lo, self.resolution = lo, res
        self.cell = np.full(3, h)
        self.hi = lo + res * h
        self.count = int(np.prod(res))

        # ------------------------------------------------------------ sigma_t and albedo at the voxel centres
        ix, iy, iz = np.meshgrid(*[np.arange(n) for n in res], indexing="ij")
        centres = np.stack([a.ravel(order="F") for a in (ix, iy, iz)], axis=1)  # x fastest
        centres = lo + (centres + 0.5) * h
        self.centres = centres
        mei = dr.zeros(mi.MediumInteraction3f, self.count)
        mei.p = mi.Point3f(*[centres[:, k].astype(np.float32) for k in range(3)])
        mei.t = mi.Float(0)
        sigma_s, _, sigma_t = medium.get_scattering_coefficients(mei, True)
        st = np.stack([np.asarray(sigma_t[k], dtype=np.float64) for k in range(3)], axis=1)
        ss = np.stack([np.asarray(sigma_s[k], dtype=np.float64) for k in range(3)], axis=1)
        self._validate(st, ss)
        if np.ptp(st, axis=1).max(initial=0.0) > 1e-6 * max(st.max(initial=0.0), 1e-30):
            raise MediaError(
                f"medium '{name}': sigma_t varies between colour channels; the volume elements "
                f"need one extinction per voxel: give it a grey sigma_t (one value for all channels; "
                f"a colour can go into the albedo), or render the scene with volpath"
            )
        sig = st[:, 0]
        alb = np.divide(ss, st, out=np.zeros_like(ss), where=st > 0)
        self.sigma_t = mi.Float(sig.astype(np.float32))
        self.albedo = mi.Color3f(np.clip(alb, 0, 1).T.astype(np.float32))
        self.sigma_t_numpy, self.albedo_numpy = sig, alb
        dr.make_opaque(self.sigma_t, self.albedo)

    def _validate(self, st, ss):
        name = self.name
        for what, a in (("sigma_t (density x scale)", st), ("sigma_s (albedo x sigma_t)", ss)):
            if not np.all(np.isfinite(a)):
                raise MediaError(
                    f"medium '{name}': {what} is NaN or infinite at "
                    f"{int((~np.isfinite(a)).any(axis=1).sum())} voxel centres"
                )
            if (a < 0).any():
                raise MediaError(
                    f"medium '{name}': {what} is negative at {int((a < 0).any(axis=1).sum())} "
                    f"voxel centres (minimum {a.min():g})"
                )
        alb = np.divide(ss, st, out=np.zeros_like(ss), where=st > 0)
        if (alb > 1 + 1e-5).any():
            raise MediaError(
                f"medium '{name}': albedo above 1 (maximum {alb.max():g}) at "
                f"{int((alb > 1 + 1e-5).any(axis=1).sum())} voxel centres"
            )

    # ------------------------------------------------------------ the 3D DDA
    def cells(self, o: mi.Point3f, w: mi.Vector3f, t0, t1, active):
        """The start of a 3D DDA (Amanatides and Woo) of the segments ``o + t
        w``, ``t`` in [t0, t1], through the voxels: ``(t, t_end, cell,
        t_next, t_delta, step, active)``. The segment is clipped to the grid
        (outside it nothing scatters); ``cell`` (``Vector3i``) is the voxel
        at the clipped start, ``t_next`` where the line crosses each axis'
        next face, ``t_delta`` the distance between faces along each axis,
        ``step`` the direction (+1 or -1) of each axis. See :meth:`advance`."""
        h = float(self.cell[0])
        res = [int(n) for n in self.resolution]
        # A zero component would give 0 * inf = NaN at a face: a tiny one
        # never reaches the next face instead.
        w = mi.Vector3f(*[dr.select(dr.abs(w[k]) < 1e-30, 1e-30, w[k]) for k in range(3)])
        inv = dr.rcp(w)
        a = (mi.ScalarPoint3f(*self.lo) - o) * inv
        b = (mi.ScalarPoint3f(*self.hi) - o) * inv
        near, far = dr.minimum(a, b), dr.maximum(a, b)
        t = dr.maximum(mi.Float(t0), dr.maximum(near.x, dr.maximum(near.y, near.z)))
        t_end = dr.minimum(mi.Float(t1), dr.minimum(far.x, dr.minimum(far.y, far.z)))
        active = mi.Bool(active) & (t < t_end)
        # The voxel just past the start (a start on a face belongs ahead).
        probe = dr.fma(w, t + dr.minimum(1e-4 * h, 0.5 * (t_end - t)), o)
        q = (probe - mi.ScalarPoint3f(*self.lo)) * (1.0 / h)
        cell = mi.Vector3i(*[dr.clip(mi.Int32(dr.floor(q[k])), 0, res[k] - 1) for k in range(3)])
        up = [w[k] > 0 for k in range(3)]
        t_next = mi.Vector3f(
            *[(float(self.lo[k]) + mi.Float(cell[k] + dr.select(up[k], 1, 0)) * h - o[k]) * inv[k] for k in range(3)]
        )
        t_delta = mi.Vector3f(*[h * dr.abs(inv[k]) for k in range(3)])
        step = mi.Vector3i(*[dr.select(up[k], 1, -1) for k in range(3)])
        return CellWalk(t, t_end, cell, t_next, t_delta, step, active)

    def advance(self, t, t_end, cell, t_next, t_delta, step):
        """One DDA step: ``(te, v, cell, t_next, inside)``, the line leaves
        voxel ``v`` (flat index of ``cell``) at ``te`` (at most ``t_end``)
        and moves to the next voxel across the nearest face; ``inside``
        whether that one is still in the grid."""
        res = [int(n) for n in self.resolution]
        te = dr.clip(dr.minimum(t_next.x, dr.minimum(t_next.y, t_next.z)), t, t_end)
        v = mi.UInt32(cell.x + res[0] * (cell.y + res[1] * cell.z))
        x = (t_next.x <= t_next.y) & (t_next.x <= t_next.z)
        y = ~x & (t_next.y <= t_next.z)
        z = ~x & ~y
        cell = mi.Vector3i(
            cell.x + dr.select(x, step.x, 0), cell.y + dr.select(y, step.y, 0), cell.z + dr.select(z, step.z, 0)
        )
        t_next = mi.Vector3f(
            t_next.x + dr.select(x, t_delta.x, 0.0),
            t_next.y + dr.select(y, t_delta.y, 0.0),
            t_next.z + dr.select(z, t_delta.z, 0.0),
        )
        inside = (
            (cell.x >= 0) & (cell.x < res[0]) & (cell.y >= 0) & (cell.y < res[1]) & (cell.z >= 0) & (cell.z < res[2])
        )
        return CellStep(te, v, cell, t_next, inside)

    def __repr__(self):
        r = self.resolution
        return (
            f"VolumeElements[medium='{self.name}', grid={r[0]}x{r[1]}x{r[2]}, cell={self.cell[0]:g}, "
            f"phase={self.phase!r}]"
        )
