"""State and advance in the manner of numpy's bit generators: host streams
(``state`` round trips, ``advance(n)`` equal to drawing ``n`` values), Dr.Jit
lanes, and every sampler plugin (``sampler.state`` restores the position
exactly, for the 1-lane transport use and for a wavefront; a foreign state
is refused, naming what differs)."""

from __future__ import annotations

import json

import mitsuba as mi
import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, plugins)
from si_mitsuba import generators as G

REPRODUCIBLE = [n for n in G.names() if n != "truerandom"]
BLOCKED = {"mt19937": {"block": 4}, "pi_powers": {"block": 4}}  # small blocks: refills happen


@pytest.fixture()
def random_file(tmp_path):
    path = tmp_path / "quantum.bin"
    path.write_bytes(np.random.default_rng(3).bytes(4 * 4096))
    return path


def json_part(state: dict) -> dict:
    """Everything but the top-level numpy arrays must be JSON-able."""
    rest = {k: v for k, v in state.items() if not isinstance(v, np.ndarray)}
    json.dumps(rest)
    return rest


# ------------------------------------------------------------ host streams
@pytest.mark.parametrize("name", REPRODUCIBLE)
def test_stream_state_round_trip(name):
    s = G.create(name, seed=5)
    s.uniform(7)
    state = s.state
    json_part(state)
    want = s.uniform(11)
    s.uniform(3)
    s.state = state
    np.testing.assert_array_equal(s.uniform(11), want)
    other = G.create(name, seed=5)
    other.state = state  # onto a fresh stream of the same generator
    np.testing.assert_array_equal(other.uniform(11), want)


@pytest.mark.parametrize("name", REPRODUCIBLE)
@pytest.mark.parametrize("n", [0, 1, 623, 625, 5000])
def test_advance_equals_drawing(name, n):
    jumped, drawn = G.create(name, seed=9).advance(n), G.create(name, seed=9)
    drawn.uniform(n)
    np.testing.assert_array_equal(jumped.uniform(6), drawn.uniform(6))


def test_lcg_advance_is_closed_form():
    # 10**12 steps of rand, drand48 and pcg32 in one jump; composing jumps is a jump
    for name in ("rand", "drand48", "pcg32"):
        a, b = G.create(name, seed=2).advance(10**12), G.create(name, seed=2).advance(10**12 - 5)
        b.uniform(5)
        np.testing.assert_array_equal(a.uniform(4), b.uniform(4))
    # rand's period is 2**32: a full cycle comes back
    r = G.create("rand", seed=2)
    np.testing.assert_array_equal(r.advance(2**32).uniform(3), G.create("rand", seed=2).uniform(3))


def test_truerandom_file_state_and_advance(random_file):
    s = G.create("truerandom", path=random_file)
    s.uniform(3)
    state = s.state
    assert state["reproducible"] is True and state["params"]["path"] == str(random_file)
    want = s.uniform(5)
    s.state = state
    np.testing.assert_array_equal(s.uniform(5), want)
    t = G.create("truerandom", path=random_file).advance(3)
    np.testing.assert_array_equal(t.uniform(5), want)
    with pytest.raises(G.GeneratorError, match="holds 4096 values"):
        t.advance(5000)


def test_truerandom_os_state_is_not_reproducible():
    s = G.create("truerandom")
    assert s.state["reproducible"] is False
    s.advance(10).uniform(2)  # advance does nothing harmful


@pytest.mark.parametrize(
    "own, other, word",
    [
        (("rand", {}), ("drand48", {}), "generator"),
        (("hammersley", {"m": 7}), ("hammersley", {"m": 8}), "m=7"),
    ],
)
def test_foreign_stream_state_is_refused(own, other, word):
    s = G.create(own[0], **own[1])
    with pytest.raises(G.GeneratorError, match=word):
        G.create(other[0], **other[1]).state = s.state


def test_bad_stream_state_is_refused_whole():
    s = G.create("mt19937", seed=1)
    state = s.state
    state["mt"] = state["mt"][:, :10]
    with pytest.raises(G.GeneratorError, match="shape"):
        s.state = state
    np.testing.assert_array_equal(s.uniform(3), G.create("mt19937", seed=1).uniform(3))


