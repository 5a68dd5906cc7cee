"""Henyey-Greenstein media on direction bins, and delta emitters lighting a
medium (its voxels and the surfaces behind it) through its transmittance.

Exact answers: the cube map's solid angles and the bin-averaged kernel's
normalisation; a non-absorbing HG medium in a black emitting sphere keeps
``Le`` (for any phase function); the sun through an absorbing slab
``E cos exp(-sigma d)``, a point light in an absorbing sphere ``I
exp(-sigma r) / r^2``, the once-scattered sun ``albedo E T / (4 pi)``;
Mitsuba's ``volpath`` on a sun-lit ball, isotropic and HG."""

import math
import sys
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.media.phase import CubeBins, PhaseKernel
from si_mitsuba.transport.media.volume import VolumeElements
from si_mitsuba.transport.operators.media import MediaError, MediaTransport

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_media import _camera_image, _solve, _voxel_centres


def _unit(n, seed=1):
    w = np.random.default_rng(seed).normal(size=(n, 3))
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def _error(img, ref, mask):
    return float(np.abs(img - ref)[mask].sum() / np.abs(ref)[mask].sum())


# ------------------------------------------------------------ the bins
def test_cube_bins_cover_the_sphere_and_index_consistently():
    for n in (1, 3, 4):
        bins = CubeBins(n)
        assert bins.count == 6 * n * n
        assert abs(bins.solid_angle.sum() - 4 * math.pi) < 1e-12
        assert np.array_equal(bins.index_numpy(bins.centres), np.arange(bins.count))
        w = _unit(2000)
        jit = np.asarray(bins.index(mi.Vector3f(w.T.astype(np.float32))))
        assert np.array_equal(jit, bins.index_numpy(w))
        # Each bin's directions are nearer its centre than the far side of the cube.
        assert (np.einsum("ij,ij->i", w, bins.centres[jit]) > 0.5).all()


@pytest.mark.parametrize("g", [0.3, 0.6, 0.9, 0.99, -0.5])
def test_bin_averaged_kernel_is_symmetric_and_conserves_energy(g):
    k = PhaseKernel(g, 4, isotropic=False)
    Q, omega = k.matrix, k.solid_angle
    assert k.count == 96 and Q.shape == (96, 96) and (Q > 0).all()
    assert np.abs(Q - Q.T).max() <= 1e-12 * Q.max()
    assert np.abs(Q @ omega - 1).max() < 1e-10  # albedo 1 loses nothing
    # Light arriving in a bin keeps its direction's sense: the kernel's
    # asymmetry over the bin centres is g, less the bins' spread (measured:
    # 0.293, 0.586, 0.882 and -0.488 for g = 0.3, 0.6, 0.9, -0.5).
    assert abs(k.mean_cosine() - g) < 0.03 * abs(g) + 1e-3
    if g > 0:
        assert (np.argmax(Q, axis=1) == np.arange(96)).all()
    # Exact incident directions: rows normalised the same way.
    rows = k.rows(_unit(50))
    assert np.abs(rows @ omega - 1).max() < 1e-10


def test_isotropic_kernel_is_one_over_four_pi_and_needs_no_bins():
    k = PhaseKernel()
    assert k.count == 1 and np.allclose(k.matrix, 1 / (4 * math.pi))
    assert np.allclose(k.rows(_unit(3)), 1 / (4 * math.pi))
    C = mi.Color3f(np.array([[2.0, 0, 1]] * 3, dtype=np.float32))
    S = k.contract(C, mi.Float([4.0, 0.0, 2.0]), mi.Color3f(0.5))
    assert np.allclose(np.asarray(S)[0], [0.25, 0.0, 0.25])
    # HG g = 0 is isotropic: one bin, not 96.
    medium = mi.load_dict({"type": "homogeneous", "phase": {"type": "hg", "g": 0.0}})
    scene = mi.load_dict({"type": "scene", "box": {"type": "cube", "bsdf": {"type": "diffuse"}, "interior": medium}})
    assert VolumeElements(scene, resolution=2).phase.count == 1


def test_hg_contraction_matches_numpy():
    k = PhaseKernel(0.6, 2, isotropic=False)
    V, K = 5, k.count
    rng = np.random.default_rng(3)
    C = rng.random((V * K, 3))
    depth = np.array([1.0, 2.0, 0.0, 0.5, 3.0])
    albedo = rng.random((V, 3))
    S = np.asarray(
        k.contract(
            mi.Color3f(C.T.astype(np.float32)),
            mi.Float(depth.astype(np.float32)),
            mi.Color3f(albedo.T.astype(np.float32)),
        )
    ).T.reshape(V, K, 3)
    expect = 4 * math.pi * np.einsum("vkc,kj->vjc", C.reshape(V, K, 3), k.matrix)
    expect *= np.where(depth > 0, 1 / np.where(depth > 0, depth, 1), 0)[:, None, None] * albedo[:, None, :]
    assert np.allclose(S, expect, rtol=2e-5, atol=1e-7)


