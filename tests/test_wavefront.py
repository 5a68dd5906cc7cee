"""The views of one wavefront (si_mitsuba/transport/display/wavefront.py):
each view's image is its own sensor's, as a render of that view alone
gives it."""

import drjit as dr
import mitsuba as mi
import numpy as np

from si_mitsuba.transport.display.wavefront import view_groups, view_images


def _scene(films=None, samplers=None):
    """Four perspective sensors 0.5 apart along x, looking down -z; ``films``, ``samplers``: each one's."""
    scene = {"type": "scene"}
    for k in range(4):
        film = {"type": "hdrfilm", "width": 8, "height": 6, "rfilter": {"type": "box"}}
        scene[f"view{k}"] = {
            "type": "perspective",
            "fov": 30,
            "near_clip": 1e-4,  # (a ray starts at the near plane: 1e-4 from the origin)
            "to_world": mi.ScalarTransform4f().look_at(
                origin=[0.5 * k, 0.1 * k, 2], target=[0.5 * k, 0.1 * k, 0], up=[0, 1, 0]
            ),
            "film": film if films is None else films[k],
        }
        if samplers is not None:
            scene[f"view{k}"]["sampler"] = samplers[k]
    return mi.load_dict(scene)


def _origin_and_direction(ray, sampler, active):
    # what the ray is, not what it sees: the image's pixels show its origin's x and y and its direction's z
    return mi.Color3f(ray.o.x, ray.o.y, ray.d.z)


def test_each_view_of_one_wavefront_is_its_own_sensors_image():
    # Every view of the wavefront shows its own sensor's rays (a film shared between views, as Mitsuba's
    # XML parser makes of equal films, must not mix them: one film for the four here); the first view's
    # camera samples are those of a render of it alone (the same sampler lanes), the others' differ
    # within a pixel: their directions within a pixel's footprint (30 deg over 8 pixels: 0.07 in z).
    path = mi.load_dict({"type": "path"})
    shared = {"type": "hdrfilm", "width": 8, "height": 6, "rfilter": {"type": "box"}}
    for scene in (_scene(), _scene([mi.load_dict(shared)] * 4)):
        sensors = list(scene.sensors())
        assert view_groups(scene, sensors, 4) == [[0, 1, 2, 3]]
        together = view_images(path, scene, sensors, 7, 4, _origin_and_direction, record=False)
        for k, sensor in enumerate(sensors):
            (alone,) = view_images(path, scene, [sensor], 7, 4, _origin_and_direction, record=False)
            a, b = np.asarray(together[k]), np.asarray(alone)
            assert a.shape == b.shape == (6, 8, 3)
            np.testing.assert_allclose(a[..., :2], b[..., :2], atol=1e-5)  # the sensor's origin
            np.testing.assert_allclose(a[..., :2], np.broadcast_to([0.5 * k, 0.1 * k], a[..., :2].shape), atol=1e-4)
            if k == 0:
                np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
            else:
                assert np.max(np.abs(a[..., 2] - b[..., 2])) < 0.07
                assert np.max(np.abs(a[..., 2] - b[..., 2])) > 1e-4  # independent samples within the pixel


def test_views_of_other_grids_form_groups_of_their_own():
    # A film of another size, another spp or another kind of sampler cannot share the lanes' map or the
    # sampler: its own group, rendered alone.
    films = [{"type": "hdrfilm", "width": 8, "height": 6} for _ in range(4)]
    films[2] = {"type": "hdrfilm", "width": 5, "height": 6}
    scene = _scene(films)
    sensors = list(scene.sensors())
    assert view_groups(scene, sensors, 4) == [[0, 1, 3], [2]]
    assert view_groups(scene, sensors, 0) == [[0, 1, 3], [2]]  # every sampler's 4 spp (its default)
    stratified = {"type": "stratified", "sample_count": 4}
    other = _scene(samplers=[{"type": "independent", "sample_count": 4}] * 3 + [stratified])
    assert view_groups(other, list(other.sensors()), 4) == [[0, 1, 2], [3]]
    # a sensor of another scene (a virtual call reaches only the scene's own): alone, rendered as mi.render does
    outside = _scene().sensors()[1]
    mixed = [sensors[0], outside, sensors[1]]
    assert view_groups(scene, mixed, 4) == [[0, 2], [1]]
    images = view_images(mi.load_dict({"type": "path"}), scene, mixed, 1, 4, _origin_and_direction, record=False)
    for image, x in zip(images, (0.0, 0.5, 0.5)):
        np.testing.assert_allclose(np.asarray(image)[..., 0], x, atol=1e-4)
    images = view_images(mi.load_dict({"type": "path"}), scene, sensors, 1, 4, _origin_and_direction, record=False)
    assert [tuple(i.shape) for i in images] == [(6, 8, 3), (6, 8, 3), (6, 5, 3), (6, 8, 3)]
    for k, image in enumerate(images):
        xy = np.asarray(image)[..., :2]
        np.testing.assert_allclose(xy, np.broadcast_to([0.5 * k, 0.1 * k], xy.shape), atol=1e-4)


def test_the_wavefronts_gradient_reaches_each_views_own_lanes():
    # With AD, each view's image reaches only its own lanes of the radiance: a radiance of one leaf
    # value per lane, each view's loss weighted by its number, gives each lane its view's weight.
    scene = _scene()
    sensors = list(scene.sensors())
    leaf = dr.zeros(mi.Float, 4 * 8 * 6 * 2)
    dr.enable_grad(leaf)

    def per_lane(ray, sampler, active):
        return mi.Color3f(leaf + 1.0)

    images = view_images(mi.load_dict({"type": "path"}), scene, sensors, 0, 2, per_lane, record=True)
    dr.backward(sum((k + 1) * dr.sum(image, axis=None) for k, image in enumerate(images)))
    g = np.asarray(dr.grad(leaf)).reshape(4, -1)
    # a box filter: each lane's sample lands in its pixel whole, weight 1/spp once developed, 3 channels
    np.testing.assert_allclose(g, np.arange(1, 5)[:, None] * 3 / 2 * np.ones((4, 8 * 6 * 2)), rtol=1e-6)