# ------------------------------------------------------------ lanes
@pytest.mark.parametrize("name", REPRODUCIBLE)
def test_lanes_state_round_trip(name):
    L = G.lanes(name, [3, 4, 5], block=4)
    for _ in range(3):
        L.next_float64()
    state = L.state
    json_part(state)
    want = []
    for _ in range(6):
        if L.capacity < 1:
            L.refill()
        want.append(L.next_float64().numpy())
    L.state = state
    got = []
    for _ in range(6):
        if L.capacity < 1:
            L.refill()
        got.append(L.next_float64().numpy())
    np.testing.assert_array_equal(np.array(got), np.array(want))


# ------------------------------------------------------------ samplers
def steps(sampler, count: int, n1: int = 2, n2: int = 1) -> np.ndarray:
    """``count`` steps of the transport's use: draws, then ``advance()``."""
    out = []
    for _ in range(count):
        out += [np.array(sampler.next_1d()) for _ in range(n1)]
        for _ in range(n2):
            p = sampler.next_2d()
            out += [np.array(p.x), np.array(p.y)]
        sampler.advance()
    return np.concatenate(out)


def sampler(name, **params):
    return mi.load_dict({"type": name, **BLOCKED.get(name, {}), **params})


@pytest.mark.parametrize("W", [1, 6])
@pytest.mark.parametrize("name", G.names())
def test_sampler_state_round_trip(name, W, random_file):
    params = {"path": str(random_file)} if name == "truerandom" else {}
    a = sampler(name, seed=2, **params)
    a.seed(0, W)  # the transport sampler: seed(0, 1), advance() per step
    steps(a, 3)
    state = a.state
    json_part(state)
    assert state["generator"] == name and state["params"]["seed"] == 2 and state["seeded"]
    assert state["reproducible"] is True
    want = steps(a, 5)
    b = sampler(name, seed=2, **params)
    b.state = state  # an unseeded sampler of the same parameters
    np.testing.assert_array_equal(steps(b, 5), want)
    a.state = state  # and the sampler itself, back in time
    np.testing.assert_array_equal(steps(a, 5), want)


def test_sampler_state_survives_a_refill_between_steps():
    # one-lane mt19937 with a block of 8 and 5 values a step: a refill at every advance()
    a = sampler("mt19937", seed=1, block=8)
    a.seed(0, 1)
    steps(a, 2, n1=3)
    state = a.state
    want = steps(a, 4, n1=3)
    b = sampler("mt19937", seed=1, block=8)
    b.state = state
    np.testing.assert_array_equal(steps(b, 4, n1=3), want)
    host = G.create("mt19937", seed=1).uniform(30)
    np.testing.assert_array_equal(want, host[10:30].astype(np.float32))


def test_truerandom_os_sampler_state_says_not_reproducible():
    a = sampler("truerandom")
    a.seed(0, 1)
    steps(a, 2)
    state = a.state
    assert state["reproducible"] is False
    want = steps(a, 1)  # still inside the restored block: the same values
    b = sampler("truerandom")
    b.state = state
    np.testing.assert_array_equal(steps(b, 1), want)


def test_unseeded_sampler_state():
    state = sampler("rand").state
    assert state["seeded"] is False and "render_seed" not in state
    b = sampler("rand")
    b.state = state
    with pytest.raises(G.GeneratorError, match="not seeded"):
        b.next_1d()


@pytest.mark.parametrize(
    "own, other, words",
    [
        (("rand", {}), ("mother", {}), ["generator", "rand", "mother"]),
        (("rand", {"seed": 1}), ("rand", {"seed": 2}), ["seed=1", "seed=2"]),
        (("mt19937", {"block": 4}), ("mt19937", {"block": 8}), ["block=4", "block=8"]),
        (("hammersley", {"m": 7}), ("hammersley", {"m": 9}), ["m=7", "m=9"]),
    ],
)
def test_foreign_sampler_state_is_refused(own, other, words):
    a = mi.load_dict({"type": own[0], **own[1]})
    a.seed(0, 1)
    b = mi.load_dict({"type": other[0], **other[1]})
    with pytest.raises(G.GeneratorError) as e:
        b.state = a.state
    for w in words:
        assert w in str(e.value)


def test_sampler_state_of_a_wavefront_restores_masked_draws():
    a = sampler("halton", seed=1)
    a.seed(2, 8)
    mask = mi.Bool([True, False] * 4)
    a.next_1d(mask)  # the lanes' coordinates differ from here on
    state = a.state
    want = np.array(a.next_2d().x)
    b = sampler("halton", seed=1)
    b.state = state
    np.testing.assert_array_equal(np.array(b.next_2d().x), want)
