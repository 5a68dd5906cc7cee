"""Gradients in scenes with delta and glossy surfaces (issue 22, item 3;
docs/design.md sections 5.13-5.15): the adjoint walks the lines' chains
through mirrors, glass and glossy surfaces, and the displays' backward pass
follows the camera paths through them to the diffuse vertex they read.

Exact answers: the chains' weights are the same in both senses (the delta
BSDFs' samples in ``Importance`` mode are reciprocal); the adjoint step's
walk is the exact transpose of the primal's, line by line (a dot-product
identity to float precision), and that transpose is not the walk itself where
glossy chains gather in one sense; the gradient of a diffuse wall's
reflectance against central differences of Mitsuba's ``path`` (the same
seeds, no Russian roulette); the gradient of the only emitter's radiance
against Euler's identity (the image is linear in it: ``sum Le dI/dLe = I``);
forward against reverse mode. Tolerances are the measured spread over seeds
with a margin of at least 4 sigma, stated at each test. What stays refused:
the parameters of the delta and glossy BSDFs themselves, by name.
"""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from test_delta import LAMP_RADIANCE, MIRROR, T, mirror_room
from test_glossy import glossy_room
from test_optimisation_pace import KEY, _plates, _with_gradient

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.errors import ParameterError
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.operators.build import make_operator

BACK = "back.bsdf.reflectance.value"  # behind the camera: the image shows it in the (rough) mirror only
LAMP = "lamp.emitter.radiance.value"


# ------------------------------------------------------------ the chains are reciprocal
def _local(cos, phi=0.3):
    sin = np.sqrt(1 - cos * cos)
    return np.array([sin * np.cos(phi), sin * np.sin(phi), cos])


def _branches(bsdf, wi, n=4096):
    """``[(wo, P w)]``: the directions ``bsdf.sample`` (``Importance`` mode) sends ``wi`` to and, per
    direction, the branch probability times the sample's weight (``n`` stratified values of the
    branch choice; the delta lobes ignore the 2D sample)."""
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    si.uv = mi.Point2f(0.5, 0.5)
    si.wi = mi.Vector3f(*[np.full(n, c, np.float32) for c in wi])
    u1 = mi.Float(((np.arange(n) + 0.5) / n).astype(np.float32))
    bs, weight = bsdf.sample(mi.BSDFContext(mi.TransportMode.Importance), si, u1, mi.Point2f(0.5, 0.5))
    ok = np.broadcast_to(np.asarray(bs.pdf), n) > 0  # (literals of width 1 where a BSDF returns constants)
    wo = np.broadcast_to(np.asarray(bs.wo).reshape(3, -1), (3, n)).T[ok]
    value = np.broadcast_to(np.asarray(mi.unpolarized_spectrum(weight)).reshape(3, -1), (3, n)).T[ok]
    out = []
    for d in np.unique(np.round(wo, 4), axis=0):
        same = np.all(np.abs(wo - d) < 1e-3, axis=1)
        out.append((wo[same][0], value[same].sum(axis=0) / n))
    return out


@pytest.mark.parametrize(
    "bsdf",
    [
        {"type": "conductor", "material": "Au"},
        {"type": "dielectric"},
        {"type": "dielectric", "int_ior": 1.33, "specular_transmittance": {"type": "rgb", "value": [0.9, 0.6, 0.3]}},
        {"type": "thindielectric"},
        {"type": "null"},
        {"type": "mask", "opacity": 0.3, "bsdf": {"type": "conductor", "material": "Cu"}},
        {"type": "twosided", "bsdf": {"type": "conductor", "material": "Al"}},
    ],
    ids=["conductor", "dielectric", "tinted water", "thindielectric", "null", "mask", "twosided"],
)
def test_the_lines_chains_weigh_the_same_in_both_senses(bsdf):
    # A line arriving along -wi leaves along wo with probability times weight P w (the walk's sample, in
    # Importance mode); the line arriving along -wo must leave along wi with the same P w, channel by
    # channel, so that one chain serves both senses (design 5.14). Exact up to the branch choice's
    # stratification (1/4096): tolerance 1e-3.
    b = mi.load_dict(bsdf)
    for cos in (0.95, 0.6, 0.25, -0.4, -0.9):  # (the back side too: inside a dielectric)
        wi = _local(cos)
        branches = _branches(b, wi)
        assert branches or cos < 0  # (a one-sided conductor is black from behind, both senses alike)
        for wo, forward in branches:
            back = [v for d, v in _branches(b, wo) if np.allclose(d, wi, atol=2e-3)]
            assert len(back) == 1, (cos, wo)
            assert np.allclose(back[0], forward, atol=1e-3), (cos, wo, forward, back[0])


