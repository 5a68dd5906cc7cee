"""The random-directions operator: its direction maps, the line walk through
all hits (edges, coincident and touching faces counted once), the factor
2 rho Phi / A on the analytic two-plate form factor, the environment, and
the values it takes from the sampler."""

from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba.transport.atlas.build import build_atlas
from si_mitsuba.transport.lines import bare_walk, bundle_sphere
from si_mitsuba.transport.operators.directions import (
    RandomDirections,
    axis_set,
    uniform_direction,
    uniform_rotation,
    values_per_step,
)

SCENES = Path(__file__).resolve().parents[1] / "scenes"

# Howell's catalogue C-11: two parallel, directly opposed unit squares at unit distance.
FORM_FACTOR_PLATES = 0.199825


def _np3(v):
    return np.stack([np.asarray(v[k], dtype=np.float64) for k in range(3)], axis=1)


def _sampler(seed=0):
    s = mi.load_dict({"type": "independent", "seed": seed})
    s.seed(0, 1)
    return s


# ------------------------------------------------------------ directions
def test_uniform_direction_accepts_exact_one_and_is_unit():
    u = mi.Point2f([0.0, 1.0, 1.0, 0.5], [0.0, 1.0, 0.0, 1.0])
    d = _np3(uniform_direction(u))
    assert np.all(np.isfinite(d))
    assert np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-6)


@pytest.mark.parametrize("count", [1, 2, 3, 4, 5, 6, 9])
def test_axis_set_is_unit_and_well_spread(count):
    a = axis_set(count)
    assert a.shape == (count, 3)
    assert np.allclose(np.linalg.norm(a, axis=1), 1)
    if count > 1:
        # No two axes closer than 30 degrees (as lines: |cos| < cos 30).
        c = np.abs(a @ a.T) - np.eye(count)
        assert c.max() < np.cos(np.radians(30))
    if count == 3:
        assert np.allclose(a @ a.T, np.eye(3))


def test_uniform_rotation_is_a_rotation_with_uniform_axes():
    rng = np.random.default_rng(5)
    n = 200_000
    u = mi.Point2f(rng.random(n), rng.random(n))
    m = uniform_rotation(u, mi.Float(rng.random(n)))
    rows = np.stack([_np3(m[i]) for i in range(3)], axis=1)  # (n, 3, 3)
    assert np.allclose(np.einsum("nij,nkj->nik", rows, rows), np.eye(3), atol=1e-5)
    assert np.allclose(np.linalg.det(rows), 1, atol=1e-5)
    # Every rotated axis is uniform on the sphere: mean 0, second moments I/3
    # (the standard error of each moment is below 0.0013 at this n).
    for k in range(3):
        z = rows[:, :, k]
        assert np.abs(z.mean(axis=0)).max() < 0.006
        assert np.abs(z.T @ z / n - np.eye(3) / 3).max() < 0.006


@pytest.mark.parametrize("directions,offset", [(1, "jitter"), (1, "fixed"), (3, "jitter"), (3, "fixed")])
def test_values_per_step_is_what_a_step_takes(directions, offset):
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    op = RandomDirections(scene, build_atlas(scene, 64), lines=4, directions=directions, offset=offset)
    a, b = _sampler(3), _sampler(3)
    op.draw(a)
    for _ in range(values_per_step(directions, offset)):
        b.next_1d()
    assert float(a.next_1d()[0]) == float(b.next_1d()[0])
    assert op.values_per_step == values_per_step(directions, offset)


