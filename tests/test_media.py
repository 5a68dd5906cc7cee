"""Participating media: the volume elements' validation, the exact checks of
the coupled patch/voxel operator (a non-absorbing medium in a black-walled
emitting sphere keeps the radiance Le everywhere; the furnace Le / (1 - rho)
with reflecting walls), the comparison with Mitsuba's volpath, and the
.vol writer read back by Mitsuba."""

import sys
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.display.displays import camera_rays
from si_mitsuba.transport.iteration.stochastic import StochasticIteration
from si_mitsuba.transport.media.volume import VolumeElements
from si_mitsuba.transport.operators.media import MediaError, MediaTransport, view_radiance

SCENES = Path(__file__).resolve().parents[1] / "scenes"
sys.path.insert(0, str(SCENES))
from cloud import cloud_density, write_vol  # noqa: E402


def _sphere(**params):
    return mi.load_file(str(SCENES / "media_sphere.xml"), **{k: float(v) for k, v in params.items()})


def _solve(scene, resolution, directions, steps, burn_in, seed=1, patches=512, bins=4):
    # The medium's operator takes the delta emitters' first shot itself.
    atlas = build_atlas(scene, patches=patches, first_shot=False)
    vol = VolumeElements(scene, resolution=resolution, phase_bins=bins)
    op = MediaTransport(scene, atlas, vol, directions=directions)
    it = StochasticIteration(op.emission(), burn_in=burn_in)
    sampler = mi.load_dict({"type": "independent", "seed": seed})
    sampler.seed(0, 1)
    it.step(op, sampler, steps)
    return op, it


def _voxel_centres(vol):
    ix, iy, iz = np.meshgrid(*[np.arange(n) for n in vol.resolution], indexing="ij")
    c = np.stack([a.ravel(order="F") for a in (ix, iy, iz)], axis=1)
    return vol.lo + (c + 0.5) * vol.cell


def _camera_image(scene, op, L, per_pixel=32, seed=0):
    """The view of the solution through the scene's sensor, box-filtered
    like the film (``per_pixel`` uniform positions per pixel)."""
    rays, (H, W) = camera_rays(scene, per_pixel, seed)
    img = np.asarray(view_radiance(op, L, rays)).T
    return img.reshape(H * W, per_pixel, 3).mean(axis=1).reshape(H, W, 3)


# ------------------------------------------------------------ exact checks
@pytest.mark.parametrize("optical_radius", [0.5, 1.0, 2.0, 4.0])
def test_non_absorbing_medium_in_black_emitting_sphere_keeps_le(optical_radius):
    # Sphere of radius 1: sigma_t equals the optical radius.
    Le = 1.5
    scene = _sphere(sigma_t=optical_radius, albedo=1.0, rho=0.0, Le=Le)
    op, it = _solve(scene, resolution=8, directions=16, steps=120, burn_in=30)
    m = it.mean_numpy()
    P = op.patches
    inside = np.linalg.norm(_voxel_centres(op.volume), axis=1) < 0.9
    voxels = m[P:][inside]
    assert np.abs(voxels / Le - 1).max() < 0.02
    # What the camera sees: medium and walls together.
    img = _camera_image(scene, op, it.mean32(), per_pixel=4)
    assert np.abs(img / Le - 1).max() < 0.02
    # The ratio estimator is exact for a uniform field: one step from the
    # converged state keeps Le up to float32 rounding.
    state = mi.Color3f(np.full((3, P + op.volume.count), Le, dtype=np.float32))
    sampler = mi.load_dict({"type": "independent", "seed": 3})
    sampler.seed(0, 1)
    out = np.asarray(op.apply(state, sampler)).T[P:][inside]
    assert np.allclose(out, Le, rtol=1e-4)


