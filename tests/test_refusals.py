"""No silent wrong results (issue 11): what the package averages instead of
point-sampling, and what it refuses or warns about, naming the culprit.

Exact answers: a texture's patch averages against a dense grid of Mitsuba's
own ray hits and texture lookups; bad texels and voxels placed between the
points the build evaluates; the stiffness warning on the closed furnace
(contraction rho exactly) and its absence on the open Cornell box.
"""

import warnings
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import AtlasError, MediaError, StiffnessWarning, TransportError
from si_mitsuba.transport.atlas.build import build_atlas, patch_samples
from si_mitsuba.transport.media.volume import VolumeElements
from si_mitsuba.transport.textures import data_parameters

SCENES = Path(__file__).resolve().parents[1] / "scenes"
LAMP = {"type": "point", "position": [0.0, 0.0, 2.0]}


# ------------------------------------------------------------ textures: patch averages, bad texels
def _square(bsdf):
    """The square [-1, 1]^2 in z = 0 as a mesh of four triangles around its
    centre (uv = ((x + 1) / 2, (y + 1) / 2)): with a budget of 4, one patch each."""
    mesh = mi.Mesh("square", vertex_count=5, face_count=4, has_vertex_texcoords=True, props=mi.Properties())
    params = mi.traverse(mesh)
    xy = np.array([[0, 0], [-1, -1], [1, -1], [1, 1], [-1, 1]], np.float32)
    params["vertex_positions"] = np.column_stack([xy, np.zeros(5, np.float32)]).ravel()
    params["vertex_texcoords"] = ((xy + 1) / 2).ravel()
    params["faces"] = np.array([0, 1, 2, 0, 2, 3, 0, 3, 4, 0, 4, 1], np.uint32)
    params.update()
    mesh.set_bsdf(mi.load_dict(bsdf))
    return mi.load_dict({"type": "scene", "square": mesh, "lamp": LAMP})


def _texture(path, data):
    mi.Bitmap(np.asarray(data, np.float32)).write(str(path))
    return {"type": "bitmap", "filename": str(path), "filter_type": "nearest", "raw": True}


