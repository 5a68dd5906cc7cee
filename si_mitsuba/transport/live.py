"""Live scene parameters: what the transport read from the scene follows
``params.update()`` (docs/design.md section 5.12).

The atlas, the operator and the iteration are built from the scene's values
at one moment: the reflectance and emission of every patch, the first shot
of delta emitters, the geometry, a medium's voxels. A change made later
through ``mi.traverse(scene)`` must reach them before the next step, or the
iteration converges to the old scene's solution without a sign of it.

:class:`SceneWatch` keeps a fingerprint of the scene's parameters: for
each key of ``mi.traverse(scene)`` the Dr.Jit variable ids of its value
(``dr.detail.collect_indices``, JIT and AD ids both: assigning a value, a
scatter into it, or enabling its gradient makes new ones), or the value
itself when it is no Dr.Jit array. No value is read from the device; the
scene graph is traversed once per mark, and a check reads the watched
values through the handles the mark kept (:class:`SceneWatch`).

Dr.Jit reuses the id of a freed variable: ``params[key] = new; params.update()``
frees the old value, and the new one often gets its very id, so comparing ids
alone misses the change (a sweep over four reflectances read the first one's
answer four times; Mitsuba assigns into the member in place, so even a
reference to the value's Python object follows the new variables). The
fingerprint therefore holds its own references to the variables it took the
ids of (``dr.detail.update_indices``: a copy of the value that borrows the same
variables): while it lives, no other variable can get those ids, and a scatter
into a watched value copies (its reference count is above one), so an equal id
is the same variable, never a new one. The cost is the old variables' memory
until the next ``mark()``, and only for values that changed. A key's class
is the first object above it in the parameter hierarchy that the transport
knows: a BSDF (``material``), an emitter (``emission``, or ``delta`` for
point, spot and directional emitters, whose light enters as the first
shot), a shape (``geometry``), a medium, volume or phase function
(``media``). The sensor (the display reads it at every render), the
integrator (its settings refuse changes on their own) and the scene's own
flags are not watched.

The fingerprint is conservative: an assignment of an equal value (a new
variable) counts as a change and costs a refresh, never a stale result.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .lines import SceneLink

MATERIAL, EMISSION, DELTA, GEOMETRY, MEDIA = "material", "emission", "delta", "geometry", "media"
"""The classes of a change (module docstring)."""

CLASSES = (MATERIAL, EMISSION, DELTA, GEOMETRY, MEDIA)


def classify(node, hierarchy: dict) -> str | None:
    """The class of a parameter held by ``node`` (a Mitsuba object), from the
    first object above it (itself included) that the transport reads; None
    for what it does not (the sensor, the integrator, the scene)."""
    while node is not None:
        if isinstance(node, (mi.Sensor, mi.Film, mi.Sampler, mi.ReconstructionFilter, mi.Integrator, mi.Scene)):
            return None
        if isinstance(node, mi.BSDF):
            return MATERIAL
        if isinstance(node, mi.Emitter):
            return (
                EMISSION
                if mi.has_flag(node.flags(), mi.EmitterFlags.Surface)
                or mi.has_flag(node.flags(), mi.EmitterFlags.Infinite)
                else DELTA
            )
        if isinstance(node, mi.Shape):
            return GEOMETRY
        if isinstance(node, (mi.Medium, mi.PhaseFunction, mi.Volume)):
            return MEDIA
        node = hierarchy.get(node, (None, 0))[0]
    return None


def fingerprint(handles, hold: bool) -> tuple[dict, list]:
    """``({key: ids}, held)`` of ``handles``, ``(key, value, value_type,
    node)`` as ``params.properties`` gives them (``value_type`` None:
    ``value`` is the value; else a handle through which ``mi.get_property``
    reads the member's current value): the Dr.Jit variable ids of each
    value, or the value where it has none (module docstring). With
    ``hold``, ``held`` holds references to those variables, which keeps
    their ids from being reused while the fingerprint is kept."""
    out, held = {}, []
    for key, value, value_type, node in handles:
        if value_type is not None:
            value = mi.get_property(value, value_type, node)
        ids = dr.detail.collect_indices(value) if _is_jit(value) else []
        if ids:
            out[key] = tuple(ids)
            if hold:
                held.append(dr.detail.update_indices(value, ids))
        else:  # no Dr.Jit variable (a scalar transform, a list of numbers): its content
            out[key] = _plain(value)
    return out, held


class SceneWatch:
    """The fingerprint of one scene's watched parameters (module docstring),
    taken when the transport was built or refreshed. ``changes()``
    compares the scene now against it and returns the classes of what
    changed (an empty set: nothing); ``mark()`` takes the fingerprint
    anew.

    ``mark()`` traverses the scene and keeps, for each watched key, the
    handle through which ``mi.get_property`` reads the member's current
    value (and the object that holds it: a BSDF, emitter, shape or medium,
    never the scene or the integrator, so no reference cycle through the
    scene's own integrator). ``changes()`` reads the values through those
    handles: no traversal, which cost a whole check's time again (a step
    checks once). The keys are those of the objects the scene was loaded
    with: ``SceneParameters`` sets values, it never adds or removes an
    object, and every rebuild of the transport marks anew."""

    def __init__(self, scene):
        self.link = SceneLink.of(scene)  # the scene, or a transport's link to it
        self.mark()

    def changes(self) -> set:
        """The classes of the watched parameters that differ from the
        fingerprint (their keys: :attr:`changed`)."""
        now, _ = fingerprint(self._handles, hold=False)
        self.changed = [k for k in self.classes if now[k] != self._print[k]]
        return {self.classes[k] for k in self.changed}

    def changed_objects(self) -> list:
        """The Mitsuba objects that hold the parameters the last
        :meth:`changes` found changed (a texture, a BSDF, an emitter):
        what a refresh of the materials must evaluate again."""
        nodes = {key: node for key, _, _, node in self._handles}
        return [nodes[k] for k in self.changed]

    def mark(self) -> None:
        """Take the fingerprint (and the classes of the keys) of the scene as it is now."""
        params = mi.traverse(self.link.scene)
        self.classes = {}
        for key, (_, _, node, _) in params.properties.items():
            kind = classify(node, params.hierarchy)
            if kind is not None:
                self.classes[key] = kind
        self._handles = [(key, *params.properties[key][:3]) for key in self.classes]
        # Held with gradients resumed: a mark inside mi.render (dr.suspend_grad) held the JIT variables but not
        # the AD ones, so a value given a new gradient variable could take the old one's id and look unchanged.
        with dr.resume_grad():
            self._print, self._held = fingerprint(self._handles, hold=True)
        self.changed = []


def _is_jit(value) -> bool:
    # None (a hair BSDF's unset sigma_a) is a plain value: the type checks refuse it.
    if value is None:
        return False
    return dr.is_array_v(value) or dr.is_struct_v(value) or isinstance(value, (list, tuple))


def _plain(value):
    """A host value as a comparable key: numbers and strings themselves, the
    content of scalar Dr.Jit values and lists of them (a bitmap's ``to_uv``
    is a ``ScalarTransform3f``: its matrix), Mitsuba objects by identity."""
    if isinstance(value, (bool, int, float, str, type(None))):
        return value
    if isinstance(value, (list, tuple)):
        return tuple(_plain(v) for v in value)
    if dr.is_struct_v(value):  # a transform: its matrix
        value = value.matrix
    if dr.is_array_v(value):
        return ("content", repr(np.asarray(value, dtype=np.float64).tolist()))
    return id(value)