# ------------------------------------------------------------ exact checks with HG
def _hg_sphere(g, sigma_t=2.0, albedo=1.0, rho=0.0, Le=1.0):
    medium = {
        "type": "homogeneous",
        "sigma_t": sigma_t,
        "albedo": {"type": "rgb", "value": albedo},
        "phase": {"type": "hg", "g": g},
    }
    return mi.load_dict(
        {
            "type": "scene",
            "walls": {
                "type": "sphere",
                "flip_normals": True,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": Le}},
                "exterior": medium,
            },
            "sensor": {
                "type": "perspective",
                "fov": 90,
                "medium": medium,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, -0.6], target=[0, 0, 1], up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
            },
        }
    )


# A lobe narrower than a bin (g = 0.95) scatters a line's light almost only
# into its own bin, so a bin is updated only in the steps where some line
# direction falls in it: it needs more line directions (2 D) than bins (96).
# Measured after 300 steps, g = 0.95: with D = 16 bins within 51 % (rms
# 12 %), the voxels' mean 1.8 % low, the image within 28 %; with D = 64 bins
# within 10 % (rms 2.7 %), voxels within 0.4 %, the image within 6.7 %.
@pytest.mark.parametrize(
    "g,directions,bin_tol,image_tol", [(0.6, 16, 0.045, 0.025), (-0.4, 16, 0.045, 0.025), (0.95, 64, 0.15, 0.1)]
)
def test_non_absorbing_hg_medium_in_black_emitting_sphere_keeps_le(g, directions, bin_tol, image_tol):
    Le = 1.5
    scene = _hg_sphere(g, sigma_t=2.0, Le=Le)
    op, it = _solve(scene, resolution=8, directions=directions, steps=300, burn_in=30, patches=256)
    K = op.phase.count
    assert K == 96
    m = it.mean_numpy()[op.patches :].reshape(op.volume.count, K, 3)
    inside = np.linalg.norm(_voxel_centres(op.volume), axis=1) < 0.9
    # Every voxel, every direction bin: a bin sees few lines per step, so
    # its mean is noisier than the voxel's (measured with g = 0.6 after 120
    # and 400 steps: bins within 5.3 % and 3.1 %, voxels within 0.6 % and
    # 0.3 %, the image within 2.3 % and 1.7 %).
    assert np.abs(m[inside] / Le - 1).max() < bin_tol
    voxel = np.einsum("vkc,k->vc", m, op.phase.solid_angle / (4 * math.pi))
    assert np.abs(voxel[inside] / Le - 1).max() < 0.01
    img = _camera_image(scene, op, it.mean32(), per_pixel=4)
    assert np.abs(img / Le - 1).max() < image_tol


def test_hg_state_too_large_is_refused_with_its_size():
    scene = _hg_sphere(0.6)
    with pytest.raises(
        MediaError,
        match=r"a 64 x 64 x 64 grid with Henyey-Greenstein \(g = 0.6\) state in 1536 "
        r"direction bins per voxel \(media_phase_bins 16\) needs about \d+ MiB.*"
        r"lower media_resolution or media_phase_bins",
    ):
        VolumeElements(scene, resolution=64, phase_bins=16)
    with pytest.raises(MediaError, match="media_phase_bins must be an integer >= 1, got 0"):
        VolumeElements(scene, resolution=4, phase_bins=0)


# ------------------------------------------------------------ delta emitters through a medium
def _slab_under_sun(sigma_t, albedo, sun=(0.0, -1.0, 0.0), resolution=8):
    # A floor y = -1 (reflectance 0.5) under an absorbing cube [-1, 1]^3 with
    # an index-matched boundary, the sun above.
    medium = {"type": "homogeneous", "sigma_t": sigma_t, "albedo": {"type": "rgb", "value": albedo}}
    return mi.load_dict(
        {
            "type": "scene",
            "sun": {"type": "directional", "direction": list(sun), "irradiance": {"type": "rgb", "value": 2.0}},
            "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": medium},
            "floor": {
                "type": "rectangle",
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}},
                "to_world": mi.ScalarTransform4f().translate([0, -1.001, 0]).rotate([1, 0, 0], -90).scale(3.0),
            },
        }
    )


