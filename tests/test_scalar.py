"""The scalar model (si_mitsuba.scalar) against independent references:
a plain Python double-precision loop over the host streams, closed-form sums,
exact enumeration of the ideal generator's moments, and bad input."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

import si_mitsuba  # noqa: F401  (variant, libLLVM)
from si_mitsuba import generators as G
from si_mitsuba import scalar


def reference_means(values, a, Le, checkpoints):
    """The paper's iteration in plain Python doubles: L_m = Le + a*_m L_{m-1},
    the running sum of L_m, and its mean at each checkpoint."""
    L, total, out, cps = Le, 0.0, [], set(int(c) for c in checkpoints)
    for m, r in enumerate(values, start=1):
        L = Le + (L if r < a else 0.0)
        total += L
        if m in cps:
            out.append(total / m)
    return np.array(out)


def reference_sums_numpy(stream, a, M, block=10**7):
    """An independent vectorised count: k_m = m - (last restart index <= m) + 1
    (index 0 standing for L_0 = Le), summed in uint64 block by block."""
    last, total, done = 0, 0, 0
    while done < M:
        n = min(block, M - done)
        r = stream.uniform(n)
        idx = np.arange(done + 1, done + n + 1, dtype=np.int64)
        restart = np.where(r < a, 0, idx)
        lastidx = np.maximum(np.maximum.accumulate(restart), last)
        total += int(np.sum((idx - lastidx + 1).astype(np.uint64), dtype=np.uint64))
        last = int(lastidx[-1])
        done += n
    return total


SEEDED = [n for n in G.names() if not G.is_deterministic(n) and n != "truerandom"]
DETERMINISTIC = [n for n in G.names() if G.is_deterministic(n)]


@pytest.mark.parametrize("name", SEEDED)
@pytest.mark.parametrize("a", [0.9, 0.99969])
def test_lanes_match_double_precision_loop(name, a):
    # 5000 steps pass at least one refill of a host-buffered generator (block 4096)
    M, trials, seed = 5000, 3, 11
    res = scalar.run(name, a, M, trials=trials, seed=seed)
    assert res.estimate.shape == (len(res.checkpoints), trials)
    assert res.checkpoints[-1] == M
    for t in range(trials):
        values = G.create(name, seed=seed + t).uniform(M)
        np.testing.assert_array_equal(res.estimate[:, t], reference_means(values, a, 1.0, res.checkpoints))


@pytest.mark.parametrize("name", DETERMINISTIC)
def test_deterministic_match_double_precision_loop(name):
    M = 3000
    for a in (0.9, 0.99):
        res = scalar.run(name, a, M)
        values = G.create(name).uniform(M)
        np.testing.assert_array_equal(res.estimate[:, 0], reference_means(values, a, 1.0, res.checkpoints))


def test_strict_comparison_at_a_level_of_rand():
    # a = 16384/32767 is one of rand's values: r == a must restart (a*_m = 1 only if r < a)
    a, M = 16384 / 32767, 100_000
    values = G.create("rand", seed=2).uniform(M)
    assert np.count_nonzero(values == a) > 0  # the case occurs in this stream
    res = scalar.run("rand", a, M, seed=2)
    np.testing.assert_array_equal(res.estimate[:, 0], reference_means(values, a, 1.0, res.checkpoints))


def test_hammersley_repeats_with_its_m():
    # m = 1000: the stream i/m repeats three times in 3000 steps; runs are long, so the
    # estimate is far off (the paper's point), yet it must equal the reference exactly
    M = 3000
    res = scalar.run("hammersley", 0.9, M, params={"m": 1000})
    values = G.create("hammersley", m=1000).uniform(M)
    assert np.array_equal(values[:1000], values[1000:2000])
    np.testing.assert_array_equal(res.estimate[:, 0], reference_means(values, 0.9, 1.0, res.checkpoints))
    assert res.error()[-1, 0] > 0.1


def test_truerandom_is_unbiased():
    # not reproducible: only a statistical check against the ideal generator's exact moments
    a, M, T = 0.9, 10_000, 200
    res = scalar.run("truerandom", a, M, trials=T)
    m, v = scalar.ideal_moments(a, [M])
    assert abs(res.estimate[-1].mean() - m[0]) < 5 * math.sqrt(v[0] / T)


@pytest.mark.parametrize("name", DETERMINISTIC)
def test_deterministic_have_one_stream(name):
    with pytest.raises(ValueError, match="trials"):
        scalar.run(name, 0.9, 10, trials=2)


@pytest.mark.parametrize("Le", [3.0, 0.5, 0.1, -2.0])
def test_emission_scales_exactly(Le):
    # Le = 3 and 0.5: the reference loop's sums are exact, so the means agree bit for bit;
    # Le = 0.1: the estimate is Le * S / M correctly rounded, the reference accumulates rounding
    res = scalar.run("rand", 0.99, 4000, trials=2, seed=3, Le=Le)
    assert res.exact == Le / (1 - 0.99)
    for t in range(2):
        ref = reference_means(G.create("rand", seed=3 + t).uniform(4000), 0.99, Le, res.checkpoints)
        if Le in (3.0, 0.5, -2.0):
            np.testing.assert_array_equal(res.estimate[:, t], ref)
        else:
            np.testing.assert_allclose(res.estimate[:, t], ref, rtol=1e-12)
            S = res.sums[:, t].astype(object)
            from fractions import Fraction

            exact_means = [float(Fraction(Le) * int(s) / int(m)) for s, m in zip(S, res.checkpoints)]
            assert res.estimate[:, t].tolist() == exact_means


def test_run_lengths_exact_past_float64_integers():
    # a = the largest double below 1: pcg32's values (at most 1 - 2^-52) always pass r < a,
    # so k_m = m + 1 and S_M = M (M + 3) / 2 = 1.1e16 > 2^53, where a float64 sum of the
    # integers would already round; the UInt64 sums must be exact.
    a = math.nextafter(1.0, 0.0)
    M = 150_000_000
    res = scalar.run("pcg32", a, M, checkpoints=[1, 2, 10**8, M])
    expected = [m * (m + 3) // 2 for m in (1, 2, 10**8, M)]
    assert [int(s) for s in res.sums[:, 0]] == expected
    assert expected[-1] > 2**53
    assert res.estimate[:, 0].tolist() == [(m + 3) / 2 for m in (1, 2, 10**8, M)]


def test_hundred_million_steps_stiff_zero_emission():
    # a = 1 - 1e-7, Le = 0, 10^8 steps of rand (cheap in register): exact zero with an
    # absolute error, and the same integer sums as an independent numpy count
    a, M = 1.0 - 1e-7, 10**8
    res = scalar.run("rand", a, M, trials=1, seed=7, Le=0.0)
    assert res.exact == 0.0 and res.error_kind == "absolute"
    assert np.all(res.estimate == 0.0) and np.all(res.error() == 0.0)
    assert int(res.sums[-1, 0]) == reference_sums_numpy(G.create("rand", seed=7), a, M)


def test_ideal_moments_match_exact_enumeration():
    # all 2^M sequences of a*_1..a*_M, weighted by a^hits (1-a)^misses
    for a in (0.0, 0.3, 0.9, 0.99969):
        for M in (1, 2, 5, 10):
            mean = second = 0.0
            for bits in itertools.product((0, 1), repeat=M):
                p, k, S = 1.0, 1, 0
                for b in bits:
                    p *= a if b else 1 - a
                    k = k + 1 if b else 1
                    S += k
                mean += p * S / M
                second += p * (S / M) ** 2
            m, v = scalar.ideal_moments(a, [M])
            assert m[0] == pytest.approx(mean, rel=1e-12)
            assert v[0] == pytest.approx(second - mean**2, rel=1e-8, abs=1e-14)


def test_pcg32_spread_matches_ideal_generator():
    # 400 trials at a = 0.9, 20000 steps: the mean over trials within 4 standard errors of
    # the ideal expectation, the sample variance within 30 % of the exact one
    # (its own relative standard deviation is sqrt(2/399) = 7 %)
    a, M, T = 0.9, 20000, 400
    res = scalar.run("pcg32", a, M, trials=T, seed=1)
    m, v = scalar.ideal_moments(a, [M])
    est = res.estimate[-1]
    assert abs(est.mean() - m[0]) < 4 * math.sqrt(v[0] / T)
    assert est.var(ddof=1) == pytest.approx(v[0], rel=0.3)


def test_default_checkpoints():
    c = scalar.default_checkpoints(10**6)
    assert c[0] == 1 and c[-1] == 10**6 and np.all(np.diff(c) > 0)
    assert 50 <= len(c) <= 70
    assert scalar.default_checkpoints(1).tolist() == [1]
    res = scalar.run("rand", 0.9, 100, checkpoints=[10, 50])
    assert res.checkpoints.tolist() == [10, 50, 100]  # the final step is always recorded
    assert res.seconds.shape == (3,) and np.all(np.diff(res.seconds) >= 0)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(generator="randu"), ["generator", "pcg32", "mt19937"]),
        (dict(generator=None), ["generator"]),
        (dict(a=1.0), ["a", "diverges"]),
        (dict(a=1.5), ["a", "contraction"]),
        (dict(a=-0.1), ["a"]),
        (dict(a=float("nan")), ["a"]),
        (dict(iterations=0), ["iterations"]),
        (dict(iterations=2.5), ["iterations"]),
        (dict(iterations=scalar.MAX_ITERATIONS + 1), ["iterations"]),
        (dict(trials=0), ["trials"]),
        (dict(seed=-1), ["seed"]),
        (dict(seed=1.5), ["seed"]),
        (dict(seed=True), ["seed"]),
        (dict(seed=2**32), ["seed"]),
        (dict(seed=2**32 - 1, trials=2), ["seed", "trials"]),
        (dict(Le=float("inf")), ["Le"]),
        (dict(Le=1e307), ["Le", "overflow"]),
        (dict(Le="1"), ["Le"]),
        (dict(checkpoints=[5, 3]), ["checkpoints", "increasing"]),
        (dict(checkpoints=[0, 3]), ["checkpoints"]),
        (dict(checkpoints=[5, 200]), ["checkpoints", "iterations"]),
        (dict(generator="halton", trials=2), ["trials", "deterministic"]),
        (dict(generator="rand", params={"m": 5}), ["m"]),
    ],
)
def test_bad_input(kwargs, words):
    args = dict(generator="rand", a=0.9, iterations=100)
    args.update(kwargs)
    with pytest.raises(ValueError) as e:
        scalar.run(args.pop("generator"), args.pop("a"), args.pop("iterations"), **args)
    for w in words:
        assert w in str(e.value)


def test_pi_powers_past_its_length():
    limit = scalar.sequence_length("pi_powers")
    assert limit is not None
    with pytest.raises(ValueError, match="pi_powers"):
        scalar.run("pi_powers", 0.9, limit + 1)


def test_study_writes_and_resumes(tmp_path, monkeypatch):
    # the Figs. 1-3 study at a tiny scale: one file per (a, generator), reused when re-run
    from experiments import scalar_model as study

    monkeypatch.setattr(study, "A_VALUES", (0.9,))
    monkeypatch.setattr(study, "SCALES", {False: dict(iterations=2000, trials=8, per_decade=4)})
    sections = study.run(tmp_path, full=False)
    files = sorted((tmp_path / "data" / "a0.9").glob("*.json"))
    assert [f.stem for f in files] == sorted(G.names())
    stamps = {f: f.stat().st_mtime_ns for f in files}
    rows = {r[1]: r for r in sections[0].tables[0].rows}
    # hammersley's first coordinate i/m < 0.9 for all 2000 steps: no restart, estimate (M+3)/2
    assert rows["hammersley"][4] == pytest.approx((2000 + 3) / 2 / 10.0)
    assert rows["hammersley"][-1] == "bias"
    assert (tmp_path / "scalar_error_a0.9.png").stat().st_size > 10_000
    study.run(tmp_path, full=False)
    assert {f: f.stat().st_mtime_ns for f in files} == stamps


# ------------------------------------------------------------ package and memory guard
def test_plain_import_exposes_scalar():
    import si_mitsuba as pkg

    assert pkg.scalar is scalar and callable(pkg.scalar.run)


def test_huge_trials_are_refused_before_allocating():
    from si_mitsuba.errors import ResourceError

    with pytest.raises(ResourceError) as e:
        scalar.run("mt19937", 0.9, 10, trials=10**12)  # petabytes: refused, nothing allocated
    text = str(e.value)
    assert "trials" in text and "limit" in text and "mt19937" in text


def test_memory_limit_from_the_environment(monkeypatch):
    from si_mitsuba.errors import ResourceError

    monkeypatch.setenv("SI_MITSUBA_MEMORY_LIMIT", "64K")
    with pytest.raises(ResourceError, match="64.0 KiB"):
        scalar.run("mt19937", 0.9, 10, trials=100)
    assert scalar.run("rand", 0.9, 10, trials=2).trials == 2  # a small run still fits