def test_furnace_with_reflecting_walls_and_non_absorbing_medium():
    rho, Le = 0.5, 1.0
    scene = _sphere(sigma_t=1.0, albedo=1.0, rho=rho, Le=Le)
    op, it = _solve(scene, resolution=8, directions=16, steps=240, burn_in=40)
    m = it.mean_numpy()
    P = op.patches
    exact = Le / (1 - rho)
    areas = np.asarray(op.atlas.area64)
    wall = (m[:P, 0] * areas).sum() / areas.sum()
    assert abs(wall / exact - 1) < 0.02
    inside = np.linalg.norm(_voxel_centres(op.volume), axis=1) < 0.9
    assert np.abs(m[P:][inside] / exact - 1).max() < 0.03
    assert abs(m[P:][inside].mean() / exact - 1) < 0.02


def test_absorbing_medium_matches_volpath_and_the_error_shrinks_with_the_voxels():
    # Albedo 0.5, optical radius 2, camera off centre: the image through the
    # volume elements against Mitsuba's volpath (8192 spp, box filter).
    scene = _sphere(sigma_t=2.0, albedo=0.5, rho=0.0, Le=1.0)
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "volpath", "max_depth": -1}), spp=8192, seed=11))
    errors = {}
    for res in (8, 16):
        op, it = _solve(scene, resolution=res, directions=32, steps=150, burn_in=30)
        img = _camera_image(scene, op, it.mean32())
        errors[res] = np.abs(img - ref).sum() / np.abs(ref).sum()
    # Measured: 3.9 % at 8^3 voxels, 1.3 % at 16^3 (about h^1.6).
    assert errors[16] < 0.03
    assert errors[8] > errors[16]


def test_homogeneous_grid_holds_sigma_t_and_albedo():
    scene = _sphere(sigma_t=3.0, albedo=0.25, rho=0.0)
    vol = VolumeElements(scene, resolution=4)
    assert tuple(vol.resolution) == (4, 4, 4) and vol.count == 64
    assert np.allclose(vol.sigma_t_numpy, 3.0)
    assert np.allclose(vol.albedo_numpy, 0.25)
    assert np.allclose(vol.lo, -1, atol=1e-5) and np.allclose(vol.cell, 0.5, atol=1e-6)


# ------------------------------------------------------------ the .vol file
def test_vol_writer_is_read_back_by_mitsuba(tmp_path):
    data = np.arange(24, dtype=np.float64).reshape(2, 3, 4) / 24  # [z, y, x]
    path = write_vol(tmp_path / "a.vol", data, ((0, 0, 0), (4, 3, 2)))
    grid = mi.VolumeGrid(str(path))
    assert list(grid.size()) == [4, 3, 2]
    assert np.array_equal(np.asarray(grid, dtype=np.float64).reshape(2, 3, 4), data.astype(np.float32))
    # Its box: a nearest-filtered gridvolume at voxel (x=3, y=1, z=0).
    medium = _grid_medium(path)
    mei = dr.zeros(mi.MediumInteraction3f, 1)
    mei.p = mi.Point3f(3.5, 1.5, 0.5)
    _, _, sigma_t = medium.get_scattering_coefficients(mei, True)
    assert np.isclose(float(sigma_t[0][0]), data[0, 1, 3], rtol=1e-6)


def test_cloud_density_is_reproducible_and_in_unit_range():
    a, b = cloud_density(16, seed=3), cloud_density(16, seed=3)
    assert a.shape == (16, 16, 16) and np.array_equal(a, b)
    assert a.min() >= 0 and a.max() <= 1 and a.max() > 0.5
    with pytest.raises(ValueError, match="resolution"):
        cloud_density(1)
    with pytest.raises(ValueError, match="NaN"):
        write_vol("/nonexistent/x.vol", np.full((2, 2, 2), np.nan))


def _grid_medium(path_or_grid, albedo=0.8, phase=None):
    sigma = (
        {"type": "gridvolume", "filename": str(path_or_grid), "filter_type": "nearest", "use_grid_bbox": True}
        if not isinstance(path_or_grid, mi.VolumeGrid)
        else {"type": "gridvolume", "grid": path_or_grid, "filter_type": "nearest"}
    )
    d = {"type": "heterogeneous", "sigma_t": sigma, "albedo": {"type": "rgb", "value": albedo}}
    if phase:
        d["phase"] = phase
    return mi.load_dict(d)