@pytest.mark.parametrize("directions, offset", [(1, "jitter"), (6, "jitter"), (6, "fixed")])
def test_a_draw_is_one_kernel_of_the_samplers_own_values(directions, offset):
    # The directions and the offset, computed with the sampler's next state in one kernel per width
    # (one lane; with D > 1 the D directions apart), are the maps of the sampler's values (bit for
    # bit); the next step's draw takes the values after them.
    import drjit as dr

    scene = mi.load_file(str(SCENES / "cornell_box.xml"))
    op = RandomDirections(scene, build_atlas(scene, 64), 8, directions, offset)
    sampler, twin = _sampler(3), _sampler(3)
    for _ in range(2):
        u = mi.Point2f(twin.next_2d())
        u3 = mi.Float(twin.next_1d()) if directions > 1 else None
        jitter = mi.Point2f(twin.next_2d()) if offset == "jitter" else mi.Point2f(0.5, 0.5)
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        try:
            dirs, drawn_jitter = op.draw(sampler)
            kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
        assert sorted(k["size"] for k in kernels) == sorted({1, directions})
        expected = uniform_direction(u) if directions == 1 else uniform_rotation(u, u3) @ op.axes
        assert np.array_equal(_np3(dirs), _np3(mi.Vector3f(expected)))
        assert np.array_equal(np.asarray(drawn_jitter.x), np.asarray(jitter.x))
        assert np.array_equal(np.asarray(drawn_jitter.y), np.asarray(jitter.y))
        sampler.advance()
        twin.advance()


def test_bad_operator_arguments():
    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    atlas = build_atlas(scene, 64)
    with pytest.raises(ValueError, match="lines"):
        RandomDirections(scene, atlas, lines=0)
    with pytest.raises(ValueError, match="directions"):
        RandomDirections(scene, atlas, directions=0)
    with pytest.raises(ValueError, match="offset"):
        RandomDirections(scene, atlas, offset="random")


# ------------------------------------------------------------ line walk
def _walk(scene, points, w):
    """Hit counts of lines along ``w`` through the given points."""
    w = np.asarray(w, dtype=np.float64)
    w = w / np.linalg.norm(w)
    o = np.asarray(points, dtype=np.float64) - 10 * w
    origin = mi.Point3f(*[o[:, k].astype(np.float32) for k in range(3)])
    d = mi.Vector3f(*[np.full(len(o), w[k], dtype=np.float32) for k in range(3)])
    _, _, eps = bundle_sphere(scene)
    return np.asarray(bare_walk(scene, origin, d, mi.Bool(True), eps))


def _cube(**transform):
    return {"type": "cube", "to_world": mi.ScalarTransform4f().translate(transform.get("at", [0, 0, 0]))}


def test_lines_through_edges_and_vertices_hit_a_closed_cube_twice():
    scene = mi.load_dict({"type": "scene", "box": _cube()})
    w = [0.3, 0.2, 1.0]
    points = [
        [0, 0, 1],  # the top face's diagonal (shared edge of its two triangles)
        [0.25, 0.25, 1],  # the same diagonal off centre
        [1, 0, 1],  # the edge of the top and the x = 1 face
        [1, 1, 1],  # a vertex shared by three faces
        [-1, -1, -1],  # the opposite vertex: the line enters there
        [0, -1, 0.3],
    ]  # the y = -1 face's diagonal
    counts = _walk(scene, points, w)
    assert counts.tolist() == [2, 2, 2, 2, 2, 2]


def test_coincident_faces_count_once_and_close_faces_twice():
    rect = lambda z, flip=False: {
        "type": "rectangle",
        "flip_normals": flip,
        "to_world": mi.ScalarTransform4f().translate([0, 0, z]),
    }
    points = [[0.1, 0.2, 0], [-0.5, 0.4, 0], [0, 0, 0]]
    coincident = mi.load_dict({"type": "scene", "a": rect(0), "b": rect(0, flip=True), "c": rect(0)})
    assert _walk(coincident, points, [0.2, -0.1, 1]).tolist() == [1, 1, 1]
    # A gap of 1e-3 (40 times the merge distance of this scene) is resolved.
    gap = mi.load_dict({"type": "scene", "a": rect(0), "b": rect(1e-3)})
    assert _walk(gap, points, [0.2, -0.1, 1]).tolist() == [2, 2, 2]


def test_touching_cubes_share_one_hit():
    scene = mi.load_dict({"type": "scene", "a": _cube(), "b": _cube(at=[0, 0, 2])})
    # Lines that cross the shared face z = 1 inside both cubes: in, the
    # shared face once, out.
    counts = _walk(scene, [[0.1, 0.1, 1], [-0.3, 0.5, 1], [0, 0, 1]], [0.1, 0.15, 1])
    assert counts.tolist() == [3, 3, 3]


