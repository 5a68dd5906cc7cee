"""Dr.Jit lanes against the host streams (lane j == create(name, seeds[j])),
eagerly and as the state of a symbolic ``dr.while_loop``; the point
functions against the host radical inverse; ``pcg32`` against Mitsuba's
own ``independent`` sampler."""

from __future__ import annotations

import os

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from si_mitsuba import generators as G
from si_mitsuba.generators._jit import backend

WIDTH, STEPS = 64, 100
UInt32, Float64 = backend().UInt32, backend().Float64


@dr.syntax
def sum_steps(L, n):
    """Sum of ``n`` (per lane) values drawn from ``L`` in a symbolic loop."""
    i = UInt32(0)  # steps taken
    acc = Float64(0)  # sum of the values drawn, in draw order
    while i < n:
        acc += L.next_float64()
        i += 1
    return acc


@pytest.fixture(scope="module")
def true_bytes(tmp_path_factory):
    f = tmp_path_factory.mktemp("tr") / "bytes.bin"
    f.write_bytes(os.urandom(4 * WIDTH * 2 * STEPS))
    return f


def setup(name, true_bytes):
    params = dict(path=true_bytes, segment=2 * STEPS) if name == "truerandom" else {}
    if name == "pcg32":
        seeds = [G.pcg32_seed(7, j) for j in range(WIDTH - 2)] + [0, 2**64 - 1]
    elif name == "truerandom":
        seeds = list(range(WIDTH))
    else:
        seeds = [0, 1, 2**32 - 1] + list(range(1000, 1000 + WIDTH - 3))
    return seeds, params


def host(name, seeds, params, n):
    return np.array([G.create(name, s, **params).uniform(n) for s in seeds])


@pytest.mark.parametrize("name", G.names())
def test_lanes_equal_host_streams(name, true_bytes):
    seeds, params = setup(name, true_bytes)
    L = G.lanes(name, seeds, block=37, **params)  # a block smaller than the run: refills on the way
    assert L.width == WIDTH
    got = []
    for _ in range(STEPS):
        if L.capacity == 0:
            L.refill()
        got.append(L.next_float64().numpy())
    np.testing.assert_array_equal(np.array(got).T, host(name, seeds, params, STEPS))


@pytest.mark.parametrize("name", G.names())
def test_lanes_in_symbolic_while_loop(name, true_bytes):
    """Lanes run different step counts (masking); sums equal the host sums in
    the same order, and the state written back continues the streams."""
    seeds, params = setup(name, true_bytes)
    steps = 30 + np.arange(WIDTH) % 17  # 30 .. 46 steps per lane
    L = G.lanes(name, seeds, block=64, **params)
    assert dr.flag(dr.JitFlag.SymbolicLoops)
    total = sum_steps(L, UInt32(steps)).numpy()
    ref_values = host(name, seeds, params, int(steps.max()) + 1)
    for j in range(WIDTH):
        assert total[j] == np.cumsum(ref_values[j, : steps[j]])[-1]
    if L.capacity == 0:
        L.refill()
    nxt = L.next_float64().numpy()
    np.testing.assert_array_equal(nxt, ref_values[np.arange(WIDTH), steps])


@pytest.mark.parametrize("name", ["rand", "drand48", "mt19937", "mother", "pcg32", "truerandom"])
def test_uint32_and_float32(name, true_bytes):
    seeds, params = setup(name, true_bytes)
    a = G.lanes(name, seeds, **params)
    b = G.lanes(name, seeds, **params)
    u = a.next_uint32().numpy()
    f32 = b.next_float32()
    assert type(f32) is mi.Float
    raw = np.array([G.create(name, s, **params).raw(1)[0] for s in seeds])
    if name == "drand48":
        raw = raw >> 16  # mrand48's 32 bits
    np.testing.assert_array_equal(u, raw.astype(np.uint32))
    values = host(name, seeds, params, 1)[:, 0]
    np.testing.assert_array_equal(f32.numpy(), np.minimum(values.astype(np.float32), np.float32(1 - 2**-24)))


def test_to_float32_clamps_below_one_only():
    m = backend()
    out = G.to_float32(m.Float64([0.5, 1 - 2**-30, 1.0, 0.0])).numpy()
    assert out.tolist() == [0.5, 1 - 2**-24, 1.0, 0.0]


def test_pcg32_equals_mitsuba_independent_sampler():
    for sampler_seed in (0, 5):
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(sampler_seed, WIDTH)
        ref = np.array([sampler.next_1d().numpy() for _ in range(40)]).T
        seeds = [G.pcg32_seed(sampler_seed, j) for j in range(WIDTH)]
        L = G.lanes("pcg32", seeds)
        got32 = np.array([L.next_float32().numpy() for _ in range(40)]).T
        np.testing.assert_array_equal(got32, ref)
        np.testing.assert_array_equal(host("pcg32", seeds, {}, 40), ref.astype(np.float64))