def _medium_scene(medium):
    return mi.load_dict({"type": "scene", "box": {"type": "cube", "bsdf": {"type": "diffuse"}, "interior": medium}})


def test_heterogeneous_grid_is_resampled_at_voxel_centres(tmp_path):
    # A 2^3 density over the cube [-1, 1]^3 resampled on 4^3 voxels.
    data = np.arange(8, dtype=np.float64).reshape(2, 2, 2) + 1
    path = write_vol(tmp_path / "d.vol", data, ((-1, -1, -1), (1, 1, 1)))
    medium = _grid_medium(path)
    vol = VolumeElements(_medium_scene(medium), resolution=4)
    c = _voxel_centres(vol)
    idx = np.floor((c + 1) / 1.0).astype(int)
    expected = data[idx[:, 2], idx[:, 1], idx[:, 0]]
    assert np.allclose(vol.sigma_t_numpy, expected, rtol=1e-5)
    assert np.allclose(vol.albedo_numpy, 0.8, atol=1e-6)


def test_default_voxels_are_the_grids_own_cells_where_its_box_is_offset(tmp_path):
    # A 12^3 grid (cells of 0.2) over [-0.8, 1.6]^3, the carrier the cube [-1, 1]^3: by default the
    # voxels are the grid's cells over the cube's box cut to the grid's box ([-0.8, 1.0]: 9 cells a
    # side) and hold the grid's values exactly. (They were 12 voxels of 1/6 over the cube's box,
    # resampling the grid between its points: Mitsuba's participating_media scenes, whose grid is
    # offset from the cube by 2/3 of a cell, came out up to 13 % bright in red.)
    rng = np.random.default_rng(3)
    data = rng.uniform(0.0, 4.0, (12, 12, 12))
    path = write_vol(tmp_path / "d.vol", data, ((-0.8, -0.8, -0.8), (1.6, 1.6, 1.6)))
    vol = VolumeElements(_medium_scene(_grid_medium(path)))
    assert tuple(vol.resolution) == (9, 9, 9)
    assert np.allclose(vol.lo, -0.8) and np.allclose(vol.cell, 0.2)
    assert np.allclose(vol.sigma_t_numpy, data[:9, :9, :9].ravel(), rtol=1e-5)  # x fastest: [z, y, x]
    # Twice the grid's resolution cuts each cell into 8; another resolution keeps the carriers' box.
    fine = VolumeElements(_medium_scene(_grid_medium(path)), resolution=24)
    assert tuple(fine.resolution) == (18, 18, 18) and np.allclose(fine.lo, -0.8) and np.allclose(fine.cell, 0.1)
    c = np.floor((_voxel_centres(fine) + 0.8) / 0.2).astype(int)
    assert np.allclose(fine.sigma_t_numpy, data[c[:, 2], c[:, 1], c[:, 0]], rtol=1e-5)
    assert tuple(VolumeElements(_medium_scene(_grid_medium(path)), resolution=8).resolution) == (8, 8, 8)


# ------------------------------------------------------------ bad input
def test_bad_density_is_refused_naming_it():
    nan = np.ones((2, 2, 2, 1), dtype=np.float32)
    nan[0, 1, 0, 0] = np.nan
    with pytest.raises(MediaError, match="sigma_t.*NaN"):
        VolumeElements(_medium_scene(_grid_medium(mi.VolumeGrid(nan))), resolution=4)
    neg = np.ones((2, 2, 2, 1), dtype=np.float32)
    neg[1, 1, 1, 0] = -0.5
    with pytest.raises(MediaError, match="sigma_t.*negative"):
        VolumeElements(_medium_scene(_grid_medium(mi.VolumeGrid(neg))), resolution=4)