# ------------------------------------------------------------ transport and factor
def _receiver_radiance(integrator_props, steps, rho=0.5):
    scene = mi.load_file(str(SCENES / "two_plates.xml"), rho=str(rho))
    integ = mi.load_dict({"type": "stochastic_iteration", **integrator_props})
    integ.step(scene, steps)
    L, A = integ.patch_radiance(), integ.patch_areas()
    shape = integ.atlas.patch_shape()
    names = [s.id() for s in scene.shapes()]
    recv = shape == names.index("receiver")
    return float(np.sum(L[recv, 0] * A[recv]) / np.sum(A[recv])), L, shape, names


def test_two_plate_form_factor_within_two_percent():
    # The receiver (rho = 0.5) sees the unit-radiance source only:
    # L_receiver = rho * F exactly, after any number of steps, in the mean.
    L_recv, L, shape, names = _receiver_radiance({"directions": 16, "lines": 64}, 400)
    assert L_recv / 0.5 == pytest.approx(FORM_FACTOR_PLATES, rel=0.02)
    # The black source keeps its emission exactly.
    assert np.allclose(L[shape == names.index("source")], 1.0)


def test_jittered_coarse_grid_is_unbiased():
    # Eight lines across: the grid is as coarse as the plates; with the
    # jittered offset the form factor still comes out right on average.
    L_recv, *_ = _receiver_radiance({"directions": 16, "lines": 8, "offset": "jitter"}, 1500)
    assert L_recv / 0.5 == pytest.approx(FORM_FACTOR_PLATES, rel=0.03)


def test_environment_is_gathered_on_both_sides():
    # A twosided plate under a constant environment of radiance 2 sees it
    # over each full hemisphere: L = rho * 2 on both sides, exactly in the mean.
    scene = mi.load_dict(
        {
            "type": "scene",
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": 2.0}},
            "plate": {
                "type": "rectangle",
                "bsdf": {
                    "type": "twosided",
                    "material": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.25}},
                },
            },
        }
    )
    integ = mi.load_dict({"type": "stochastic_iteration", "directions": 16, "lines": 16})
    integ.step(scene, 300)
    L, A = integ.patch_radiance(), integ.patch_areas()
    rec = integ.atlas.shapes[0]
    assert rec.layers == ("front", "back")
    for first in (rec.first, rec.first + rec.count):
        side = slice(first, first + rec.count)
        mean = np.sum(L[side, 0] * A[side]) / np.sum(A[side])
        assert mean == pytest.approx(0.5, rel=0.01)


def _bundle_hit_histogram(scene, steps=2, lines=512):
    """Hit counts of every line of ``steps`` default bundles (3 directions)."""
    op = RandomDirections(scene, build_atlas(scene, 64), lines=lines, directions=3)
    s = _sampler(0)
    hist = np.zeros(16, dtype=np.int64)
    for _ in range(steps):
        o, w, active = op.bundle(*op.draw(s))
        s.advance()
        counts = np.asarray(op.hit_counts(o, w, active))[np.asarray(active)]
        hist += np.bincount(counts, minlength=16)[:16]
    return hist


@pytest.mark.filterwarnings("ignore:build_atlas")
def test_bundles_count_coincident_and_touching_faces_once():
    # 1.5 million lines at random directions and offsets. Measured with a
    # merge distance of a few float32 ulps instead (4e-6 here): about 100
    # lines counted coincident faces twice and 100 touching faces twice.
    tilt = mi.ScalarTransform4f().translate([0.3, 0.2, 0]).rotate([1, 1, 0], 30)
    rect = lambda flip: {"type": "rectangle", "flip_normals": flip, "to_world": tilt}
    hist = _bundle_hit_histogram(mi.load_dict({"type": "scene", "a": rect(False), "b": rect(True), "c": rect(False)}))
    assert hist[1] > 100_000 and hist[2:].sum() == 0

    turn = mi.ScalarTransform4f().rotate([1, 2, 0], 20)
    cubes = {
        "type": "scene",
        "a": {"type": "cube", "to_world": turn},
        "b": {"type": "cube", "to_world": turn.translate([0, 0, 2])},
    }
    hist = _bundle_hit_histogram(mi.load_dict(cubes))
    assert hist[3] > 50_000 and hist[4:].sum() == 0
    # A line may clip a corner by less than the merge distance (one hit) or
    # slip through a crack between triangles: rare.
    assert hist[1] < 1e-4 * hist[1:].sum()


