"""Instances of shape groups (issue 21, item 3): each instance gets patches
of its own, with exact areas under its ``to_world``; a hit on an instance
finds its patch.

Exact answers: the areas of a scaled cube and sphere; in a closed enclosure
of uniform reflectance rho the area-weighted mean radiance is
``sum(A Le) / (A (1 - rho))`` whatever the geometry (every watt leaving a
surface lands on one: ``Phi = Phi_e + rho Phi``), here for two instances of
one room with lamps of different power, so that patches shared between the
instances would mix their answers; the two-plate form factor (Howell's
catalogue C-11) with the receiver an instance that rotates and scales its
group's plate; Mitsuba's ``path`` (``max_depth`` -1) on an instanced scene;
the refusal of a shape the atlas cannot cut inside a group (in
tests/test_refusals.py too)."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import AtlasError, MediaError
from si_mitsuba.transport.atlas.build import build_atlas

T = mi.ScalarTransform4f

# Howell's catalogue C-11: two parallel, directly opposed unit squares at unit distance.
FORM_FACTOR_PLATES = 0.199825


def _diffuse(rho):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}}


def _lamp(at, radiance, rho):
    return {
        "type": "sphere",
        "center": at,
        "radius": 0.25,
        "bsdf": _diffuse(rho),
        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": radiance}},
    }


def _rooms(rho=0.5):
    """One shape group (a cube seen from inside) instanced twice, the second
    rotated and scaled by (1.5, 1, 2); a plain emitting sphere inside each."""
    return {
        "type": "scene",
        "room": {"type": "shapegroup", "walls": {"type": "cube", "flip_normals": True, "bsdf": _diffuse(rho)}},
        "near": {"type": "instance", "shapegroup": {"type": "ref", "id": "room"}},
        "far": {
            "type": "instance",
            "shapegroup": {"type": "ref", "id": "room"},
            "to_world": T().translate([5, 0, 0]).rotate([0, 0, 1], 30).scale([1.5, 1.0, 2.0]),
        },
        "lamp_near": _lamp([0, 0, 0], 1.0, rho),
        "lamp_far": _lamp([5, 0, 0], 3.0, rho),
    }


def _shared_wall(rooms, rho):
    """``rooms`` with one BSDF ``wall`` of reflectance ``rho`` on the group's
    walls and on both lamps (a closed room of one reflectance)."""
    rooms["wall"] = _diffuse(rho)
    for holder in (rooms["room"]["walls"], rooms["lamp_near"], rooms["lamp_far"]):
        holder["bsdf"] = {"type": "ref", "id": "wall"}
    return rooms


def _room_means(integ, rho):
    """Per room, the area mean of the patch radiance over the exact answer
    ``sum(A Le) / (A (1 - rho))``."""
    L, A = integ.patch_radiance(), integ.patch_areas()
    out = []
    for room, lamp, le in (("near /", "lamp_near", 1.0), ("far /", "lamp_far", 3.0)):
        records = _records(integ.atlas, room) + _records(integ.atlas, lamp)
        index = np.concatenate([np.arange(r.first, r.first + r.total) for r in records])
        lamp_area = sum(r.area for r in records if r.name == lamp)
        total_area = sum(r.area * len(r.layers) for r in records)
        exact = le * lamp_area / (total_area * (1 - rho))
        out.append(np.sum(L[index] * A[index, None], axis=0) / np.sum(A[index]) / exact)
    return out


def _records(atlas, prefix):
    return [r for r in atlas.shapes if r.name.startswith(prefix)]


def test_instances_get_patches_of_their_own_with_exact_areas():
    scene = mi.load_dict(_rooms())
    atlas = build_atlas(scene, patches=4096)
    (near,), (far,) = _records(atlas, "near /"), _records(atlas, "far /")
    # The cube [-1, 1]^3: 24; scaled to 3 x 2 x 4: 2 (6 + 12 + 8) = 52 (to
    # the float32 rounding of the rotated to_world Mitsuba holds).
    assert near.area == pytest.approx(24.0, rel=1e-12)
    assert far.area == pytest.approx(52.0, rel=1e-6)
    assert np.sum(atlas.area64[far.first : far.first + far.total]) == pytest.approx(far.area, rel=1e-12)
    assert near.first != far.first and near.count > 0 and far.count > 0
    # A ray from beside each lamp hits the inside of its own room's walls.
    ray = mi.Ray3f(mi.Point3f([0.5, 5.5], [0, 0], [0, 0]), mi.Vector3f([0.3, 0.3], [0.2, 0.2], [1, 1]))
    pi = scene.ray_intersect_preliminary(ray)
    patch, valid = atlas.lookup(pi, ray, pi.is_valid())
    patch = np.asarray(patch)
    assert np.asarray(valid).all()
    assert near.first <= patch[0] < near.first + near.total
    assert far.first <= patch[1] < far.first + far.total
    # The patch found holds the hit point.
    p = np.asarray(ray.o + ray.d * pi.t).T
    corner = np.asarray(atlas.locate(mi.UInt32(patch), mi.Float(1 / 3), mi.Float(1 / 3)).p).T
    size = np.sqrt(atlas.area64[patch])
    assert np.all(np.linalg.norm(p - corner, axis=1) < 2 * size)


def test_slots_read_no_shape_index_as_optix_reports_none():
    """OptiX (``cuda_*``) reports ``pi.shape_index`` = 0 and ``pi.shape`` =
    the hit shape (a group's member on an instance): the slots of such hits,
    emulated on Embree's, equal Embree's own."""
    from si_mitsuba.transport.lines import ShapeSlots

    scene = mi.load_dict(_rooms())
    slots = ShapeSlots(scene)
    n = 64
    a = 2 * np.pi * (np.arange(n) + 0.5) / n
    o = np.where(np.arange(n) % 2 == 0, 0.0, 5.0).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(o + 0.5, 0.05, 0.0), dr.normalize(mi.Vector3f(np.cos(a), np.sin(a), 0.3 * np.cos(3 * a))))
    pi = scene.ray_intersect_preliminary(ray)
    hit = pi.is_valid()
    embree = np.asarray(slots.of(pi, hit))
    on_instance = np.asarray(dr.reinterpret_array(mi.UInt32, pi.instance)) != 0
    assert np.asarray(hit).all() and on_instance.any() and (~on_instance).any()
    # The lamps are the scene's shapes; an instance's hit is on the group's cube.
    cube = slots.instances[0].member
    optix = mi.PreliminaryIntersection3f(pi)
    optix.shape = dr.select(mi.Bool(on_instance), mi.ShapePtr(cube), pi.shape)
    optix.shape_index = mi.UInt32(0)
    assert np.array_equal(np.asarray(slots.of(optix, hit)), embree)
    assert len(set(embree[on_instance].tolist())) == 2  # the two instances' own slots
    assert len(set(embree[~on_instance].tolist())) == 2  # the two lamps


@pytest.mark.parametrize("kind", ["rectangle", "disk"])
def test_a_mirroring_instance_keeps_mitsubas_front_side(kind):
    # Mitsuba maps a group shape's normal by the inverse transpose, which a
    # mirror does not flip; the mirrored triangles' winding does flip.
    scene = mi.load_dict(
        {
            "type": "scene",
            "tile": {"type": "shapegroup", "face": {"type": kind, "bsdf": _diffuse(0.5)}},
            "mirrored": {
                "type": "instance",
                "shapegroup": {"type": "ref", "id": "tile"},
                "to_world": T().scale([-2.0, 1.0, 1.0]),
            },
        }
    )
    atlas = build_atlas(scene, patches=64)
    (rec,) = atlas.shapes
    assert rec.layers == ("front",)
    assert rec.area == pytest.approx(8.0 if kind == "rectangle" else 2 * np.pi, rel=1e-12)
    ray = mi.Ray3f(mi.Point3f([0.1, 0.1], [0.2, 0.2], [1, -1]), mi.Vector3f([0, 0], [0, 0], [-1, 1]))
    pi = scene.ray_intersect_preliminary(ray)
    si = pi.compute_surface_interaction(ray)
    front = np.asarray(dr.dot(si.n, ray.d)) < 0  # Mitsuba's side: the ray from above arrives on the front
    assert front.tolist() == [True, False]
    _, valid = atlas.lookup(pi, ray, pi.is_valid())
    assert np.asarray(valid).tolist() == [True, False]


# Two rooms, 80 steps of the defaults: measured over 3 seeds the area mean
# is 0.0-0.3 % off (start-up bias and noise, spread 0.05 %); rooms sharing
# patches would be off by tens of percent.
def test_closed_rooms_built_from_one_instanced_group_keep_their_own_energy_balance():
    scene = mi.load_dict(_rooms(rho=0.5))
    integ = mi.load_dict({"type": "stochastic_iteration", "sampler": {"type": "independent", "seed": 3}})
    integ.step(scene, 80)
    for room, ratio in zip(("near", "far"), _room_means(integ, 0.5)):
        assert ratio == pytest.approx(np.ones(3), rel=0.01), room


# 30 steps at rho = 0.5, the group's BSDF set to 0.8, 150 more: measured
# 0.2-0.3 % low (start-up bias of the restarted mean); a stale reflectance
# would leave the rooms at 0.5 / 0.8 ... a factor 2.5 low.
def test_the_reflectance_of_a_shape_in_a_group_follows_params_update():
    scene = mi.load_dict(_shared_wall(_rooms(), 0.5))
    integ = mi.load_dict({"type": "stochastic_iteration", "sampler": {"type": "independent", "seed": 3}})
    integ.step(scene, 30)
    params = mi.traverse(scene)
    params["room.walls.bsdf.reflectance.value"] = mi.Color3f(0.8, 0.8, 0.8)
    params.update()
    integ.step(scene, 150)
    for room, ratio in zip(("near", "far"), _room_means(integ, 0.8)):
        assert ratio == pytest.approx(np.ones(3), rel=0.01), room


# A moved instance is new geometry: the atlas is built again with the new
# areas (the far room 4 x 2 x 2: 40) and each room keeps its balance
# (measured 0.1-0.2 % off after 100 steps).
def test_a_moved_instance_rebuilds_with_its_new_areas():
    scene = mi.load_dict(_shared_wall(_rooms(), 0.5))
    integ = mi.load_dict({"type": "stochastic_iteration", "sampler": {"type": "independent", "seed": 3}})
    integ.step(scene, 20)
    params = mi.traverse(scene)
    params["far.to_world"] = T().translate([5, 0, 0]).scale([2.0, 1.0, 1.0])
    params.update()
    integ.step(scene, 100)
    (far,) = _records(integ.atlas, "far /")
    assert far.area == pytest.approx(40.0, rel=1e-12)
    for room, ratio in zip(("near", "far"), _room_means(integ, 0.5)):
        assert ratio == pytest.approx(np.ones(3), rel=0.01), room


def _room_with_camera(rho):
    scene = _shared_wall(_rooms(), rho)
    scene["camera"] = {
        "type": "perspective",
        "fov": 90,
        "to_world": T().look_at(origin=[0.5, 0.5, 0.5], target=[-1, -0.3, -0.6], up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
    }
    return mi.load_dict(scene)


# d(image mean)/d(rho) of the group's BSDF (on every wall and lamp) against
# path's central difference (rho +- 0.02, 1024 spp, one seed for both; its
# own difference between two seeds 0.1 %): measured at these settings over
# seeds 0 to 4 +0.6 % on average, spread 1.3 % (the tolerance is 4.9 sigma);
# with 1024 patches and the default lines +0.6 %, and the same to the last
# digit as the scene written without instances. Without the walls' share the
# gradient would be a fraction of it.
def test_gradient_of_a_shape_in_a_group_matches_central_differences_of_path():
    scene = _room_with_camera(0.5)
    params = mi.traverse(scene)
    key = "room.walls.bsdf.reflectance.value"
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 256,
            "lines": 32,
            "directions": 6,
            "adjoint_steps": 100,
            # The lines alone (the measurements above): with the first shot of area lights (auto: on here)
            # the gradient's spread a seed is 2.6 % here (one ray a patch on a sphere lamp of three patches;
            # mean -1.0 % +- 0.8 % over 12 seeds: design 5.4.2), too wide for this tolerance.
            "emitter_shot": False,
            "sampler": {"type": "independent", "seed": 0},
        }
    )
    dr.enable_grad(params[key])
    params.update()
    integ.step(scene, 59)
    image = mi.render(scene, params, integrator=integ, spp=4)
    dr.backward(dr.mean(image, axis=None))
    gradient = float(np.sum(dr.grad(params[key])))
    path = mi.load_dict({"type": "path", "max_depth": -1})
    low, high = (
        float(np.mean(mi.render(_room_with_camera(rho), integrator=path, spp=1024, seed=5))) for rho in (0.48, 0.52)
    )
    assert gradient == pytest.approx((high - low) / 0.04, rel=0.07)


def _plates(instanced):
    source = {
        "type": "rectangle",
        "to_world": T().translate([0, 0, 1]).rotate([1, 0, 0], 180).scale(0.5),
        "bsdf": _diffuse(0.0),
        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
    }
    scene = {"type": "scene", "source": source}
    if instanced:
        # A 4 x 4 plate in its group, placed on the unit square at z = 0 by a rotation and a scaling.
        scene["plate"] = {
            "type": "shapegroup",
            "board": {"type": "rectangle", "to_world": T().scale(2.0), "bsdf": _diffuse(0.5)},
        }
        scene["receiver"] = {
            "type": "instance",
            "shapegroup": {"type": "ref", "id": "plate"},
            "to_world": T().rotate([0, 0, 1], 90).scale(0.25),
        }
    else:
        scene["receiver"] = {"type": "rectangle", "to_world": T().scale(0.5), "bsdf": _diffuse(0.5)}
    return mi.load_dict(scene)


def _receiver_mean(instanced):
    scene = _plates(instanced)
    integ = mi.load_dict(
        {"type": "stochastic_iteration", "directions": 16, "lines": 64, "sampler": {"type": "independent", "seed": 0}}
    )
    integ.step(scene, 400)
    L, A = integ.patch_radiance(), integ.patch_areas()
    (rec,) = _records(integ.atlas, "receiver")
    sl = slice(rec.first, rec.first + rec.total)
    return float(np.sum(L[sl, 0] * A[sl]) / np.sum(A[sl])), rec.area


# The receiver (rho = 0.5) sees the unit-radiance source only: L = rho F in
# the mean. Measured over 4 seeds (400 steps): +0.46 % on average, spread
# 0.31 %, the same with and without the instance to 1e-5 seed by seed (the
# same lines meet the same plate).
def test_instanced_receiver_of_two_plates_gets_the_form_factor():
    mean, area = _receiver_mean(instanced=True)
    assert area == pytest.approx(1.0, rel=1e-12)
    assert mean / 0.5 == pytest.approx(FORM_FACTOR_PLATES, rel=0.02)
    plain, _ = _receiver_mean(instanced=False)
    assert mean == pytest.approx(plain, rel=2e-3)


def _shelf():
    """A shape group (a floor tile and a ball on it) instanced twice, one
    rotated and scaled, under a plain area light, seen by a camera."""
    return mi.load_dict(
        {
            "type": "scene",
            "thing": {
                "type": "shapegroup",
                "tile": {"type": "rectangle", "bsdf": _diffuse(0.6)},
                "ball": {"type": "sphere", "center": [0, 0, 0.5], "radius": 0.5, "bsdf": _diffuse(0.8)},
            },
            "left": {
                "type": "instance",
                "shapegroup": {"type": "ref", "id": "thing"},
                "to_world": T().translate([-1.1, 0, 0]),
            },
            "right": {
                "type": "instance",
                "shapegroup": {"type": "ref", "id": "thing"},
                "to_world": T().translate([1.2, 0.2, 0]).rotate([0, 0, 1], 40).scale(0.8),
            },
            "light": {
                "type": "rectangle",
                "to_world": T().translate([0, 0, 3]).rotate([1, 0, 0], 180).scale(1.5),
                "bsdf": _diffuse(0.0),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 4.0}},
            },
            "camera": {
                "type": "perspective",
                "fov": 60,
                "to_world": T().look_at(origin=[0, -3.2, 2.2], target=[0, 0, 0.2], up=[0, 0, 1]),
                "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": 16},
            },
        }
    )


def _blocks(image, k=8):
    h, w, c = image.shape
    return image.reshape(h // k, k, w // k, k, c).mean(axis=(1, 3))


# Measured (2048 patches, 60 steps, 3 seeds): the image mean 0.5 % below
# path's, the worst 8 x 8 block 6.6 % of the image mean off (the same for
# every seed: the piecewise-constant patches, not noise); two 4096-spp path
# images differ by 1.6 % at most. Patches shared by the instances, or hits
# on the wrong instance, put the right-hand ball in the left one's light.
def test_image_of_an_instanced_scene_matches_path():
    scene = _shelf()
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=4096))
    integ = mi.load_dict(
        {"type": "stochastic_iteration", "patches": 2048, "sampler": {"type": "independent", "seed": 0}}
    )
    integ.step(scene, 59)
    image = np.asarray(mi.render(scene, integrator=integ, spp=64))
    assert np.all(np.isfinite(image))
    assert image.mean(axis=(0, 1)) == pytest.approx(ref.mean(axis=(0, 1)), rel=0.02)
    assert np.abs(_blocks(image) - _blocks(ref)).max() < 0.12 * ref.mean()


def test_a_curve_in_a_group_is_refused_by_name(tmp_path):
    (tmp_path / "curve.txt").write_text("0 0 0 0.1\n1 0 0 0.1\n1 1 0 0.1\n")
    xml = tmp_path / "scene.xml"
    xml.write_text(
        '<scene version="3.0.0"><shape type="shapegroup" id="hairs"><shape type="linearcurve" id="strand">'
        '<string name="filename" value="curve.txt"/></shape><shape type="sphere" id="ball"/></shape>'
        '<shape type="instance" id="wig"><ref id="hairs"/></shape></scene>'
    )
    with pytest.raises(
        AtlasError,
        match=r"^shape 'strand' in shape group 'hairs', as placed by instance 'wig': LinearCurve shapes are not "
        r"supported by the patch atlas .*; replace it by a mesh \(a tube around the curve",
    ):
        build_atlas(mi.load_file(str(xml)))


def test_a_medium_scene_with_an_instance_is_refused_by_name():
    scene = _rooms()
    scene["smoke"] = {"type": "homogeneous", "sigma_t": 1.0, "albedo": 0.5}
    scene["lamp_near"]["interior"] = {"type": "ref", "id": "smoke"}
    integ = mi.load_dict({"type": "stochastic_iteration"})
    with pytest.raises(MediaError, match=r"shape 'near': instances of shape groups are not supported in a scene with"):
        integ.step(mi.load_dict(scene), 1)