def test_point_functions_match_host():
    from si_mitsuba.generators.radical_inverse import PRIMES, halton_points, hammersley_points, radical_inverse

    m = backend()
    rng = np.random.default_rng(3)
    idx = np.concatenate([np.arange(1, 3000), rng.integers(0, 2**32, 3000), [2**32 - 1]]).astype(np.uint32)
    for base in (2, 3, 5, PRIMES[-1], 65521):
        np.testing.assert_array_equal(
            G.radical_inverse(base, m.UInt32(idx)).numpy(), radical_inverse(base, idx.astype(np.int64))
        )
    h = halton_points(1, 500, 4)
    for d in range(4):
        np.testing.assert_array_equal(G.halton_value(m.UInt32(np.arange(1, 501)), d).numpy(), h[:, d])
    hm = hammersley_points(0, 700, 3, 300)  # past m = 300: repeats
    for d in range(3):
        np.testing.assert_array_equal(G.hammersley_value(m.UInt32(np.arange(700)), d, 300).numpy(), hm[:, d])
    f32 = G.radical_inverse_f32(2, m.UInt32([2**32 - 1])).numpy()
    assert f32[0] == np.float32(1 - 2**-24)  # 1 - 2**-32 would round up to 1.0


def test_points_view_of_low_discrepancy_lanes():
    backend()
    L = G.lanes("halton", [0, 0, 0])
    p1, p2 = L.next_points(3), L.next_points(3)
    host = G.create("halton").points(2, 3)
    assert [v.numpy()[0] for v in p1] == host[0].tolist()
    assert [v.numpy()[2] for v in p2] == host[1].tolist()
    H = G.lanes("hammersley", [0], m=4)
    pts = [[v.numpy()[0] for v in H.next_points(2)] for _ in range(5)]
    assert pts == G.create("hammersley", m=4).points(5, 2).tolist()


def test_buffered_lanes_refuse_to_read_past_their_block():
    L = G.lanes("mt19937", [1, 2], block=5)
    assert L.capacity == 5
    for _ in range(5):
        L.next_float64()
    assert L.capacity == 0
    with pytest.raises(G.GeneratorError, match=r"'mt19937'.*block=5.*refill"):
        L.next_float64()
    L.refill()
    assert L.capacity == 5
    np.testing.assert_array_equal(L.next_float64().numpy(), [G.create("mt19937", s).uniform(6)[5] for s in (1, 2)])

    L = G.lanes("mt19937", [1, 2], block=5)
    dr.eval(sum_steps(L, UInt32(8)))  # 8 > block: clamped, reported afterwards
    with pytest.raises(G.GeneratorError, match="inside a symbolic loop"):
        L.capacity


def test_pi_powers_lanes_stop_at_max(monkeypatch):
    from si_mitsuba.generators import powers_of_pi as pp

    monkeypatch.setattr(pp, "MAX_LENGTH", 50)
    L = G.lanes("pi_powers", [0, 0], block=40)
    for _ in range(40):
        L.next_float64()
    L.refill()
    assert L.capacity == 10
    for _ in range(10):
        L.next_float64()
    L.refill()
    with pytest.raises(G.GeneratorError, match="exhausted"):
        L.next_float64()


def test_truerandom_lanes_from_the_os():
    L = G.lanes("truerandom", [0, 1, 2], block=10)
    v = np.array([L.next_float64().numpy() for _ in range(10)])
    assert v.shape == (10, 3) and v.min() >= 0.0 and v.max() < 1.0
    assert len(np.unique(v)) == 30  # 30 distinct 32-bit draws (collision odds ~1e-7)
    assert L.capacity == 0


def test_lanes_bad_arguments(true_bytes):
    with pytest.raises(G.GeneratorError, match="at least one seed"):
        G.lanes("rand", [])
    with pytest.raises(G.GeneratorError, match="seed"):
        G.lanes("rand", [1, -2])
    with pytest.raises(G.GeneratorError, match="seed"):
        G.lanes("pcg32", [2**64])
    with pytest.raises(G.GeneratorError, match="seeds must be a sequence"):
        G.lanes("rand", 5)
    with pytest.raises(G.GeneratorError, match="block"):
        G.lanes("mt19937", [1], block=0)
    with pytest.raises(G.GeneratorError, match="valid names"):
        G.lanes("xorshift", [1])
    with pytest.raises(G.GeneratorError, match="segment"):
        G.lanes("truerandom", [0, 1], path=true_bytes)
    with pytest.raises(G.GeneratorError, match="no raw integer output"):
        G.lanes("halton", [0]).next_uint32()
    with pytest.raises(G.GeneratorError, match="dim"):
        G.halton_value(mi.UInt32(1), 64)


def test_lanes_memory_is_checked_before_allocating(monkeypatch):
    from si_mitsuba.errors import ResourceError

    monkeypatch.setenv("SI_MITSUBA_MEMORY_LIMIT", "1M")
    with pytest.raises(ResourceError, match="block"):
        G.lanes("mt19937", np.arange(1000, dtype=np.uint64), block=4096)
    with pytest.raises(ResourceError, match="lanes"):
        G.lanes("rand", np.arange(10**6, dtype=np.uint64))
    assert G.lanes("rand", [1, 2]).width == 2
    assert G.lanes_nbytes("mt19937", 1000, 4096) > G.lanes_nbytes("mt19937", 1000, 64)


def test_registry_entries_name_every_piece():
    for name in G.names():
        s = G.spec(name)
        assert s.name == name and issubclass(s.lanes, G.Lanes) and s.sampler
        assert s.source.name == name
    assert G.spec("hammersley").params["m"] == G.HAMMERSLEY_M
    assert G.seeded_names() == [n for n in G.names() if not G.is_deterministic(n)]
    assert "halton" not in G.seeded_names() and "truerandom" in G.seeded_names()