def test_environment_map_is_gathered_from_the_right_direction(tmp_path):
    # An environment map bright (1) above the horizon and black below (Mitsuba's
    # envmap: +y up, row 0 at the zenith). A plate facing up sees the bright
    # hemisphere: L = rho; one facing down sees black: L = 0, up to the
    # bilinear band at the horizon (64 rows: under 0.5 % of rho either way).
    rows = np.zeros((64, 128, 3), dtype=np.float32)
    rows[:32] = 1.0
    env_file = tmp_path / "half.exr"
    mi.Bitmap(rows).write(str(env_file))
    T = mi.ScalarTransform4f
    diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}
    scene = mi.load_dict(
        {
            "type": "scene",
            "env": {"type": "envmap", "filename": str(env_file)},
            "up": {"type": "rectangle", "to_world": T().translate([-2, 0, 0]).rotate([1, 0, 0], -90), "bsdf": diffuse},
            "down": {"type": "rectangle", "to_world": T().translate([2, 0, 0]).rotate([1, 0, 0], 90), "bsdf": diffuse},
        },
        optimize=False,
    )
    integ = mi.load_dict({"type": "stochastic_iteration", "directions": 16, "lines": 32})
    integ.step(scene, 300)
    L, A = integ.patch_radiance()[:, 0], integ.patch_areas()
    shape = integ.atlas.patch_shape()
    names = [s.id() for s in scene.shapes()]
    mean = {n: np.sum((L * A)[shape == names.index(n)]) / np.sum(A[shape == names.index(n)]) for n in ("up", "down")}
    assert mean["up"] == pytest.approx(0.5, rel=0.02)
    assert mean["down"] < 0.005


# ------------------------------------------------------------ the pace rule (issue 15)
def test_the_pace_rule_follows_the_patch_edge_and_fills_the_budget():
    from si_mitsuba.transport.operators.directions import (
        DEFAULT_LINE_BUDGET,
        LINES_MAX,
        LINES_MIN,
        LINES_PER_EDGE,
        pace,
    )

    assert (LINES_PER_EDGE, LINES_MIN, LINES_MAX, DEFAULT_LINE_BUDGET) == (1.0, 48, 1024, 6 * 256**2)
    # lines = ceil(d / h) in [48, 1024]; directions = round(budget / lines^2), at least 1.
    assert pace(0.0744, 3.47) == (48, 171)  # Cornell box, ~4600 patches: d/h = 46.6, clamped
    assert pace(0.0372, 3.47) == (94, 45)  # the patch edge halved (~18000 patches)
    assert pace(0.01, 1.0, 10**6) == (100, 100)
    assert pace(0.02, 4.0, 1 << 22) == (200, 105)
    assert pace(0.01, 4.0, 1 << 22) == (400, 26)  # edge halved: lines doubled, directions / 4
    assert pace(1e-9, 1.0, 10**7) == (1024, 10)  # the upper clamp
    assert pace(1.0, 30.0, 1000) == (48, 1)  # a bundle beyond the budget: one direction
    # No patches (edge 0, or not a number): the smallest bundle.
    assert pace(0.0, 1.0, 10**6) == (48, 434) and pace(float("nan"), 1.0, 10**6) == (48, 434)


def test_explicit_lines_and_directions_override_the_rule():
    from si_mitsuba.transport.operators.directions import pace

    assert pace(0.0744, 3.47, 393216, lines=256) == (256, 6)  # pinned lines: the default 6 directions
    assert pace(0.0744, 3.47, 393216, lines=64) == (64, 6)
    assert pace(0.0372, 3.47, 393216, directions=3) == (94, 3)  # pinned directions: the rule's lines
    assert pace(0.0744, 3.47, 393216, lines=256, directions=1) == (256, 1)
    with pytest.raises(ValueError, match="parameter lines"):
        pace(0.1, 1.0, 1000, lines=0)
    with pytest.raises(ValueError, match="parameter directions"):
        pace(0.1, 1.0, 1000, directions=0)
    with pytest.raises(ValueError, match="line_budget"):
        pace(0.1, 1.0, 0)