def _checkerboard():
    """64 x 64 texels: red a texel-sized 0.2 / 0.8 checkerboard, green blocks
    of 16 texels, blue a ramp along the image's columns."""
    i, j = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    tex = np.zeros((64, 64, 3))
    tex[..., 0] = np.where((i + j) % 2 == 0, 0.2, 0.8)
    tex[..., 1] = np.where((i // 16 + j // 16) % 2 == 0, 0.1, 0.9)
    tex[..., 2] = (j + 0.5) / 64
    return tex


def _dense_patch_means(scene, atlas, n=1024):
    """Each patch's mean of the BSDF's diffuse reflectance over an n x n grid
    of ray hits from above (Mitsuba's own intersection and texture lookup)."""
    x = ((np.arange(n) + 0.5) / n * 2 - 1).astype(np.float32)
    X, Y = np.meshgrid(x, x, indexing="ij")
    ray = mi.Ray3f(mi.Point3f(X.ravel(), Y.ravel(), np.ones(n * n, np.float32)), mi.Vector3f(0, 0, -1))
    si = scene.ray_intersect(ray)
    patch, valid = atlas.lookup(scene.ray_intersect_preliminary(ray), ray, True)
    values = np.asarray(scene.shapes()[0].bsdf().eval_diffuse_reflectance(si)).T
    patch, valid = np.asarray(patch), np.asarray(valid)
    assert valid.all()
    return np.stack([values[patch == k].mean(axis=0) for k in range(atlas.count)])


def test_textured_reflectance_is_the_patch_average_of_the_texture(tmp_path):
    scene = _square({"type": "diffuse", "reflectance": _texture(tmp_path / "checker.exr", _checkerboard())})
    atlas = build_atlas(scene, patches=4)
    assert atlas.count == 4
    rho = atlas.to_numpy(atlas.rho)
    # 1024 texels per patch: 64 x 64 jittered samples per patch (the cap).
    assert patch_samples(64 * 64, 4) == 64
    reference = _dense_patch_means(scene, atlas)
    # The centres alone would give the checkerboard's 0.2 or 0.8 in red.
    assert np.abs(reference[:, 0] - 0.5).max() < 0.01
    assert np.abs(rho - reference).max() < 0.01
    # The fixed internal seed: the same atlas every time.
    assert np.array_equal(atlas.to_numpy(build_atlas(scene, patches=4).rho), rho)


def _bitmap(path, values, depth, raw):
    """``values`` (in [0, 1]) written as an 8-bit (sRGB unless ``raw``) or
    16-bit PNG, or a float EXR (``depth`` 8, 16 or 32), as a nearest-texel bitmap texture."""
    if depth == 32:
        return _texture(path.with_suffix(".exr"), values)
    codes = np.round(np.asarray(values) * (2**depth - 1)).astype(np.uint8 if depth == 8 else np.uint16)
    mi.Bitmap(codes).write(str(path.with_suffix(".png")))
    return {"type": "bitmap", "filename": str(path.with_suffix(".png")), "filter_type": "nearest", "raw": raw}


@pytest.mark.parametrize("depth, raw", [(8, False), (8, True), (16, False), (32, True)])
def test_bitmap_texels_are_read_as_mitsuba_evaluates_them(tmp_path, depth, raw):
    # Mitsuba keeps 8-bit bitmaps as codes 0-255 and converts them in eval:
    # the texels checked are the values eval gives at the texel centres.
    texture = _bitmap(tmp_path / "tex", _checkerboard()[:16, :8], depth, raw)
    bsdf = mi.load_dict({"type": "diffuse", "reflectance": texture})
    ((parameter, source, data),) = data_parameters(bsdf)
    assert parameter == "reflectance" and source.startswith("file 'tex.")
    j, i = np.meshgrid((np.arange(8) + 0.5) / 8, (np.arange(16) + 0.5) / 16)
    si = dr.zeros(mi.SurfaceInteraction3f, 16 * 8)
    si.uv = mi.Point2f(j.ravel(), i.ravel())
    evaluated = np.asarray(bsdf.eval_diffuse_reflectance(si)).T.reshape(16, 8, 3)
    assert data.shape == (16, 8, 3) and data.max() <= 1
    assert np.abs(data - evaluated).max() < 1e-6


@pytest.mark.parametrize("raw", [False, True])
def test_8bit_texture_is_the_patch_average_of_what_mitsuba_evaluates(tmp_path, raw):
    # An 8-bit PNG (codes up to 230) was refused as "above 1" (issue 21).
    texture = _bitmap(tmp_path / "checker", _checkerboard(), 8, raw)
    scene = _square({"type": "diffuse", "reflectance": texture})
    atlas = build_atlas(scene, patches=4)
    rho = atlas.to_numpy(atlas.rho)
    reference = _dense_patch_means(scene, atlas)
    # sRGB: red 0.2 / 0.8 decode to 0.033 / 0.604, a mean of 0.318; raw: 0.5.
    assert np.abs(reference[:, 0] - (0.5 if raw else 0.318)).max() < 0.01
    assert np.abs(rho - reference).max() < 0.01


def _glowing_ceiling(path):
    """A grey floor under a square lamp whose radiance is an 8-bit sRGB PNG
    (two colours, a checkerboard of half codes over them), seen from below
    the lamp (the camera sees only the floor)."""
    i, j = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
    codes = np.where((j < 8)[..., None], np.uint8([230, 60, 20]), np.uint8([20, 120, 250]))
    codes[(i // 4 + j // 4) % 2 == 0] //= 2
    mi.Bitmap(codes).write(str(path))
    to_world = mi.ScalarTransform4f()
    return mi.load_dict(
        {
            "type": "scene",
            "floor": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}},
            "lamp": {
                "type": "rectangle",
                "to_world": to_world.translate([0, 0, 0.5]).rotate([1, 0, 0], 180).scale(0.8),
                "emitter": {"type": "area", "radiance": {"type": "bitmap", "filename": str(path)}},
            },
            "camera": {
                "type": "perspective",
                "fov": 90,
                "to_world": to_world.look_at([0, 0, 0.45], [0, 0, 0], [0, 1, 0]),
                "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}},
            },
        }
    )


def test_8bit_textured_emitter_lights_the_floor_as_path_does(tmp_path):
    # The patch display shows the patch solution itself, so the floor's light
    # comes from the lamp's patch averages of the texture. Measured (200
    # steps, render seeds 0-2): channel means within 0.26 % of path (4096
    # spp), 8 x 8 pixel blocks within 1.9 % (the patches' piecewise-constant
    # shading); reading codes / 255 without sRGB would be 30-60 % off.
    scene = _glowing_ceiling(tmp_path / "glow.png")
    integrator = mi.load_dict({"type": "stochastic_iteration", "display": "patch"})
    integrator.step(scene, 200)
    image = np.asarray(mi.render(scene, integrator=integrator, spp=256))
    reference = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": -1}), spp=4096))
    assert image.mean(axis=(0, 1)) == pytest.approx(reference.mean(axis=(0, 1)), rel=0.01)
    blocks = [x.reshape(4, 8, 4, 8, 3).mean(axis=(1, 3)) for x in (image, reference)]
    assert np.abs(blocks[0] / blocks[1] - 1).max() < 0.04


def test_uniform_reflectance_is_read_at_the_centre_only():
    # The same code path as before the averaging: one evaluation per patch.
    assert patch_samples(0, 4) == 2  # a texture gets at least 2 x 2
    scene = _square({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.25, 0.5, 0.75]}})
    atlas = build_atlas(scene, patches=4)
    rho = atlas.to_numpy(atlas.rho)
    assert np.allclose(rho, [0.25, 0.5, 0.75], atol=1e-7)