def test_albedo_above_one_is_refused():
    # Mitsuba refuses a constant RGB albedo above 1 itself; a grid it takes.
    alb = np.full((2, 2, 2, 1), 0.5, dtype=np.float32)
    alb[1, 0, 1, 0] = 1.5
    medium = mi.load_dict(
        {
            "type": "heterogeneous",
            "sigma_t": 1.0,
            "albedo": {"type": "gridvolume", "grid": mi.VolumeGrid(alb), "filter_type": "nearest"},
        }
    )
    with pytest.raises(MediaError, match="albedo.*above 1 \\(maximum 1.5"):
        VolumeElements(_medium_scene(medium), resolution=4)


def test_other_phase_functions_are_refused_naming_them():
    medium = mi.load_dict({"type": "homogeneous", "sigma_t": 1.0, "albedo": 0.5, "phase": {"type": "rayleigh"}})
    with pytest.raises(MediaError, match="medium 'interior': phase function RayleighPhaseFunction is not supported"):
        VolumeElements(_medium_scene(medium), resolution=4)


def test_too_large_grid_is_refused_before_allocating():
    scene = _sphere(sigma_t=1.0)
    with pytest.raises(MediaError, match=r"4096 x 4096 x 4096 grid needs about \d+ MiB"):
        VolumeElements(scene, resolution=4096)
    with pytest.raises(MediaError, match="media_resolution"):
        VolumeElements(scene, resolution=0)
    atlas = build_atlas(scene, patches=64)
    with pytest.raises(MediaError, match="media_directions"):
        MediaTransport(scene, atlas, VolumeElements(scene, resolution=2), directions=0)


def test_scene_without_medium_is_refused():
    scene = mi.load_dict({"type": "scene", "box": {"type": "cube"}})
    with pytest.raises(MediaError, match="no medium"):
        VolumeElements(scene)


# ------------------------------------------------------------ the cloud
def _cloud_in_sky(sky):
    cloud = {
        "type": "heterogeneous",
        "scale": 12.0,
        "albedo": {"type": "rgb", "value": 1.0},
        "sigma_t": {
            "type": "gridvolume",
            "filename": str(SCENES / "cloud.vol"),
            "use_grid_bbox": True,
            "filter_type": "nearest",
        },
    }
    return mi.load_dict(
        {
            "type": "scene",
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": sky}},
            "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": cloud},
            "sensor": {
                "type": "perspective",
                "fov": 40,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0.6, -3.4], target=[0, 0, 0], up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
            },
        }
    )


def test_non_absorbing_cloud_under_a_constant_sky_is_the_sky_everywhere():
    # Heterogeneous density behind an index-matched boundary, no patches at
    # all: radiance = the sky's in every voxel and every pixel.
    sky = 0.3
    scene = _cloud_in_sky(sky)
    op, it = _solve(scene, resolution=16, directions=16, steps=100, burn_in=30, patches=64)
    assert op.patches == 0
    m = it.mean_numpy()[op.patches :]
    dense = op.volume.sigma_t_numpy > 0
    assert dense.sum() > 100 and op.volume.sigma_t_numpy.max() * op.volume.cell[0] > 1  # optically thick voxels
    assert np.abs(m[dense] / sky - 1).max() < 0.02
    img = _camera_image(scene, op, it.mean32(), per_pixel=4)
    assert np.abs(img / sky - 1).max() < 0.02


def _ball_in_sky(sigma_t):
    # A non-absorbing ball behind an index-matched boundary under a sky of 1:
    # nothing emits (the start Le is 0 everywhere), the answer is 1 in every
    # voxel and pixel, and the light reaches the centre through many orders of
    # scattering (the collection's media scenes, lit by an environment map).
    medium = {"type": "homogeneous", "sigma_t": sigma_t, "albedo": 1.0}
    return mi.load_dict(
        {
            "type": "scene",
            "sky": {"type": "constant", "radiance": 1.0},
            "ball": {"type": "sphere", "bsdf": {"type": "null"}, "interior": medium},
            "sensor": {
                "type": "perspective",
                "fov": 40,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, -4], target=[0, 0, 0], up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": 8, "height": 8},
            },
        }
    )


