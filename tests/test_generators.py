"""Host streams against the published check values (generators.md), numpy's
MT19937, exact rational arithmetic (radical inverse) and an independent
high-precision computation of pi**n (``decimal``, another algorithm for pi)."""

from __future__ import annotations

import math
import os
import struct
from decimal import Decimal, getcontext
from fractions import Fraction

import numpy as np
import pytest

from si_mitsuba import generators as G
from si_mitsuba.generators import powers_of_pi as pp
from si_mitsuba.generators import uniformity as U


def exact_list(a):
    return [float(v) for v in a]


# ------------------------------------------------------------ registry
def test_names_and_determinism():
    assert G.names() == [
        "rand",
        "drand48",
        "mt19937",
        "mother",
        "truerandom",
        "halton",
        "hammersley",
        "pi_powers",
        "pcg32",
    ]
    assert [n for n in G.names() if G.is_deterministic(n)] == ["halton", "hammersley", "pi_powers"]
    for name in ("halton", "hammersley", "pi_powers"):  # one stream: the seed is ignored
        np.testing.assert_array_equal(G.create(name, 5).uniform(50), G.create(name, 1).uniform(50))
    assert not np.array_equal(G.create("rand", 5).uniform(50), G.create("rand", 1).uniform(50))


# ------------------------------------------------------------ check values
def test_rand_check_values():
    assert G.create("rand", 1).raw(6).tolist() == [41, 18467, 6334, 26500, 19169, 15724]
    assert exact_list(G.create("rand", 1).uniform(2)) == [0.0012512588885158849, 0.5635853144932401]


def test_rand_reaches_zero_and_one():
    raw = G.create("rand", 1).raw(400_000)
    values = raw / 32767.0
    first_max = int(np.argmax(raw == 32767))
    assert raw[first_max] == 32767 and values[first_max] == 1.0
    assert (raw == 0).any() and values.min() == 0.0


def test_drand48_check_values():
    assert G.create("drand48", 1).raw(3).tolist() == [11717900325121, 127928250295160, 234980157041187]
    assert exact_list(G.create("drand48", 1).uniform(3)) == [
        0.041630344771878214,
        0.45449244472862915,
        0.8348172181669149,
    ]


def test_mt19937_check_values():
    raw = G.create("mt19937", 5489).raw(10000)
    assert raw[0] == 3499211612 and raw[-1] == 4123659995
    assert G.create("mt19937", 1).raw(3).tolist() == [1791095845, 4282876139, 3093770124]
    assert exact_list(G.create("mt19937", 1).uniform(3)) == [0.4170219984371215, 0.99718480813317, 0.720324489288032]


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**31, 2**32 - 1])
def test_mt19937_matches_numpy_legacy_seeding(seed):
    reference = np.random.RandomState(seed)._bit_generator.random_raw(3000)
    stream = G.create("mt19937", seed)
    # chunks that cross the 624-word twist boundaries at odd places
    ours = np.concatenate([stream.raw(k) for k in (1, 622, 2, 625, 1750)])
    np.testing.assert_array_equal(ours, reference.astype(np.uint32))
    # values: u / 2**32 exactly
    assert exact_list(G.create("mt19937", seed).uniform(5)) == [float(u) / 2**32 for u in reference[:5]]


def test_mother_check_values():
    assert G.create("mother", 1).raw(4).tolist() == [3672204162, 2131177473, 2518281962, 733136712]
    assert exact_list(G.create("mother", 1).uniform(2)) == [0.8550016586668789, 0.49620342277921736]


def test_mother_against_a_direct_transcription():
    """The step and seeding of docs/design.md section 4 written out with Python ints."""

    def reference(seed, n):
        s, w = seed, []
        for _ in range(5):
            s = (s * 29943829 - 1) % 2**32
            w.append(s)
        x1, x2, x3, x4, c = w
        out = []
        for k in range(19 + n):
            S = 2111111111 * x4 + 1492 * x3 + 1776 * x2 + 5115 * x1 + c
            x4, x3, x2, x1, c = x3, x2, x1, S % 2**32, S // 2**32
            if k >= 19:
                out.append(x1)
        return out

    for seed in (0, 7, 2**32 - 1):
        assert G.create("mother", seed).raw(500).tolist() == reference(seed, 500)