def test_sample_count_follows_texels_per_patch_with_caps():
    assert patch_samples(256 * 256, 256 * 256) == 2  # a texel per patch: 2 x 2
    assert patch_samples(1024 * 1024, 1024) == 64  # 1024 texels per patch: 64 x 64
    assert patch_samples(4096 * 4096, 1 << 22) == 2  # the per-layer cap of 2^24 samples
    assert patch_samples(4096 * 4096, 1 << 25) == 1  # more patches than that: the centre


@pytest.mark.parametrize("value, rule", [(np.nan, "NaN or infinite"), (-0.25, "negative"), (1.5, "above 1")])
def test_bad_texel_between_patch_centres_is_refused_naming_shape_and_texture(tmp_path, value, rule):
    tex = np.full((64, 64, 3), 0.5)
    tex[1, 1, 1] = value  # near a corner of the square, far from every patch centre
    scene = _square({"type": "diffuse", "id": "paint", "reflectance": _texture(tmp_path / "bad.exr", tex)})
    with pytest.raises(
        AtlasError,
        match=rf"shape 'square': texture 'reflectance' \(file 'bad.exr'\) of BSDF "
        rf"'paint': 1 of its 12288 values are {rule}",
    ):
        build_atlas(scene, patches=4)


def test_bad_emission_texel_is_refused(tmp_path):
    tex = np.ones((8, 8, 3))
    tex[0, 7, 0] = -1.0
    scene = mi.load_dict(
        {
            "type": "scene",
            "lamp": LAMP,
            "glow": {
                "type": "rectangle",
                "emitter": {"type": "area", "radiance": _texture(tmp_path / "glow.exr", tex)},
            },
        }
    )
    with pytest.raises(
        AtlasError,
        match=r"shape 'glow': texture 'radiance' \(file 'glow.exr'\) of emitter .*"
        r"negative \(minimum -1",
    ):
        build_atlas(scene, patches=4)


# ------------------------------------------------------------ names a user can find in the XML
def _triangle_ply(path, z):
    mesh = mi.Mesh("triangle", vertex_count=3, face_count=1, props=mi.Properties())
    params = mi.traverse(mesh)
    params["vertex_positions"] = [0, 0, z, 1, 0, z, 0, 1, z]
    params["faces"] = [0, 1, 2]
    params.update()
    mesh.write_ply(str(path))
    return path.name


_SHAPES = {
    "lone mesh": '<shape type="ply"><string name="filename" value="a.ply"/><ref id="chrome"/></shape>',
    "merged meshes": '<shape type="ply"><string name="filename" value="a.ply"/><ref id="chrome"/></shape>'
    '<shape type="ply" id="kept"><string name="filename" value="b.ply"/><ref id="chrome"/></shape>',
    "curve": '<shape type="linearcurve"><string name="filename" value="curve.txt"/></shape>',
    "instance": '<shape type="shapegroup" id="group"><shape type="ply"><string name="filename" value="a.ply"/>'
    '<ref id="chrome"/></shape></shape><shape type="instance"><ref id="group"/></shape>',
    "curve in a group": '<shape type="shapegroup" id="hairs"><shape type="linearcurve" id="strand">'
    '<string name="filename" value="curve.txt"/></shape></shape><shape type="instance"><ref id="hairs"/></shape>',
}


