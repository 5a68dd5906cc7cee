"""The camera samples of several views in one wavefront (docs/design.md
section 5.13, "Views of one round").

:func:`view_images` renders the images of K sensors of one scene through a
per-ray ``radiance(ray, sampler, active)`` (a display), tracing the display
once for all of them. The views whose films sample the same grid (crop
size and offset, border, samples per pixel, shutter, aperture, the kind of
sampler) form one wavefront of ``K n`` camera samples, ``n`` a view's, as
one film K times as large would: lane ``k n + j`` is sample ``j`` of view
``k``, its ray drawn through the ``k``-th sensor by a virtual call
(``mi.SensorPtr``), its random numbers from one sampler (a clone of the
first view's, seeded with ``seed`` for the ``K n`` lanes, as Mitsuba's
``ADIntegrator.prepare`` seeds one view's for ``n``; so the first view's
camera samples are those ``mi.render`` draws for it). Each view's slice is
then gathered and splatted into its own film
(``ADIntegrator._splat_to_block``), the film prepared just before (views
may share a film object: Mitsuba merges equal ones), and developed. A view
alone in its group is rendered exactly as Mitsuba's ``ADIntegrator.render``
does (its own ``prepare`` and ``sample_rays``).

What it buys: the display's program (its intersections, BSDF and emitter
calls, patch lookups) is recorded and, with AD, transposed once for the K
views instead of K times: at the optimisation pace's small films the
recording, not the rays, is most of a view's cost. What stays a view's:
its sensor's ray program (inside the virtual call), its gather, block and
development.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ...errors import ParameterError
from ..lines import SceneLink

__all__ = ["view_groups", "view_images"]


def _grid(sensor: mi.Sensor, spp: int) -> tuple:
    """What fixes the map from a view's lanes to its camera samples and their
    values: views with equal values can share a wavefront (and the first's
    sampler)."""
    film = sensor.film()
    samples = int(spp) if spp else int(sensor.sampler().sample_count())
    return (
        tuple(int(v) for v in film.crop_size()),
        tuple(int(v) for v in film.crop_offset()),
        bool(film.sample_border()),
        int(film.rfilter().border_size()) if film.sample_border() else 0,
        samples,
        float(sensor.shutter_open()),
        float(sensor.shutter_open_time()),
        bool(sensor.needs_aperture_sample()),
        str(sensor.sampler()).split("[")[0].strip(),  # the sampler's kind (IndependentSampler, ...)
    )


def view_groups(scene: mi.Scene, sensors: list, spp: int) -> list:
    """The indices of ``sensors`` (Sensors of ``scene``) in groups that share
    a wavefront (:func:`_grid`), each group in the given order, the groups
    in the order of their first view. A sensor that is not one of the
    scene's (a virtual call reaches only those) is a group of its own."""
    in_scene = {id(s) for s in scene.sensors()}
    groups: dict = {}
    for k, sensor in enumerate(sensors):
        key = _grid(sensor, spp) if id(sensor) in in_scene else ("alone", k)
        groups.setdefault(key, []).append(k)
    return list(groups.values())


def _prepare(sensors: list, seed, spp: int):
    """Mitsuba's ``ADIntegrator.prepare`` for the wavefront of ``sensors``
    but the films (:func:`view_images` prepares each as it splats: views
    may share one, Mitsuba's XML parser merging equal films): one sampler
    (the first view's, cloned) seeded for all their lanes. Returns ``(sampler, spp, n)``, ``n`` a
    view's lanes."""
    film = sensors[0].film()
    sampler = sensors[0].sampler().clone()
    if spp != 0:
        sampler.set_sample_count(spp)
    spp = sampler.sample_count()
    sampler.set_samples_per_wavefront(spp)
    size = film.crop_size()
    if film.sample_border():
        size += 2 * film.rfilter().border_size()
    n = int(dr.prod(size)) * spp
    if n * len(sensors) > 2**32:
        raise ParameterError(
            f"view_images: {len(sensors)} views of {n} camera samples each exceed 2^32 in one wavefront; "
            "render fewer views at once or fewer samples per pixel"
        )
    sampler.seed(seed, n * len(sensors))
    return sampler, spp, n