def test_halton_check_values():
    assert exact_list(G.create("halton").uniform(4)) == [0.5, 0.25, 0.75, 0.125]
    pts = G.create("halton").points(4, 2)
    assert exact_list(pts[:, 1]) == [1 / 3, 2 / 3, 1 / 9, 4 / 9]
    assert exact_list(pts[:, 0]) == [0.5, 0.25, 0.75, 0.125]


def test_hammersley_check_values_and_repeat():
    pts = G.create("hammersley").points(3, 2)
    assert pts.tolist() == [[0.0, 0.0], [0.0001, 0.5], [0.0002, 0.25]]
    assert exact_list(G.create("hammersley").uniform(3)) == [0.0, 0.0001, 0.0002]
    s = G.create("hammersley", m=5)
    first, again = s.points(5, 3), s.points(5, 3)
    np.testing.assert_array_equal(first, again)
    assert first[:, 0].tolist() == [0.0, 0.2, 0.4, 0.6, 0.8]


def _radical_inverse_fraction(base, i):
    f, scale = Fraction(0), Fraction(1, base)
    while i:
        f += (i % base) * scale
        scale /= base
        i //= base
    return f


def test_radical_inverse_is_correctly_rounded():
    from si_mitsuba.generators.radical_inverse import PRIMES, radical_inverse

    idx = [1, 2, 3, 1000, 123456789, 2**31 + 12345, 2**32 - 1]
    for base in (2, 3, 5, 7, 13, PRIMES[-1]):
        assert exact_list(radical_inverse(base, np.array(idx))) == [
            float(_radical_inverse_fraction(base, i)) for i in idx
        ]
    # Halton point i, dimension d uses the d-th prime
    pts = G.create("halton").points(30, 6)
    for d, b in enumerate((2, 3, 5, 7, 11, 13)):
        assert exact_list(pts[:, d]) == [float(_radical_inverse_fraction(b, i)) for i in range(1, 31)]


def test_consecutive_tuples_for_random_generators():
    a = G.create("drand48", 3).points(50, 3)
    b = G.create("drand48", 3).uniform(150).reshape(50, 3)
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------ pi_powers
def _pi_decimal(digits):
    """pi by the Gauss-Legendre iteration (not the Machin series of the package)."""
    getcontext().prec = digits + 10
    a, b, t, p = Decimal(1), Decimal(1) / Decimal(2).sqrt(), Decimal(1) / 4, Decimal(1)
    for _ in range(int(math.log2(digits)) + 3):
        a, b, t, p = (a + b) / 2, (a * b).sqrt(), t - p * ((a - b) / 2) ** 2, 2 * p
    return (a + b) ** 2 / (4 * t)


def test_pi_powers_check_values(tmp_path, monkeypatch):
    monkeypatch.setenv("SI_MITSUBA_CACHE", str(tmp_path))
    v = G.create("pi_powers").uniform(100)
    assert exact_list(v[:5]) == [
        0.14159265358979323,
        0.8696044010893587,
        0.006276680299820175,
        0.40909103400243724,
        0.019684785281453263,
    ]
    assert float(v[99]) == 0.784990071842358
    assert float(v[24]) == 0.7645490099281244


