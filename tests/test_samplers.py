"""The generator samplers (plugins/samplers.py) against the host streams of
si_mitsuba.generators value for value, and inside Mitsuba's own integrators
against Mitsuba's ``independent`` sampler: bitwise for ``pcg32`` (seed 0 is
``independent`` seeded 0), within noise for the others (the noise of the
image mean measured from independent seeds of ``independent``)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba import generators as G
from si_mitsuba.plugins import samplers as S

SEEDED = [n for n in G.names() if not G.is_deterministic(n) and n != "truerandom"]
ONE_BELOW = np.float32(1.0 - 2.0**-24)


def as_float32(v64) -> np.ndarray:
    """The documented float32 of a stream value: nearest, never rounded up to 1 from below."""
    v64 = np.asarray(v64, dtype=np.float64)
    f = v64.astype(np.float32)
    return np.where((v64 < 1.0) & (f == 1.0), ONE_BELOW, f)


def draw(sampler, n1: int, n2: int = 0) -> np.ndarray:
    """``n1`` next_1d then ``n2`` next_2d values of every lane, shape (W, n1 + 2 n2)."""
    cols = [np.array(sampler.next_1d()) for _ in range(n1)]
    for _ in range(n2):
        p = sampler.next_2d()
        cols += [np.array(p.x), np.array(p.y)]
    return np.stack(cols, axis=1)


def seeded(name, s, W, **params):
    smp = mi.load_dict({"type": name, **params})
    smp.seed(s, W)
    return smp


def causes(e):
    while e is not None:
        yield e
        e = e.__cause__ or e.__context__


def sampler_error(excinfo) -> S.SamplerError:
    found = [c for c in causes(excinfo.value) if isinstance(c, S.SamplerError)]
    assert found, f"no SamplerError in {excinfo.value!r}"
    return found[0]


@pytest.fixture()
def random_file(tmp_path):
    path = tmp_path / "quantum.bin"
    path.write_bytes(np.random.default_rng(7).bytes(4 * 4096))
    return path


# ------------------------------------------------------------ loading
@pytest.mark.parametrize("name", G.names())
def test_loads_from_xml_and_dict(name):
    xml = (
        f'<sampler version="3.0.0" type="{name}"><integer name="seed" value="3"/>'
        f'<integer name="sample_count" value="5"/></sampler>'
    )
    for smp in (mi.load_string(xml), mi.load_dict({"type": name, "seed": 3, "sample_count": 5})):
        assert isinstance(smp, S.SAMPLERS[name]) and smp.generator == name
        assert smp.sample_count() == 5 and smp.base_seed == 3
    assert mi.load_dict({"type": name}).base_seed == 0  # Mitsuba's default seed


# ------------------------------------------------------------ values per lane
@pytest.mark.parametrize("name", SEEDED)
def test_lanes_draw_the_host_streams(name):
    seed, s, W = 3, 2, 8
    got = draw(seeded(name, s, W, seed=seed), 5, 2)
    want = np.stack([as_float32(G.create(name, seed + s * W + j).uniform(9)) for j in range(W)])
    np.testing.assert_array_equal(got, want)


def test_truerandom_file_lanes_read_their_segments(random_file):
    seed, s, W, block = 1, 1, 4, 16
    got = draw(seeded("truerandom", s, W, seed=seed, path=str(random_file), block=block), 3, 1)
    raw = np.frombuffer(random_file.read_bytes(), dtype="<u4")
    want = np.stack([raw[(seed + s * W + j) * block :][:5] * 2.0**-32 for j in range(W)])
    np.testing.assert_array_equal(got, as_float32(want))


def test_truerandom_os_lanes_differ():
    v = draw(seeded("truerandom", 0, 1024), 2)
    assert len(np.unique(v)) > 2000 and 0.0 <= v.min() and v.max() < 1.0


def test_rand_keeps_its_exact_0_and_1():
    # rand()/32767 reaches 1.0 (not rounded below 1: it is the generator's own value)
    W = 40000
    v = np.array(seeded("rand", 0, W).next_1d())
    host = np.array([G.create("rand", j).uniform(1)[0] for j in range(0, W, 997)])
    np.testing.assert_array_equal(v[::997], as_float32(host))
    assert v.max() == 1.0 and v.min() == 0.0


@pytest.mark.parametrize("name, m", [("halton", None), ("hammersley", 10000), ("hammersley", 7)])
def test_points_walk_their_coordinates(name, m):
    seed, s, W, dims = 5, 3, 4, 6
    params = {} if m is None else {"m": m}
    smp = seeded(name, s, W, seed=seed, **params)
    host = G.create(name, **params).points(seed + (s + 2) * W + W, dims)  # row p: point number p
    for k in range(3):  # advance(): the next W points
        got = draw(smp, 2, 2)
        p = seed + (s + k) * W + np.arange(W)
        np.testing.assert_array_equal(got, as_float32(host[p]))
        smp.advance()


def test_one_lane_step_m_uses_point_m():
    smp = seeded("halton", 0, 1)
    host = G.create("halton").points(12, 3)
    for m in range(12):
        np.testing.assert_array_equal(draw(smp, 3)[0], as_float32(host[m]))
        smp.advance()


def test_pi_powers_lanes_read_their_blocks():
    seed, s, W, block = 2, 1, 4, 8
    smp = seeded("pi_powers", s, W, seed=seed, block=block)
    values = G.pi_powers((seed + (s + 2) * W) * block)
    for k in range(2):
        got = draw(smp, 4, 2)
        p = seed + (s + k) * W + np.arange(W)
        want = np.stack([values[q * block : q * block + 8] for q in p])
        np.testing.assert_array_equal(got, as_float32(want))
        smp.advance()


@pytest.mark.parametrize("name", ["mother", "mt19937"])
def test_advance_continues_a_seeded_stream(name):
    smp = seeded(name, 0, 4)
    first = draw(smp, 3)
    smp.advance()
    smp.schedule_state()
    after = draw(smp, 3)
    want = np.stack([as_float32(G.create(name, j).uniform(6)) for j in range(4)])
    np.testing.assert_array_equal(np.concatenate([first, after], axis=1), want)


def test_one_lane_stream_continues_across_refills():
    # a one-lane consumer stepping with advance() (the integrator's use): 600 values
    # through blocks of 64, refilled where the stream stands
    smp = seeded("mt19937", 0, 1, seed=11, block=64)
    got = []
    for _ in range(300):
        p = smp.next_2d()
        dr.eval(p)
        got += [p.x[0], p.y[0]]
        smp.advance()
    np.testing.assert_array_equal(np.array(got, dtype=np.float32), as_float32(G.create("mt19937", 11).uniform(600)))


@pytest.mark.parametrize("name", ["rand", "pcg32", "mt19937", "halton", "pi_powers"])
def test_masked_draws_leave_lanes_where_they_were(name):
    W = 6
    smp = seeded(name, 0, W, block=8) if name in ("mt19937", "pi_powers") else seeded(name, 0, W)
    ref = seeded(name, 0, W, block=8) if name in ("mt19937", "pi_powers") else seeded(name, 0, W)
    mask = mi.Bool([True, False, True, False, False, True])
    a = np.array(smp.next_1d(mask))
    b = np.array(smp.next_1d())
    r1, r2 = np.array(ref.next_1d()), np.array(ref.next_1d())
    on = np.array(mask)
    np.testing.assert_array_equal(a[on], r1[on])
    np.testing.assert_array_equal(b[on], r2[on])  # active lanes moved on
    np.testing.assert_array_equal(b[~on], r1[~on])  # the others did not


# ------------------------------------------------------------ loops, clone, fork
def loop_draws(sampler, W, trips):
    """Lane j draws trips[j] values inside a symbolic loop with the sampler in
    its state (as Mitsuba's integrators hold it); returns the last value."""

    def body(sampler, i, last):
        return sampler, i + 1, sampler.next_1d()

    _, _, last = dr.while_loop(
        state=(sampler, mi.UInt32(0), mi.Float(0)), cond=lambda sampler, i, last: i < trips, body=body
    )
    return last


@pytest.mark.parametrize("name", ["rand", "mother", "mt19937", "halton", "pi_powers"])
def test_symbolic_loop_carries_the_sampler(name):
    W = 6
    params = {"block": 8} if name in ("mt19937", "pi_powers") else {}
    smp = seeded(name, 1, W, **params)
    trips = np.arange(W) % 3 + 1
    last = np.array(loop_draws(smp, W, mi.UInt32(trips)))
    after = np.array(smp.next_1d())  # eager, after the loop
    ref = draw(seeded(name, 1, W, **params), 4)
    np.testing.assert_array_equal(last, ref[np.arange(W), trips - 1])
    np.testing.assert_array_equal(after, ref[np.arange(W), trips])


@pytest.mark.parametrize("name", ["drand48", "mt19937", "hammersley", "pi_powers"])
def test_clone_continues_and_fork_starts_afresh(name):
    params = {"block": 16} if name in ("mt19937", "pi_powers") else {}
    smp = seeded(name, 2, 4, seed=7, sample_count=3, **params)
    draw(smp, 3)
    twin = smp.clone()
    assert type(twin) is type(smp) and twin.sample_count() == 3 and twin.wavefront_size() == 4
    np.testing.assert_array_equal(draw(twin, 2, 1), draw(smp, 2, 1))  # same state, copied
    twin_more = draw(twin, 1)
    np.testing.assert_array_equal(draw(smp, 1), twin_more)  # drawing one left the other alone
    child = smp.fork()
    assert type(child) is type(smp) and child.sample_count() == 3 and child.base_seed == 7
    with pytest.raises(S.SamplerError, match="not seeded"):
        child.next_1d()
    child.seed(2, 4)
    np.testing.assert_array_equal(draw(child, 3), draw(seeded(name, 2, 4, seed=7, **params), 3))


# ------------------------------------------------------------ limits
@pytest.mark.parametrize(
    "name, limit, params",
    [("mt19937", 4, {"block": 4}), ("pi_powers", 3, {"block": 3}), ("halton", 64, {}), ("hammersley", 65, {})],
)
def test_eager_draw_past_the_limit_raises(name, limit, params):
    smp = seeded(name, 0, 3, **params)
    draw(smp, limit)
    with pytest.raises(S.SamplerError, match=name) as e:
        smp.next_1d()
    assert str(limit) in str(e.value) and ("block" in str(e.value) or "max_depth" in str(e.value))


@pytest.mark.parametrize("name, params", [("mt19937", {"block": 2}), ("halton", {})])
def test_loop_past_the_limit_raises_at_the_next_seed(name, params):
    W = 6
    smp = seeded(name, 0, W, **params)

    def many(sampler):
        trips = dr.full(mi.UInt32, 70, W)
        return loop_draws(sampler, W, trips)

    assert np.all(np.isfinite(np.array(many(smp))))  # no error inside the loop
    with pytest.raises(S.SamplerError, match="70"):
        smp.check()
    smp2 = seeded(name, 0, W, **params)
    many(smp2)
    with pytest.raises(S.SamplerError, match=name):
        smp2.seed(1, W)  # the deferred error comes first
    smp2.seed(1, W)  # and only once: the sampler works again
    draw(smp2, 1)


# ------------------------------------------------------------ bad parameters
@pytest.mark.parametrize(
    "xml, words",
    [
        ('<integer name="seed" value="-3"/>', ["seed", "out of bounds"]),
        ('<string name="seed" value="x"/>', ["seed", "wrong type"]),
        ('<integer name="sede" value="3"/>', ["unreferenced", "sede"]),
        ('<integer name="sample_count" value="0"/>', ["sample_count must be at least 1"]),
    ],
)
def test_bad_common_parameters(xml, words):
    with pytest.raises(Exception) as e:
        mi.load_string(f'<sampler version="3.0.0" type="mother">{xml}</sampler>')
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize(
    "name, params, words",
    [
        ("mt19937", {"block": 0}, ["block", ">= 1"]),
        ("pi_powers", {"block": "x"}, ["block", "integer"]),
        ("hammersley", {"m": 0}, ["m", ">= 1"]),
        ("truerandom", {"path": 3}, ["path", "string"]),
        ("truerandom", {"path": "/no/such/file.bin"}, ["path", "no such file"]),
        ("rand", {"block": 8}, ["unreferenced", "block"]),
    ],
)
def test_bad_generator_parameters(name, params, words):
    with pytest.raises(Exception) as e:
        seeded(name, 0, 4, **params)
    for w in words:
        assert w in str(e.value)


def test_too_short_truerandom_file(tmp_path):
    path = tmp_path / "short.bin"
    path.write_bytes(bytes(4 * 30))  # 30 values; 4 lanes of block 8 need 32
    with pytest.raises(S.SamplerError, match="too short") as e:
        seeded("truerandom", 0, 4, path=str(path), block=8)
    assert "short.bin" in str(e.value)


def test_seeds_past_the_generator_range():
    smp = seeded("rand", 0, 2, seed=2**32 - 3)
    with pytest.raises(S.SamplerError, match="seed") as e:
        smp.seed(1, 2)  # lane seeds 2**32 - 1 and 2**32
    assert "4294967296" in str(e.value)
    with pytest.raises(S.SamplerError, match="not seeded"):
        smp.next_1d()  # nothing left half-seeded
    seeded("pcg32", 1, 2, seed=2**32 - 3)  # 64-bit seeds
    with pytest.raises(S.SamplerError, match="PI_POWERS_MAX"):
        seeded("pi_powers", 0, G.PI_POWERS_MAX // 64 + 1)
    with pytest.raises(S.SamplerError, match="one value"):
        seeded("mother", mi.UInt32([1, 2]), 4)


# ------------------------------------------------------------ inside Mitsuba's integrators
MAX_DEPTH = 8  # path uses 2 + 6 * 8 = 50 values: within every sampler's limits
NOISE_SEEDS = 8
TOLERANCE = 5.0  # sigmas of the difference of two image means


def cornell(sampler: dict, res=64, spp=4, integrator="path", **extra):
    sc = mi.cornell_box()
    sc["sensor"]["film"].update(width=res, height=res, rfilter={"type": "box"})
    sc["sensor"]["sampler"] = {"sample_count": spp, **sampler}
    sc["integrator"] = {"type": integrator, "max_depth": MAX_DEPTH, **extra}
    return mi.load_dict(sc)


def image_mean(scene, seed=0) -> float:
    return float(np.mean(np.array(mi.render(scene, seed=seed), dtype=np.float64)))


@pytest.fixture(scope="module")
def reference():
    """Means of 64x64, 4 spp renders with ``independent``: their mean and the
    noise of one render's mean (sample standard deviation over seeds)."""
    scene = cornell({"type": "independent"})
    means = np.array([image_mean(scene, seed) for seed in range(NOISE_SEEDS)])
    return means.mean(), means.std(ddof=1)


def within_noise(mean, reference):
    ref_mean, sigma = reference
    z = (mean - ref_mean) / (sigma * np.sqrt(1 + 1 / NOISE_SEEDS))
    assert abs(z) < TOLERANCE, f"image mean {mean} is {z:.1f} sigma from independent's {ref_mean}"


@pytest.mark.parametrize("name", [n for n in G.names() if n not in ("pcg32", "pi_powers")])
def test_path_image_mean_within_noise_of_independent(name, reference):
    within_noise(image_mean(cornell({"type": name})), reference)


def test_pcg32_is_independent_bitwise():
    # volpath masks most of its draws: masked-off lanes must not move, as in independent
    for integrator in ("path", "prb", "volpath"):
        a = np.array(mi.render(cornell({"type": "pcg32"}, res=32, integrator=integrator)))
        b = np.array(mi.render(cornell({"type": "independent"}, res=32, integrator=integrator)))
        np.testing.assert_array_equal(a, b)


def test_multi_pass_render_refills_blocks(reference):
    # 4 passes of one sample: each lane draws up to 4 x 50 values, its block holds 64
    scene = cornell({"type": "mt19937", "block": 64}, samples_per_pass=1)
    within_noise(image_mean(scene), reference)
    sensor = scene.sensors()[0]
    scene.integrator().render(scene, sensor, seed=1)  # Mitsuba advances after each of the 4 passes
    assert sensor.sampler()._advances == 4 and sensor.sampler().wavefront_size() == 64 * 64
    a = np.array(mi.render(cornell({"type": "pcg32"}, res=16, samples_per_pass=1)))
    b = np.array(mi.render(cornell({"type": "independent"}, res=16, samples_per_pass=1)))
    np.testing.assert_array_equal(a, b)  # streams continue across passes, as independent's


FURNACE = """<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="{max_depth}"/></integrator>
    <sensor type="perspective">
        <film type="hdrfilm"><integer name="width" value="{res}"/><integer name="height" value="{res}"/>
            <rfilter type="box"/></film>
        <sampler type="{name}"><integer name="seed" value="3"/><integer name="sample_count" value="{spp}"/></sampler>
    </sensor>
    <shape type="sphere"><boolean name="flip_normals" value="true"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="{albedo}"/></bsdf>
        <emitter type="area"><rgb name="radiance" value="1"/></emitter>
    </shape>
</scene>"""


@pytest.mark.parametrize("name", G.names())
def test_closed_furnace_in_xml_gives_the_exact_radiance(name):
    # inside a closed sphere of emission 1 and albedo a, path tracing to max_depth d
    # sees sum_{k<d} a^k everywhere; the sampler sits in the XML sensor
    res, spp = (8, 2) if name == "pi_powers" else (16, 4)
    a, d = 0.5, MAX_DEPTH
    exact = sum(a**k for k in range(d))

    def furnace(sampler):
        return mi.load_string(FURNACE.format(name=sampler, res=res, spp=spp, albedo=a, max_depth=d))

    ref = furnace("independent")
    sigma = np.std([image_mean(ref, seed) for seed in range(NOISE_SEEDS)], ddof=1)
    mean = image_mean(furnace(name))
    assert abs(mean - exact) < TOLERANCE * sigma, f"{name}: {mean} vs exact {exact} (sigma {sigma})"


def test_pi_powers_in_path_on_a_small_image():
    # W = 8 x 8 x 2 = 128 lanes of 64 values: 8192 values of the exact stream
    means = [image_mean(cornell({"type": "independent"}, res=8, spp=2), seed) for seed in range(NOISE_SEEDS)]
    mean = image_mean(cornell({"type": "pi_powers"}, res=8, spp=2))
    within_noise(mean, (np.mean(means), np.std(means, ddof=1)))


@pytest.mark.parametrize("integrator", ["path", "prb"])
def test_render_past_the_block_raises(integrator):
    scene = cornell({"type": "mt19937", "block": 8}, res=16, spp=1, integrator=integrator)
    with pytest.raises(Exception) as e:
        mi.render(scene)
    err = sampler_error(e)
    assert "block of 8" in str(err) and "mt19937" in str(err)
    scene2 = cornell({"type": "mt19937", "block": 64}, res=16, spp=1, integrator=integrator)
    assert np.isfinite(image_mean(scene2))