# ------------------------------------------------------------ the transposed walk
def _every_surface_scene(kind: str) -> mi.Scene:
    """The mirror room under a constant sky seen through an opening, with a point light; for ``kind``
    ``"delta"`` and ``"glossy"`` with a glass sphere, a thin pane, a mirror sphere in a null box and a
    masked mirror (``"glossy"``: the wall and floor of the glossy room too); ``"plain"``: the doubled room,
    diffuse only."""
    scene = {"plain": lambda: mirror_room(mirror=False), "delta": mirror_room, "glossy": glossy_room}[kind]()
    d = {
        "type": "scene",
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}},
        "point": {"type": "point", "position": [0.2, -0.4, 0.6], "intensity": {"type": "rgb", "value": 2.0}},
    }
    if kind == "plain":
        for shape in scene.shapes():
            if shape.id() not in ("ceiling", "ceiling_image"):  # (the opening the sky shines through)
                d[shape.id()] = shape
        return mi.load_dict(d, optimize=False)
    d |= {
        "glass": {"type": "sphere", "center": [0.3, 0.3, -0.5], "radius": 0.3, "bsdf": {"type": "dielectric"}},
        "ball": {"type": "sphere", "center": [-0.4, -0.4, -0.6], "radius": 0.25, "bsdf": MIRROR},
        "box": {
            "type": "cube",
            "to_world": T().translate([-0.4, -0.4, -0.6]) @ T().scale(0.35),
            "bsdf": {"type": "null"},
        },
        "pane": {
            "type": "rectangle",
            "to_world": T().translate([0, 0.2, 0]) @ T().rotate([1, 0, 0], 70) @ T().scale(0.5),
            "bsdf": {"type": "thindielectric"},
        },
        "masked": {
            "type": "rectangle",
            "to_world": T().translate([-0.5, 0.5, 0.2]) @ T().rotate([0, 1, 0], 50) @ T().scale(0.3),
            "bsdf": {"type": "mask", "opacity": 0.5, "bsdf": MIRROR},
        },
    }
    for shape in scene.shapes():
        if shape.id() != "ceiling":  # (the opening the sky shines through)
            d[shape.id()] = shape
    return mi.load_dict(d, optimize=False)


@pytest.mark.parametrize("kind", ["plain", "delta", "glossy"])
def test_the_adjoint_walk_is_the_transpose_of_the_lines_walk(kind):
    # For random a, b over the patches and one step's lines: <a, Phi(b) - Phi(0)> = <Phi^T(a), b> (Phi(0):
    # the sky's and the point light's part, which belongs to the source). Float32 sums: measured within
    # 1.2e-7 relative; tolerance 1e-5. Through delta chains Phi's linear part is symmetric itself; glossy
    # chains gather in one sense, so there it is not (measured 0.8-7 % apart): the transpose must be its own.
    # (The plain scene: the straight walk's transpose, the sky left out.)
    scene = _every_surface_scene(kind)
    atlas = build_atlas(scene, patches=150)
    op = make_operator("directions", scene, atlas, lines=48, directions=3)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, 1)
    rng = np.random.default_rng(1)
    zero = dr.zeros(mi.Color3f, atlas.count)
    asymmetry = []
    for _ in range(3):
        lines = op.bundle(*op.draw(sampler))
        sampler.advance()
        a, b = (rng.random((atlas.count, 3)).astype(np.float32) for _ in range(2))
        env = np.asarray(op.flux(zero, *lines)).T
        lin_a, lin_b = (np.asarray(op.flux(mi.Color3f(x.T), *lines)).T - env for x in (a, b))
        transposed = np.asarray(op.transposed_flux(mi.Color3f(a.T), *lines)).T
        forward = np.sum(a.astype(np.float64) * lin_b, axis=0)
        assert np.allclose(np.sum(transposed.astype(np.float64) * b, axis=0), forward, rtol=1e-5, atol=0)
        asymmetry.append(np.abs(np.sum(lin_a.astype(np.float64) * b, axis=0) / forward - 1).max())
    if kind == "glossy":
        assert max(asymmetry) > 3e-3
    else:
        assert max(asymmetry) < 1e-5