@pytest.mark.parametrize("start", ["ambient", "emission"])
def test_coarse_start_takes_a_medium_near_its_answer_in_a_few_steps(start):
    # The integrator's default start with a medium (start = "ambient") is the
    # coarse start: after 4 steps the ball's voxels are within 3 % of the sky
    # (measured over 8 seeds: 0.983 +- 0.002, min 0.976). From Le (start =
    # "emission", the paper's) the same 4 steps' mean is half the answer: the
    # start-up bias, which decays like 1 / steps.
    scene = _ball_in_sky(2.0)
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "media_resolution": 6,
            "media_directions": 32,
            "burn_in": 0,
            "start": start,
            "sampler": {"type": "independent"},
        }
    )
    integ.step(scene, 4)
    inside = np.linalg.norm(_voxel_centres(integ.volume), axis=1) < 0.8
    voxels = integ.voxel_radiance()[inside]
    image = np.asarray(integ.render_mean(scene, spp=4))
    if start == "emission":
        assert voxels.mean() < 0.6 and image.min() < 0.7
        return
    assert abs(voxels.mean() - 1) < 0.03 and voxels.min() > 0.95 and image.min() > 0.95
    # A reset goes back to the same start.
    first = np.asarray(integ.iteration.start)
    integ.reset(scene)
    assert integ.iterations == 0 and np.array_equal(np.asarray(integ.iteration.start), first)


def test_a_diffuse_box_standing_in_the_fog_without_naming_it_matches_volpath():
    # A dark diffuse box inside a fog ball, naming no medium (no medium transition: volpath's rays
    # keep the fog when they leave it), under a sky of 1. The lines leaving the box took the fog
    # around it for vacuum: the ball's pixels 17 % bright. Measured now: -4.3 % with 8^3 voxels
    # (-2.7 % with 16^3, -1.9 % with 24^3: the voxels cut by the box), the spread over seeds 0.1 %.
    T = mi.ScalarTransform4f
    desc = {
        "type": "scene",
        "sky": {"type": "constant", "radiance": 1.0},
        "fog": {"type": "homogeneous", "id": "fog", "sigma_t": 3.0, "albedo": 0.95},
        "ball": {"type": "sphere", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "fog"}},
        "box": {"type": "cube", "to_world": T().scale(0.45), "bsdf": {"type": "diffuse", "reflectance": 0.2}},
        "sensor": {
            "type": "perspective",
            "fov": 40,
            "to_world": T().look_at(origin=[0, 1.5, -3.5], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
        },
    }
    scene = mi.load_dict(desc)
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "volpath", "max_depth": -1}), spp=2048, seed=3))
    integ = mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 256,
            "media_resolution": 8,
            "media_directions": 32,
            "burn_in": 10,
            "sampler": {"type": "independent"},
        }
    )
    integ.step(scene, 60)
    image = np.asarray(integ.render_mean(scene, spp=64))
    ball = np.abs(ref - 1).max(axis=-1) > 0.02
    assert ball.sum() > 100
    assert abs(image[ball].mean() / ref[ball].mean() - 1) < 0.08
    # A camera in the fog (its 'medium') looking at the box: the box is passed when finding where the
    # camera is (it was refused as ambiguous: the first surface its rays meet carries no medium), and
    # the view starts in the fog. Measured: -2.8 .. -3.5 % over 3 seeds (against 8192 spp).
    inside = dict(desc, sensor={**desc["sensor"], "medium": {"type": "ref", "id": "fog"}})
    inside["sensor"]["to_world"] = T().look_at(origin=[0, 0.2, -0.85], target=[0, 0, 0], up=[0, 1, 0])
    scene = mi.load_dict(inside)
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "volpath", "max_depth": -1}), spp=1024, seed=3))
    integ.step(scene, 60)
    image = np.asarray(integ.render_mean(scene, spp=64))
    assert abs(image.mean() / ref.mean() - 1) < 0.08