# A BSDF the atlas refuses (a reflectance above 1), shared by the meshes of the cases.
_CHROME = '<bsdf type="diffuse" id="chrome"><spectrum name="reflectance" value="1.5"/></bsdf>'


@pytest.mark.parametrize(
    "case, message",
    [
        (
            "lone mesh",
            r"ply shape from file 'a.ply' \(no id, BSDF 'chrome', around \(0.5, 0.5, 0\)\): reflectance above 1",
        ),
        (
            # An optimised load merges the meshes that share a BSDF, ids and all.
            "merged meshes",
            r"the mesh Mitsuba merged from 2 meshes that share a BSDF \('[ab].ply', '[ab].ply', BSDF 'chrome', "
            r"around \(0.5, 0.5, 0.5\); the merge drops their ids: mi.load_file\(..., optimize=False\) keeps "
            r"them apart\): reflectance above 1",
        ),
        (
            "curve",
            r"linearcurve shape \(no id, BSDF of type SmoothDiffuse, around \(0.5, 0.5, 0\)\): LinearCurve "
            r"shapes are not supported by the patch atlas .*; replace it by a mesh",
        ),
        (
            # A shape of a group: named with its group and the instance that places it.
            "instance",
            r"ply shape from file 'a.ply' \(no id, BSDF 'chrome', around \(0.5, 0.5, 0\)\) in shape group "
            r"'group', as placed by instance of shape group 'group' \(no id, around \(0.5, 0.5, 0\)\): "
            r"reflectance above 1",
        ),
        (
            "curve in a group",
            r"^shape 'strand' in shape group 'hairs', as placed by instance of shape group 'hairs' \(no id, "
            r"around \(.*\)\): LinearCurve shapes are not supported by the patch atlas .*; replace it by a mesh "
            r"\(a tube around the curve",
        ),
    ],
)
def test_refusals_name_the_shape_as_the_xml_does(tmp_path, case, message):
    # Shapes without an id, as Mitsuba's own scenes have them (issue 21):
    # named by their file, type, BSDF and place, not "unnamed shape".
    _triangle_ply(tmp_path / "a.ply", 0.0)
    _triangle_ply(tmp_path / "b.ply", 1.0)
    (tmp_path / "curve.txt").write_text("0 0 0 0.1\n1 0 0 0.1\n1 1 0 0.1\n")
    xml = tmp_path / "scene.xml"
    xml.write_text(f'<scene version="3.0.0">{_CHROME}{_SHAPES[case]}</scene>')
    with pytest.raises(AtlasError, match=message):
        build_atlas(mi.load_file(str(xml)))


# ------------------------------------------------------------ media: bad voxels between coarse centres
def _grid_scene(sigma_t, albedo):
    def grid(a):
        return {"type": "gridvolume", "grid": mi.VolumeGrid(np.asarray(a, np.float32)), "filter_type": "nearest"}

    medium = {"type": "heterogeneous", "sigma_t": grid(sigma_t), "albedo": grid(albedo)}
    return mi.load_dict(
        {
            "type": "scene",
            "smoke": medium,
            "box": {"type": "cube", "bsdf": {"type": "diffuse"}, "interior": {"type": "ref", "id": "smoke"}},
        }
    )


@pytest.mark.parametrize(
    "parameter, value, rule",
    [
        ("sigma_t", np.nan, "NaN or infinite"),
        ("sigma_t", -1.0, "negative"),
        ("albedo", 1.5, "above 1"),
        ("albedo", -0.5, "negative"),
    ],
)
def test_bad_voxel_between_coarse_centres_is_refused_naming_medium_and_parameter(parameter, value, rule):
    grids = {"sigma_t": np.ones((8, 8, 8, 1)), "albedo": np.full((8, 8, 8, 1), 0.5)}
    grids[parameter][0, 0, 1, 0] = value  # far from the centres of a 2^3 resampling
    scene = _grid_scene(**grids)
    with pytest.raises(
        MediaError,
        match=rf"medium 'smoke': parameter '{parameter}' \(volume .*\): 1 of its 512 "
        rf"values are {rule}",
    ):
        VolumeElements(scene, resolution=2)