# ------------------------------------------------------------ gradients against path
def _path_difference(make, key, h, spp):
    """``(I(+h) - I(-h)) / 2h`` per channel of the image mean (each channel of ``key`` shifted by ``h``;
    in RGB a channel of the reflectance moves that channel of the image only) by ``path`` at the same
    seed, without Russian roulette (its choices would differ between the two sides)."""
    path = mi.load_dict({"type": "path", "max_depth": 48, "rr_depth": 48})
    means = []
    for sign in (1, -1):
        scene = make(camera=True)
        params = mi.traverse(scene)
        params[key] = mi.Color3f(np.asarray(params[key]).ravel() + sign * h)
        params.update()
        means.append(np.asarray(mi.render(scene, integrator=path, spp=spp, seed=1), np.float64).reshape(-1, 3).mean(0))
    return (means[0] - means[1]) / (2 * h)


def _integrator(adjoint_steps: int, seed: int = 0):
    """The gradient tests' integrator: 100 patches, 6 x 32^2 lines a step, seeded pcg32."""
    return mi.load_dict(
        {
            "type": "stochastic_iteration",
            "patches": 100,
            "line_budget": 6 * 32 * 32,
            "adjoint_steps": adjoint_steps,
            "sampler": {"type": "pcg32", "seed": seed},
        }
    )


def _gradients(make, seed, steps=200, adjoint_steps=256, spp=64):
    """The image mean, and its gradients for the back wall's reflectance and the lamp's radiance
    (per channel, the mean taken over the channels too)."""
    scene = make(camera=True)
    integ = _integrator(adjoint_steps, seed)
    params = _with_gradient(scene, BACK, LAMP)
    integ.step(scene, steps - 1)
    image = mi.render(scene, params, integrator=integ, spp=spp, seed=seed)
    dr.backward(dr.mean(image, axis=None))
    mean = np.asarray(image, np.float64).reshape(-1, 3).mean(0)
    return mean, {key: 3 * np.asarray(dr.grad(params[key]), np.float64).ravel() for key in (BACK, LAMP)}


@pytest.mark.parametrize("glossy", [False, True], ids=["mirror", "rough mirror and plastic floor"])
def test_forward_mode_agrees_with_reverse_mode(glossy):
    # The dot-product test of test_adjoint through the (rough) mirror: <w, dI(v)> by the tangent iteration
    # and the display's forward pass equals <v, dl/dtheta> by the adjoint and the backward pass, for
    # l = <w, I>. Both passes share the gradient chain's mean and the camera paths (the same seed); they
    # differ by the noise of the tangent and adjoint means (the primal steps only set w, which both
    # share: few are needed). Measured over seeds 0-3: -0.9 .. +1.1 % (mirror), -0.9 .. +0.8 % (glossy),
    # sigma 0.9 %; tolerance 5 %.
    make = glossy_room if glossy else mirror_room
    scene = make(camera=True)
    integ = _integrator(256)
    params = _with_gradient(scene, BACK)
    integ.step(scene, 20)
    v = mi.Color3f(0.3, -0.5, 0.8)
    dr.set_grad(params[BACK], v)
    tangent = np.asarray(integ.render_forward(scene, params, spp=16, seed=2))
    weights = np.linspace(0.5, 1.5, tangent.size).reshape(tangent.shape)
    forward = float(np.sum(weights * tangent))
    dr.set_grad(params[BACK], 0.0)
    integ.render_backward(scene, params, mi.TensorXf(weights.astype(np.float32)), spp=16, seed=2)
    reverse = float(np.dot(np.asarray(dr.grad(params[BACK])).ravel(), [0.3, -0.5, 0.8]))
    assert forward == pytest.approx(reverse, rel=0.05)