def test_pi_powers_against_decimal_reference():
    n_max = 300  # pi**300 has 150 digits before the point
    pi = _pi_decimal(n_max // 2 + 80)
    reference, power = [], Decimal(1)
    for _ in range(n_max):
        power *= pi
        reference.append(float(power - int(power)))  # Decimal -> float is correctly rounded
    assert exact_list(pp.compute_pi_powers(n_max)) == reference


def test_double_precision_pi_powers_are_wrong_and_ours_are_not():
    ours = pp.compute_pi_powers(40)
    assert (math.pi**25) % 1 == 0.76171875
    repeated = 1.0
    for _ in range(25):
        repeated *= math.pi
    assert repeated % 1 == 0.76220703125
    assert float(ours[24]) == 0.7645490099281244
    for n in range(32, 41):  # every double from pi**32 on is an integer
        assert (math.pi**n) % 1 == 0.0
        assert 0.0 < ours[n - 1] < 1.0
    assert abs(ours[24] - 0.76171875) > 2e-3


def test_pi_powers_precision_check_refuses_too_few_bits():
    # pi**1 .. pi**100 need ~165 + 53 bits: at 100 fractional bits the error interval holds integers
    P = pp.pi_fixed(100)
    assert pp._segment(1, 100, 100, P) is None
    good = pp._segment(1, 100, 400, pp.pi_fixed(400))
    # a segment started by binary powering at n = 41 continues the same sequence
    later = pp._segment(41, 60, 400, pp.pi_fixed(400))
    np.testing.assert_array_equal(later, good[40:])
    lo, hi = pp._power_bounds(pp.pi_fixed(400), 37, 400)
    exact = pp.compute_pi_powers(37)[-1]
    assert lo <= hi and (lo & ((1 << 400) - 1)) / 2**400 == exact


def test_pi_powers_cache_and_limit(tmp_path, monkeypatch):
    monkeypatch.setenv("SI_MITSUBA_CACHE", str(tmp_path))
    first = pp.pi_powers(700)
    assert (tmp_path / "pi_powers_700.npy").is_file()
    monkeypatch.setattr(pp, "compute_pi_powers", lambda n: pytest.fail("recomputed despite the cache"))
    np.testing.assert_array_equal(pp.pi_powers(500), first[:500])  # a prefix of the longer file
    with pytest.raises(G.GeneratorError, match="MAX_LENGTH"):
        pp.pi_powers(G.PI_POWERS_MAX + 1)
    s = G.create("pi_powers")
    s.source.position = G.PI_POWERS_MAX - 1
    with pytest.raises(G.GeneratorError, match="MAX_LENGTH"):
        s.uniform(2)


# ------------------------------------------------------------ truerandom
def test_truerandom_file_is_reproducible_and_exact(tmp_path):
    words = [0, 1, 2**31, 2**32 - 1, 123456789, 987654321, 42, 7, 99, 100]
    f = tmp_path / "quantum.bin"
    f.write_bytes(b"".join(struct.pack("<I", w) for w in words))
    a = G.create("truerandom", path=f).uniform(10)
    assert exact_list(a) == [w / 2**32 for w in words]
    np.testing.assert_array_equal(G.create("truerandom", path=f).uniform(10), a)
    seg = G.create("truerandom", seed=1, path=f, segment=4)
    assert seg.raw(4).tolist() == words[4:8]


def test_truerandom_short_file_is_an_error(tmp_path):
    f = tmp_path / "short.bin"
    f.write_bytes(os.urandom(4 * 10 + 3))  # 10 whole values and 3 stray bytes
    s = G.create("truerandom", path=f)
    s.uniform(8)
    with pytest.raises(G.GeneratorError, match=r"holds 10 values.*12 were asked"):
        s.uniform(4)
    with pytest.raises(G.GeneratorError, match=r"holds 2 values.*3 were asked"):
        G.create("truerandom", seed=2, path=f, segment=4).uniform(3)  # segment 2 = values 8..11; the file ends at 10


def test_truerandom_os_source():
    a, b = G.create("truerandom").uniform(1000), G.create("truerandom").uniform(1000)
    assert a.shape == (1000,) and 0.0 <= a.min() and a.max() < 1.0
    assert not np.array_equal(a, b)  # 2**-32000 chance of a false failure
    assert np.all(a * 2**32 == np.floor(a * 2**32))  # u / 2**32 exactly


# ------------------------------------------------------------ pcg32
def test_pcg32_matches_drjit_pcg32():
    from si_mitsuba.generators._jit import backend
    from si_mitsuba.generators.pcg32 import tea

    m = backend()
    seed = G.pcg32_seed(3, 11)
    v0, v1 = tea([3], [11])
    rng = m.PCG32()
    rng.seed(m.UInt64(int(v0[0])), m.UInt64(int(v1[0])))
    ref = [rng.next_uint32().numpy()[0] for _ in range(20)]
    assert G.create("pcg32", seed).raw(20).tolist() == [int(r) for r in ref]
    assert seed == (3 << 32) + 11


def test_tea_matches_mitsuba():
    import mitsuba as mi

    from si_mitsuba.generators.pcg32 import tea

    a, b = mi.sample_tea_32(mi.UInt32([0, 7, 2**32 - 1]), mi.UInt32([0, 9, 12345]))
    v0, v1 = tea([0, 7, 2**32 - 1], [0, 9, 12345])
    assert v0.tolist() == a.numpy().tolist() and v1.tolist() == b.numpy().tolist()


# ------------------------------------------------------------ bad arguments
@pytest.mark.parametrize("seed", [-1, 2**32, 1.5, True, "1", None])
def test_bad_seed(seed):
    with pytest.raises(G.GeneratorError, match="seed"):
        G.create("rand", seed)


def test_bad_arguments():
    with pytest.raises(G.GeneratorError, match="valid names: rand, drand48, mt19937"):
        G.create("lcg")
    with pytest.raises(G.GeneratorError, match="seed"):
        G.create("pcg32", 2**64)
    assert G.create("pcg32", 2**64 - 1).uniform(1).shape == (1,)
    with pytest.raises(G.GeneratorError, match="n must be"):
        G.create("rand").uniform(-1)
    with pytest.raises(G.GeneratorError, match="n must be"):
        G.create("rand").uniform(2.0)
    with pytest.raises(G.GeneratorError, match="dim"):
        G.create("rand").points(3, 0)
    with pytest.raises(G.GeneratorError, match="dim must be at most"):
        G.create("halton").points(3, 65)
    with pytest.raises(G.GeneratorError, match="m must be"):
        G.create("hammersley", m=0)
    with pytest.raises(G.GeneratorError, match="m: not a parameter of generator 'halton'"):
        G.create("halton", m=10)
    with pytest.raises(G.GeneratorError, match="no such file"):
        G.create("truerandom", path="/nonexistent/bytes.bin")
    with pytest.raises(G.GeneratorError, match="segment applies only to a file"):
        G.create("truerandom", segment=10)
    with pytest.raises(G.GeneratorError, match="no raw integer output"):
        G.create("halton").raw(1)
    with pytest.raises(G.GeneratorError, match="base"):
        G.radical_inverse(1, [1])
    with pytest.raises(G.GeneratorError, match="lane"):
        G.pcg32_seed(0, 2**32)
    with pytest.raises(ValueError):  # GeneratorError is a ValueError
        G.create("mother", -5)


# ------------------------------------------------------------ uniformity
def test_chi2_tail_against_tabulated_quantiles():
    # 95 % quantiles of chi-square(1), chi-square(10), chi-square(100)
    assert U.chi2_sf(3.841458820694124, 1) == pytest.approx(0.05, abs=1e-12)
    assert U.chi2_sf(18.307038053275146, 10) == pytest.approx(0.05, abs=1e-12)
    assert U.chi2_sf(124.34211340400407, 100) == pytest.approx(0.05, abs=1e-9)
    assert U.chi2_sf(2.0, 2) == pytest.approx(math.exp(-1.0), abs=1e-14)  # closed form for dof 2


def test_chi_square_counts_exactly():
    x = (np.arange(64) + 0.5) / 64  # one value in each of 64 bins: statistic 0
    c = U.chi_square_tuples(x, 1, bins=64)
    assert c.statistic == 0.0 and c.dof == 63
    y = np.full(64, 0.1)  # everything in one of 4 bins: 64 * 3 exactly
    assert U.chi_square_tuples(y, 1, bins=4).statistic == 192.0


def test_low_discrepancy_pairs_fail_and_mt19937_passes():
    halton = G.create("halton").uniform(20000)
    hammersley = G.create("hammersley").uniform(20000)
    mt = G.create("mt19937", 1).uniform(20000)
    assert U.diagonal_fraction(halton)[0] == 0.0  # pairs avoid the diagonal
    assert U.diagonal_fraction(hammersley)[0] > 0.99  # pairs sit on it (i/m increases)
    assert abs(U.diagonal_fraction(mt)[0] - 0.0199) < 0.005
    assert U.chi_square_tuples(halton, 2).p_value < 1e-100
    assert U.chi_square_tuples(mt, 2).p_value > 1e-4
    assert U.chi_square_tuples(halton, 1).ratio < 0.1  # 1-uniform: better than random


def test_rand_lattice_shows_in_fine_bins():
    hit, expected = U.distinct_fraction(G.create("rand", 1).uniform(300000))
    assert expected > 0.98 and hit <= 0.5 + 1 / 65536  # only k/32767: half the bins at most