def test_sun_through_an_absorbing_slab_lights_the_floor_by_beer_lambert():
    sigma = 0.7
    scene = _slab_under_sun(sigma, 0.0)
    atlas = build_atlas(scene, patches=900, first_shot=False)
    op = MediaTransport(scene, atlas, VolumeElements(scene, resolution=8), directions=4)
    le = np.asarray(op.emission()).T[: op.patches]
    centres = _patch_centres(atlas)
    under = (np.abs(centres[:, 0]) < 0.9) & (np.abs(centres[:, 2]) < 0.9)
    outside = (np.abs(centres[:, 0]) > 1.1) | (np.abs(centres[:, 2]) > 1.1)
    assert under.sum() > 50 and outside.sum() > 50
    lit = 0.5 / math.pi * 2.0
    assert np.allclose(le[outside], lit, rtol=1e-5)
    # The sun crosses the 2 units of the cube: exp(-2 sigma), whatever the
    # voxels (homogeneous; the binary ray test would have said 0).
    assert np.allclose(le[under], lit * math.exp(-2 * sigma), rtol=1e-4)


def _patch_centres(atlas):
    """The centre of every patch (its one stratified point), numpy (P, 3)."""
    from si_mitsuba.transport.atlas import geometry
    from si_mitsuba.transport.atlas.first_shot import stratified_parameters

    tri, grid = stratified_parameters(1)
    mesh = atlas.patch_kind() == geometry.KIND_MESH
    st = np.where(mesh[:, None], tri[0], grid[0]).astype(np.float32)
    p, _, _, _ = atlas.locate(
        mi.UInt32(np.arange(atlas.count, dtype=np.uint32)), mi.Float(st[:, 0]), mi.Float(st[:, 1])
    )
    return np.asarray(p, dtype=np.float64).T


def test_point_and_spot_lights_inside_an_absorbing_sphere_light_the_walls_by_beer_lambert():
    sigma, I = 1.3, 5.0
    medium = {"type": "homogeneous", "sigma_t": sigma, "albedo": {"type": "rgb", "value": 0.0}}
    scene = mi.load_dict(
        {
            "type": "scene",
            "lamp": {"type": "point", "position": [0, 0, 0], "intensity": {"type": "rgb", "value": I}},
            "walls": {
                "type": "sphere",
                "flip_normals": True,
                "exterior": medium,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.4}},
            },
        }
    )
    atlas = build_atlas(scene, patches=256, first_shot=False)
    op = MediaTransport(scene, atlas, VolumeElements(scene, resolution=8), directions=4)
    le = np.asarray(op.emission()).T[: op.patches]
    # The radius is 1; the shadow ray stops at the light, inside the medium.
    assert np.allclose(le, 0.4 / math.pi * I * math.exp(-sigma), rtol=2e-3)
    # A spot light (full intensity within 20 degrees of +x, none beyond 30)
    # in the same place: the same on the walls inside its beam, 0 outside.
    spot = mi.load_dict(
        {
            "type": "scene",
            "lamp": {
                "type": "spot",
                "intensity": {"type": "rgb", "value": I},
                "beam_width": 20.0,
                "cutoff_angle": 30.0,
                "to_world": mi.ScalarTransform4f().look_at([0, 0, 0], [1, 0, 0], [0, 0, 1]),
            },
            "walls": {
                "type": "sphere",
                "flip_normals": True,
                "exterior": medium,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.4}},
            },
        }
    )
    atlas = build_atlas(spot, patches=1024, first_shot=False)
    op = MediaTransport(spot, atlas, VolumeElements(spot, resolution=8), directions=4)
    le = np.asarray(op.emission()).T[: op.patches, 0]
    cos = _patch_centres(atlas)[:, 0]
    beam, dark = cos > math.cos(math.radians(15)), cos < math.cos(math.radians(35))
    assert beam.sum() > 10 and dark.sum() > 500
    assert np.allclose(le[beam], 0.4 / math.pi * I * math.exp(-sigma), rtol=5e-3)
    assert np.all(le[dark] == 0)


def test_sun_scattered_once_by_the_voxels_is_albedo_e_t_over_four_pi():
    sigma, albedo, E, res = 0.8, 0.5, 2.0, 8
    scene = _slab_under_sun(sigma, albedo, resolution=res)
    atlas = build_atlas(scene, patches=64, first_shot=False)
    vol = VolumeElements(scene, resolution=res)
    op = MediaTransport(scene, atlas, vol, directions=4)
    s1 = np.asarray(op.emission()).T[op.patches :]
    # The sun comes from +y; a voxel's stratified points (2 per axis) sit at
    # depths 1 - y below the top face.
    y = _voxel_centres(vol)[:, 1]
    h = vol.cell[0]
    depth = 1 - (y[:, None] + np.array([-0.25, 0.25]) * h)
    expect = albedo * E / (4 * math.pi) * np.exp(-sigma * depth).mean(axis=1)
    assert np.allclose(s1, expect[:, None], rtol=1e-4)
    # And the voxels' average is the exact one to O((sigma h)^2).
    exact = albedo * E / (4 * math.pi) * np.exp(-sigma * (1 - y)) * np.sinh(sigma * h / 2) / (sigma * h / 2)
    assert np.allclose(s1, exact[:, None], rtol=0.01)