def _mirror_tangent():
    """The image's derivative along the back wall's reflectance through the mirror (a few steps, seeded)."""
    scene = mirror_room(camera=True)
    integ = _integrator(16)
    params = _with_gradient(scene, BACK)
    integ.step(scene, 2)
    dr.set_grad(params[BACK], mi.Color3f(0.3, -0.5, 0.8))
    return np.asarray(integ.render_forward(scene, params, spp=4, seed=2), np.float64)


def test_a_forward_pass_after_another_scenes_unfinished_round_of_views():
    # A round of two views whose loss reads one (one derivative pass of two) keeps its materials' AD edges
    # for the other view's pass. A forward pass on another scene then meets them in the display's virtual
    # calls, which trace every registered BSDF, the first scene's too (design 5.13): it clears every solve's
    # kept edges first, and its derivative is the one it has without the other scene (the same seeds: equal
    # up to the order of the sums, far below 1e-4).
    reference = _mirror_tangent()
    scene = _plates(width=8, height=8, views=2)
    params = _with_gradient(scene)
    integ = mi.load_dict({"type": "stochastic_iteration", "sampler": {"type": "pcg32", "seed": 0}})
    first = mi.render(scene, params, integrator=integ, sensor=0, spp=4)
    mi.render(scene, params, integrator=integ, sensor=1, spp=4)
    dr.backward(dr.mean(first, axis=None))
    del first
    assert dr.all(dr.grad(params[KEY]) > 0, axis=None)
    tangent = _mirror_tangent()
    assert np.abs(reference).max() > 0
    np.testing.assert_allclose(tangent, reference, rtol=1e-4, atol=1e-4 * np.abs(reference).max())


def test_a_forward_pass_after_the_operators_walk_ran_while_another_scene_had_gradients():
    # The operator's walk called directly (not through a solve's steps, which suspend AD) while another
    # live scene has a parameter with gradients enabled: a delta chain's BSDF call traces every registered
    # BSDF, that scene's too, and the walk records nothing for AD (design 5.13), so a later forward pass
    # meets no node of it and its derivative is the one it has without the walk (equal up to the order of
    # the sums, far below 1e-4).
    reference = _mirror_tangent()
    scene = _plates(width=8, height=8)
    params = _with_gradient(scene)
    del params
    mirrors = _every_surface_scene("delta")
    atlas = build_atlas(mirrors, patches=150)
    op = make_operator("directions", mirrors, atlas, lines=48, directions=3)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, 1)
    phi = op.flux(dr.ones(mi.Color3f, atlas.count), *op.bundle(*op.draw(sampler)))
    tangent = _mirror_tangent()
    assert not dr.grad_enabled(phi) and dr.all(dr.isfinite(phi), axis=None)
    assert np.abs(reference).max() > 0
    np.testing.assert_allclose(tangent, reference, rtol=1e-4, atol=1e-4 * np.abs(reference).max())


# ------------------------------------------------------------ what stays refused
@pytest.mark.parametrize(
    "make, key, match",
    [
        (mirror_room, "mirror.bsdf.specular_reflectance.value", r"SmoothConductor.*delta BSDF"),
        (glossy_room, "mirror.bsdf.alpha.value", r"RoughConductor.*glossy"),
        (glossy_room, "floor.bsdf.diffuse_reflectance.value", r"RoughPlastic.*diffuse \+ glossy.*lobe's albedo"),
    ],
    ids=["mirror", "rough mirror", "plastic floor"],
)
def test_the_parameters_of_non_diffuse_bsdfs_are_refused_by_name(make, key, match):
    scene = make()
    _with_gradient(scene, key)
    integ = mi.load_dict({"type": "stochastic_iteration"})
    integ.prepare(scene)
    with pytest.raises(ParameterError, match=rf"'{key}'.*{match}"):
        integ.solve.gradients_for(scene)