def test_typical_patch_edge_is_the_root_of_the_median_area():
    from si_mitsuba.transport.operators.directions import typical_patch_edge

    assert typical_patch_edge([4.0, 1.0, 0.0, 9.0]) == 2.0  # the zero area left out: median 4
    assert typical_patch_edge([1.0, 4.0, 9.0]) == 2.0
    assert typical_patch_edge([]) == 0.0 and typical_patch_edge([0.0]) == 0.0


def test_the_integrator_casts_what_the_rule_picks_for_its_atlas():
    from si_mitsuba.transport.operators.directions import pace, typical_patch_edge

    scene = mi.load_file(str(SCENES / "two_plates.xml"))
    integ = mi.load_dict({"type": "stochastic_iteration", "patches": 256, "line_budget": 20000})
    assert integ.pace is None
    integ.prepare(scene)
    op = integ.operator
    want = pace(typical_patch_edge(integ.patch_areas()), 2 * bundle_sphere(scene)[1], 20000)
    assert (op.lines, op.directions) == want and integ.pace == {"lines": want[0], "directions": want[1]}
    assert op.lines_per_step == want[0] ** 2 * want[1]
    assert integ.settings.lines is None and integ.settings.directions is None
    assert f"pace={want[0]}^2 x {want[1]}" in str(integ)
    fixed = mi.load_dict({"type": "stochastic_iteration", "patches": 256, "lines": 24, "line_budget": 20000})
    fixed.prepare(scene)
    assert fixed.pace == {"lines": 24, "directions": 6}


def test_a_merged_mesh_is_inside_the_bundles_sphere():
    # Rectangles that share a BSDF are merged by Mitsuba's optimised load into one mesh, and
    # Mitsuba 3.9's scene box then held only the other shapes: the bundles covered the light
    # and missed most of the floor, which came out 24 % dark against the same floor made of
    # shapes that are not merged (and against the dense form-factor solve). The extent joins
    # every shape's box.
    T = mi.ScalarTransform4f

    def floor_and_lamp(merged: bool):
        halves = {
            f"half{k}": {
                "type": "rectangle",
                "bsdf": {"type": "ref", "id": "white" if merged or k == 0 else "white2"},
                "to_world": T().translate([2.5 * (2 * k - 1), 0, 0])
                @ T().rotate([1, 0, 0], -90)
                @ T().scale([2.5, 3, 1]),
            }
            for k in range(2)
        }
        return mi.load_dict(
            {
                "type": "scene",
                "white": {"type": "diffuse", "id": "white", "reflectance": {"type": "rgb", "value": 1.0}},
                "white2": {"type": "diffuse", "id": "white2", "reflectance": {"type": "rgb", "value": 0.99999}},
                **halves,
                "lamp": {
                    "type": "rectangle",
                    "to_world": T().translate([0, 2, 0]) @ T().rotate([1, 0, 0], 110) @ T().scale([2, 2, 1]),
                    "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.999}},
                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
                },
            }
        )

    means = {}
    for merged in (True, False):
        scene = floor_and_lamp(merged)
        assert any(s.is_mesh() and s.id() == "" for s in scene.shapes()) == merged  # Mitsuba merged the halves
        integ = mi.load_dict({"type": "stochastic_iteration", "patches": 1024, "sampler": {"type": "pcg32", "seed": 1}})
        integ.step(scene, 100)
        L, A = integ.patch_radiance()[:, 0], integ.patch_areas()
        floor = np.ones(integ.atlas.count, bool)
        for rec in integ.atlas.shapes:
            if rec.name == "lamp":
                floor[rec.first : rec.first + rec.total] = False
        means[merged] = float(A[floor] @ L[floor] / A[floor].sum())
        lo, hi = integ.atlas.extent.lo, integ.atlas.extent.hi
        assert lo[0] <= -5 and hi[0] >= 5 and lo[2] <= -3 and hi[2] >= 3  # the whole floor
    assert means[True] == pytest.approx(means[False], rel=0.02)