# ------------------------------------------------------------ the diffuse approximation is not a reflectance
def test_diffuse_approximation_above_one_names_the_bsdf_and_the_way_out():
    scene = mi.load_dict(
        {
            "type": "scene",
            "lamp": LAMP,
            "mirror": {"type": "rectangle", "bsdf": {"type": "roughconductor", "id": "brushed"}},
        }
    )
    with pytest.warns(UserWarning, match="not diffuse"):
        with pytest.raises(
            AtlasError,
            match=r"shape 'mirror': the diffuse approximation of BSDF 'brushed' of "
            r"type RoughConductor gives .* which is not a reflectance.*use a "
            r"diffuse BSDF, or a BSDF whose diffuse reflectance is at most 1",
        ):
            build_atlas(scene, patches=4, diffuse_approximation=True)


# ------------------------------------------------------------ shooting in a stiff closed scene
def _prepare(scene, **settings):
    integrator = mi.load_dict({"type": "stochastic_iteration", "patches": 96, "lines": 16, **settings})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        integrator.prepare(scene)
    return [w for w in caught if issubclass(w.category, StiffnessWarning)]


@pytest.mark.parametrize("strategy", ["shooting", "combined"])
def test_shooting_in_a_stiff_closed_box_warns_with_the_measured_contraction(strategy):
    # The closed furnace: every cosine ray returns, so the contraction is rho exactly.
    scene = mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.999")
    caught = _prepare(scene, strategy=strategy)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert f"strategy '{strategy}'" in message and "contraction 0.999 > 0.95" in message
    assert "use strategy 'directions'" in message


def test_no_stiffness_warning_on_the_open_cornell_box_or_with_directions():
    assert _prepare(mi.load_file(str(SCENES / "cornell_box.xml")), strategy="shooting") == []
    assert _prepare(mi.load_file(str(SCENES / "furnace_cube.xml"), rho="0.999"), strategy="directions") == []


# ------------------------------------------------------------ a sensor in a medium no shape carries
def _fog_sphere(carried, side="exterior", sensor_in_fog=True):
    return mi.load_dict(_fog_sphere_dict(carried, side, sensor_in_fog))


def _fog_sphere_dict(carried=True, side="exterior", sensor_in_fog=True):
    # A closed black sphere emitting 1 inward (flip_normals), the fog on its ``side``
    # (exterior: the side the normals face, inside); the sensor inside names the fog.
    walls = {
        "type": "sphere",
        "flip_normals": True,
        "bsdf": {"type": "diffuse", "reflectance": 0.0},
        "emitter": {"type": "area", "radiance": 1.0},
    }
    if carried:
        walls[side] = {"type": "ref", "id": "fog"}
    cam = {
        "type": "perspective",
        "to_world": mi.ScalarTransform4f().look_at([0, 0, -0.6], [0, 0, 1], [0, 1, 0]),
        "film": {"type": "hdrfilm", "width": 4, "height": 4},
    }
    if sensor_in_fog:
        cam["medium"] = {"type": "ref", "id": "fog"}
    return {"type": "scene", "fog": {"type": "homogeneous", "sigma_t": 2.0, "albedo": 0.5}, "walls": walls, "cam": cam}


def test_sensor_in_a_medium_no_shape_carries_is_refused_naming_both():
    integrator = mi.load_dict({"type": "stochastic_iteration", "patches": 64})
    with pytest.raises(
        MediaError,
        match=r"sensor 'cam': it sits in medium 'fog', which no shape carries; .*"
        r"not supported yet",
    ):
        integrator.prepare(_fog_sphere(carried=False))
    # Carried by the walls, the view marches from the camera through it (test_media checks it against volpath).
    mi.load_dict({"type": "stochastic_iteration", "patches": 64, "media_directions": 4, "media_resolution": 4}).prepare(
        _fog_sphere(carried=True)
    )