def _sun_ball(g, albedo=0.8, sigma_t=2.0, sun=(1.0, -1.0, 0.3), width=16):
    phase = {"type": "hg", "g": g} if g else {"type": "isotropic"}
    medium = {"type": "homogeneous", "sigma_t": sigma_t, "albedo": {"type": "rgb", "value": albedo}, "phase": phase}
    return mi.load_dict(
        {
            "type": "scene",
            "sun": {"type": "directional", "direction": list(sun), "irradiance": {"type": "rgb", "value": 3.0}},
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.1}},
            "ball": {"type": "sphere", "bsdf": {"type": "null"}, "interior": medium},
            "sensor": {
                "type": "perspective",
                "fov": 45,
                "to_world": mi.ScalarTransform4f().look_at(origin=[2.6, -2.6, 0.8], target=[0, 0, 0], up=[0, 0, 1]),
                "film": {"type": "hdrfilm", "width": width, "height": width, "rfilter": {"type": "box"}},
            },
        }
    )


def _volpath(scene, spp=8192, seed=3):
    return np.asarray(
        mi.render(scene, integrator=mi.load_dict({"type": "volpath", "max_depth": -1}), spp=spp, seed=seed)
    )


def test_sun_lit_ball_matches_volpath():
    # Isotropic, albedo 0.8, optical radius 2, the camera facing the sun
    # across the ball. Measured: 2.2 % (two volpath images at 8192 spp
    # differ by 1.4 %).
    scene = _sun_ball(0.0)
    ref = _volpath(scene)
    op, it = _solve(scene, resolution=12, directions=32, steps=100, burn_in=20, patches=64)
    img = _camera_image(scene, op, it.mean32(), per_pixel=8)
    ball = np.abs(ref - 0.1).max(axis=-1) > 1e-3
    assert ball.sum() > 60
    assert _error(img, ref, ball) < 0.03


def test_hg_sun_lit_ball_matches_volpath_and_the_phase_function_matters():
    # HG g = 0.6 seen against the sun: forward scattering brightens the ball
    # about threefold over isotropic. Measured: 6.3 % with 4 bins and 100
    # steps (two volpath images at 8192 spp differ by 2.8 %); against 16384
    # spp after 300 steps 5.5 % with 4 bins, 3.4 % with 8. The isotropic
    # solve is 66 % off.
    scene = _sun_ball(0.6)
    ref = _volpath(scene)
    ball = np.abs(ref - 0.1).max(axis=-1) > 1e-3
    op, it = _solve(scene, resolution=12, directions=32, steps=100, burn_in=20, patches=64)
    img = _camera_image(scene, op, it.mean32(), per_pixel=8)
    assert _error(img, ref, ball) < 0.08
    iso, it_iso = _solve(_sun_ball(0.0), resolution=12, directions=32, steps=60, burn_in=10, patches=64)
    assert _error(_camera_image(scene, iso, it_iso.mean32(), per_pixel=4), ref, ball) > 0.4


def test_view_interpolates_the_bins_bilinearly():
    # The weights of the four bins sum to 1 everywhere, and interpolating a
    # smooth field given at the bin centres (f = c . e) errs about 3.4x less
    # than the nearest bin (measured: 0.021 against 0.073 mean error).
    bins = CubeBins(4)
    w = _unit(5000, seed=2)
    corners = bins.corners(mi.Vector3f(w.T.astype(np.float32)))
    assert len(corners) == 4
    weights = sum(np.asarray(c[1]) for c in corners)
    assert np.abs(weights - 1).max() < 1e-6 and min(np.asarray(c[1]).min() for c in corners) >= 0
    e = np.array([0.3, -0.5, 0.8])
    f = bins.centres @ e
    interpolated = sum(np.asarray(c[1]) * f[np.asarray(c[0])] for c in corners)
    nearest = f[bins.index_numpy(w)]
    assert np.abs(interpolated - w @ e).mean() < 0.4 * np.abs(nearest - w @ e).mean()
    # At a bin centre the interpolation is that bin's value.
    at_centres = bins.corners(mi.Vector3f(bins.centres.T.astype(np.float32)))
    values = sum(np.asarray(c[1]) * f[np.asarray(c[0])] for c in at_centres)
    assert np.allclose(values, f, atol=1e-6)