def test_cloud_scene_matches_volpath():
    # scenes/cloud.xml (albedo 0.9, sky and area light), the file's own
    # voxels: the pixels that see the cloud against volpath at 4096 spp.
    # Measured: 1.7 % with 32^3 voxels, 4.5 % with 16^3 (resampled).
    scene = mi.load_file(str(SCENES / "cloud.xml"), albedo=0.9, light=4.0, width=32)
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "volpath", "max_depth": -1}), spp=4096, seed=5))
    op, it = _solve(scene, resolution=32, directions=16, steps=120, burn_in=24, patches=64)
    img = _camera_image(scene, op, it.mean32(), per_pixel=8)
    # Pixels where either image sees the cloud (not the bare sky, 0.3).
    cloud = np.maximum(np.abs(ref - 0.3), np.abs(img - 0.3)).max(axis=-1) > 2e-3
    assert cloud.sum() > 150
    assert np.abs(img - ref)[cloud].sum() / np.abs(ref)[cloud].sum() < 0.03


def test_spectrally_varying_extinction_is_refused_naming_the_medium():
    medium = mi.load_dict(
        {"type": "homogeneous", "albedo": 0.5, "scale": 4.0, "sigma_t": {"type": "rgb", "value": [0.2, 0.5, 0.9]}}
    )
    with pytest.raises(
        MediaError, match="medium 'interior'.*sigma_t varies between colour channels.*give it a grey sigma_t"
    ):
        VolumeElements(_medium_scene(medium), resolution=4)


def test_too_many_lines_are_refused_before_tracing():
    scene = _sphere(sigma_t=1.0)
    atlas = build_atlas(scene, patches=64)
    vol = VolumeElements(scene, resolution=64)
    with pytest.raises(MediaError, match=r"lines per step .*media_directions 4096.* need about \d+ MiB"):
        MediaTransport(scene, atlas, vol, directions=4096)


def test_default_step_takes_128_axes_and_the_surface_operators_values():
    scene = _sphere(sigma_t=1.0)
    atlas = build_atlas(scene, patches=64)
    op = MediaTransport(scene, atlas, VolumeElements(scene, resolution=4))
    assert op.directions == 128
    # Line spacing at most the voxel size over the bounding sphere.
    assert 2 * op.surface.radius / op.lines <= op.volume.cell[0] * (1 + 1e-6)
    assert op.lines_per_step == 2 * 128 * op.lines**2
    assert op.values_per_step == 5  # rotation (3) and grid offset (2)


def test_null_bsdf_without_a_medium_is_a_delta_surface():
    # (no patches: lines go on through it, tests/test_delta.py)
    scene = mi.load_dict(
        {"type": "scene", "box": {"type": "cube", "bsdf": {"type": "null"}}, "sky": {"type": "constant"}}
    )
    atlas = build_atlas(scene, patches=64)
    assert atlas.count == 0 and [s.name for s in atlas.delta.shapes] == ["box"]


def test_default_resolution_is_the_grid_files_own():
    scene = mi.load_file(str(SCENES / "cloud.xml"))
    vol = VolumeElements(scene)
    assert tuple(vol.resolution) == (32, 32, 32)
    # The file's voxels exactly (nearest filter, same box as the cube).
    data = np.asarray(mi.VolumeGrid(str(SCENES / "cloud.vol")), dtype=np.float64).reshape(32, 32, 32)
    assert np.allclose(vol.sigma_t_numpy, 12.0 * data.ravel(), rtol=1e-5, atol=1e-6)  # x fastest = [z, y, x] order
    assert tuple(VolumeElements(_sphere(sigma_t=1.0)).resolution) == (16, 16, 16)