# ------------------------------------------------------------ a sensor's medium the shapes do not put at the camera
def test_sensor_in_the_fog_that_the_shapes_put_outside_is_refused_as_ambiguous():
    # The fog as the walls' interior: behind their flipped normals, outside the sphere. volpath starts the
    # camera rays in the sensor's fog (0.199 at 1024 spp), the view where the shapes put it (vacuum: 1.000).
    integrator = mi.load_dict({"type": "stochastic_iteration", "patches": 64})
    with pytest.raises(
        MediaError,
        match=r"sensor 'cam' sits in medium 'fog' \(its 'medium' parameter\), but the shapes put the camera "
        r"outside it: its rays first meet shape 'walls' on its exterior \(the side its normals face\), which "
        r"carries no medium \('fog' is its interior\)\. .*ambiguous: if the camera sits in 'fog', make 'fog' "
        r"the exterior of shape 'walls'; if not, drop the sensor's medium",
    ):
        integrator.prepare(_fog_sphere(carried=True, side="interior"))


def test_sensor_without_the_fog_the_shapes_put_around_it_is_refused_as_ambiguous():
    # volpath: the first segment in vacuum (1.000); the view marches through the fog (0.2).
    integrator = mi.load_dict({"type": "stochastic_iteration", "patches": 64})
    with pytest.raises(
        MediaError,
        match=r"sensor 'cam' names no medium, but the shapes put the camera in 'fog': its rays first meet shape "
        r"'walls' on its exterior \(the side its normals face\), which carries 'fog'\. .*ambiguous: give the "
        r"sensor the medium 'fog' \(<ref name=\"medium\" id=\"fog\"/>\), or take 'fog' off the exterior of "
        r"shape 'walls'",
    ):
        integrator.prepare(_fog_sphere(carried=True, sensor_in_fog=False))


# ------------------------------------------------------------ glass in a medium
def _glass_in_fog(z):
    # Two unnamed shapes sharing the glass BSDF, at depth z in the fog sphere: Mitsuba merges them
    # into one mesh without an id (as in the collection's participating_media scenes).
    T = mi.ScalarTransform4f
    glass = {"type": "ref", "id": "glass"}
    scene = mi.load_dict(
        {
            **_fog_sphere_dict(),
            "glass": {"type": "dielectric", "id": "glass"},
            "a": {"type": "rectangle", "id": "", "to_world": T().translate([0, 0, z]).scale(0.1), "bsdf": glass},
            "b": {"type": "cube", "id": "", "to_world": T().translate([0, 0.3, z]).scale(0.1), "bsdf": glass},
        }
    )
    assert sum(not s.id() for s in scene.shapes()) == 1
    return scene


MERGED = r"the mesh Mitsuba merged from 2 meshes that share a BSDF \(.*BSDF 'glass', .*optimize=False"


def test_unnamed_glass_in_a_medium_is_refused_naming_the_merged_meshes_and_what_to_do():
    # Behind the camera (which looks along +z from z = -0.6): the media operator refuses the glass,
    # naming the merge (not "merged mesh") and saying what to do.
    integrator = mi.load_dict({"type": "stochastic_iteration", "patches": 64})
    with pytest.raises(
        TransportError,
        match=rf"delta surfaces {MERGED}.* in a scene with a medium are not supported .*; give them a diffuse "
        r"BSDF, or a null BSDF where one bounds the medium .*or render the scene with volpath",
    ):
        integrator.prepare(_glass_in_fog(-0.8))
    # In view and naming no medium, the glass is no medium transition: the camera's rays pass it and
    # meet the walls, which put the camera in the fog, as the sensor says (the glass is refused).
    with pytest.raises(TransportError, match=rf"delta surfaces {MERGED}"):
        integrator.prepare(_glass_in_fog(0.5))


def test_the_sensor_check_names_an_unnamed_shape_by_its_label():
    # An unnamed cube in view with the fog inside it: the camera in the fog (its 'medium') meets its
    # exterior, which carries none. The message named it '' before.
    scene = mi.load_dict(
        {
            **_fog_sphere_dict(),
            "c": {
                "type": "cube",
                "id": "",
                "to_world": mi.ScalarTransform4f().translate([0, 0, 0.5]).scale(0.2),
                "bsdf": {"type": "diffuse"},
                "interior": {"type": "ref", "id": "fog"},
            },
        }
    )
    integrator = mi.load_dict({"type": "stochastic_iteration", "patches": 64})
    with pytest.raises(
        MediaError,
        match=r"its rays first meet cube shape \(no id, BSDF 'bsdf', around \(0, 0, 0.5\)\) on its "
        r"exterior .*make 'fog' the exterior of cube shape \(no id",
    ):
        integrator.prepare(scene)