def test_a_diffuse_bsdf_nested_in_a_glossy_one_is_refused_by_name():
    # A blend's diffuse half: its patches keep the blend's diffuse-lobe albedo, and the chains and camera
    # paths sample the blend whole, so the nested reflectance has no derivative either.
    scene = mirror_room()
    blend = {"type": "blendbsdf", "weight": 0.5, "a": {"type": "diffuse"}, "b": {"type": "roughconductor"}}
    scene.shapes()[[s.id() for s in scene.shapes()].index("floor")].set_bsdf(mi.load_dict(blend))
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.startswith("floor.bsdf.") and k.endswith("reflectance.value"))
    dr.enable_grad(params[key])
    params.update()
    integ = mi.load_dict({"type": "stochastic_iteration"})
    integ.prepare(scene)
    with pytest.raises(ParameterError, match=rf"'{key}'.*nested in the non-diffuse BSDF BlendBSDF"):
        integ.solve.gradients_for(scene)


@pytest.mark.parametrize("glossy", [False, True], ids=["mirror", "rough mirror and plastic floor"])
def test_gradients_through_the_mirror_match_path(glossy):
    # The back wall is behind the camera: the image shows it in the mirror wall only (a rough mirror, and
    # a rough-plastic floor, in the glossy room), so its gradient is all through the display's camera paths
    # and the adjoint's chains. d(image mean)/d(rho_back) against path's central differences (h = 0.05,
    # 512 spp, the same seed on both sides); the lamp's against Euler's identity: the image is linear in
    # the lamp's radiance, the only light, so Le . dI/dLe = I channel by channel, I the image this pass
    # rendered (its camera paths are the backward pass's). Measured over seeds 0-5 (glossy 0-4), per
    # channel: the wall -3.4 .. +1.6 % off path's difference (sigma 1.7 %, path's own 0.1-0.4 % between its
    # seeds), Euler's ratio -4.1 .. +2.7 % (sigma 2 %), both about 1 % low on average (the adjoint's first
    # call starts cold from g); tolerances 9 % and 10 %. Without the chains or the camera paths through
    # the mirror the wall's gradient would be near zero, the lamp's a third and more too small.
    make = glossy_room if glossy else mirror_room
    expected = _path_difference(make, BACK, 0.05, 512)
    mean, grads = _gradients(make, seed=0)
    assert np.all(np.abs(grads[BACK] / expected - 1) < 0.09), (grads[BACK], expected)
    assert np.all(np.abs(grads[LAMP] * LAMP_RADIANCE / mean - 1) < 0.1), (grads[LAMP] * LAMP_RADIANCE, mean)


def test_a_scene_with_gradients_records_nothing_in_another_scenes_steps():
    # A BSDF call traces every live BSDF of the process (Dr.Jit's virtual calls), so a scene whose
    # reflectance has gradients enabled made the lines' walk of any other scene with delta surfaces record
    # AD nodes: its iterate carried gradients, and the walk's symbolic loop, left in the AD graph, crashed
    # the process at exit (test_adjoint's forward test and test_delta's white furnace in one process). The
    # steps run with AD suspended.
    first = mirror_room(mirror=False)
    params = mi.traverse(first)
    dr.enable_grad(params[BACK])
    params.update()
    mi.load_dict({"type": "stochastic_iteration", "patches": 60, "line_budget": 6 * 32 * 32}).step(first, 2)
    second = mi.load_dict(
        {
            "type": "scene",
            "sky": {"type": "constant"},
            "plate": {"type": "rectangle", "bsdf": {"type": "diffuse"}},
            "ball": {"type": "sphere", "center": [0, 0, 1.2], "radius": 0.5, "bsdf": MIRROR},
        }
    )
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 60, "line_budget": 6 * 32 * 32})
    integ.step(second, 2)
    assert dr.grad_enabled(params[BACK])
    assert not dr.grad_enabled(integ.solve.iteration.current)