def _sample_rays(scene: mi.Scene, sensors: list, sampler: mi.Sampler, n: int):
    """Mitsuba's ``ADIntegrator.sample_rays`` for the wavefront of
    ``sensors`` (module docstring): ``(ray, weight, pixel, pos)`` over the
    ``K n`` lanes, ``pixel`` each lane's pixel on its own film and ``pos``
    its continuous position (a box filter splats at the pixel)."""
    film = sensors[0].film()
    film_size, border = film.crop_size(), film.rfilter().border_size()
    if film.sample_border():
        film_size += 2 * border
    spp = sampler.sample_count()
    lane = dr.arange(mi.UInt32, n * len(sensors))
    view = lane // n
    idx = lane - view * n
    log_spp = dr.log2i(spp)
    idx = idx >> log_spp if 1 << log_spp == spp else idx // spp
    pos = mi.Vector2i()
    pos.y = idx // film_size[0]
    pos.x = dr.fma(mi.UInt32(mi.Int32(-film_size[0])), pos.y, idx)
    if film.sample_border():
        pos -= border
    pos += mi.Vector2i(film.crop_offset())
    pos_f = mi.Vector2f(pos) + sampler.next_2d()
    scale = dr.rcp(mi.ScalarVector2f(film.crop_size()))
    offset = -mi.ScalarVector2f(film.crop_offset()) * scale
    pos_adjusted = dr.fma(pos_f, scale, offset)
    aperture = sampler.next_2d() if sensors[0].needs_aperture_sample() else mi.Vector2f(0.0)
    time = mi.Float(sensors[0].shutter_open())
    if sensors[0].shutter_open_time() > 0:
        time += sampler.next_1d() * sensors[0].shutter_open_time()
    wavelength = sampler.next_1d() if mi.is_spectral else mi.Float(0.0)
    index = {id(s): i for i, s in enumerate(scene.sensors())}
    table = mi.UInt32([index[id(s)] for s in sensors])
    pointers = dr.gather(mi.SensorPtr, scene.sensors_dr(), dr.gather(mi.UInt32, table, view))
    ray, weight = pointers.sample_ray_differential(time, wavelength, pos_adjusted, aperture)
    return ray, weight, pos, pos_f


def _lanes(x, lanes: mi.UInt32):
    """The entries ``lanes`` of every component of ``x`` (a Dr.Jit vector), differentiable."""
    return type(x)(*(dr.gather(type(c), c, lanes) for c in x))


def view_images(integrator, scene: mi.Scene, sensors: list, seed, spp: int, radiance, record: bool) -> list:
    """The images of ``sensors`` (indices or Sensors of ``scene``) through
    ``radiance(ray, sampler, active) -> mi.Color3f`` with ``seed`` and
    ``spp`` (0: each sensor's sampler's) as ``mi.render`` takes them, the
    display traced once a group of views (module docstring). ``record``:
    whether Dr.Jit's AD records the radiance, the splats and the
    developments (the rays never); ``integrator``: the Mitsuba integrator
    whose ``prepare`` and ``sample_rays`` render a view alone."""
    from mitsuba.ad.integrators.common import ADIntegrator

    sensors = [SceneLink.sensor(scene, s) for s in sensors]
    images = [None] * len(sensors)
    for group in view_groups(scene, sensors, spp):
        members = [sensors[k] for k in group]
        with dr.suspend_grad():
            if len(members) == 1:
                sampler, used = ADIntegrator.prepare(integrator, members[0], seed, spp, [])
                ray, weight, pos = ADIntegrator.sample_rays(integrator, scene, members[0], sampler)
                slices, positions = None, [pos]
            else:
                sampler, used, n = _prepare(members, seed, spp)
                ray, weight, pos_i, pos_f = _sample_rays(scene, members, sampler, n)
                slices = [dr.arange(mi.UInt32, n) + k * n for k in range(len(members))]  # each view's lanes
                positions = [
                    _lanes(mi.Vector2f(pos_i) if sensor.film().rfilter().is_box_filter() else pos_f, lanes)
                    for sensor, lanes in zip(members, slices)
                ]
        with dr.resume_grad() if record else dr.suspend_grad():
            L = mi.Color3f(radiance(ray, sampler, mi.Bool(True))) * weight
            for k, (sensor, pos) in enumerate(zip(members, positions)):
                Lk = L if slices is None else _lanes(L, slices[k])
                film = sensor.film()
                if slices is not None:  # (a new storage: an earlier view's image keeps reading its own)
                    film.prepare([])
                block = film.create_block()
                block.set_coalesce(block.coalesce() and used >= 4)
                ADIntegrator._splat_to_block(block, film, pos, Lk, 1.0, mi.Float(1.0), [], ray.wavelengths)
                film.put_block(block)
                images[group[k]] = film.develop()
    return images
