"""Tests of course.distribution: hand computations, brute force and invariants of the functionals."""

from __future__ import annotations

import itertools
import json
import math
import pickle
import time

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from course.distribution import MERGE_RTOL, QUANTILE_TOL, Distribution

FAST = settings(max_examples=60, deadline=None)


# ---------------------------------------------------------------------------- strategies

@st.composite
def laws(draw, max_atoms: int = 8, integer: bool | None = None):
    """A random finite law: integer atoms (ties, lattices) or real ones, positive weights."""
    n = draw(st.integers(1, max_atoms))
    if integer is None:
        integer = draw(st.booleans())
    if integer:
        atoms = draw(st.lists(st.integers(-20, 20), min_size=n, max_size=n))
    else:
        atoms = draw(st.lists(st.floats(-100, 100, allow_nan=False, allow_infinity=False),
                              min_size=n, max_size=n))
    weights = np.array(draw(st.lists(st.floats(0.01, 1.0), min_size=n, max_size=n)))
    return Distribution(atoms, weights / weights.sum())


levels = st.floats(1e-6, 1.0, exclude_min=False)


def tol(*ds: Distribution) -> float:
    """Round-off allowance on values of the size of the atoms."""
    return 1e-9 * max(1.0, *(float(np.max(np.abs(d.atoms))) for d in ds))


def brute_cdf(pairs, z):
    """P(X <= z) from a list of (value, probability) pairs, written out."""
    return math.fsum(p for v, p in pairs if v <= z)


def brute_quantile(d: Distribution, tau: float) -> float:
    """Smallest atom x with F(x) >= tau, by a loop over the atoms."""
    for x in d.atoms:
        if math.fsum(p for v, p in zip(d.atoms, d.probs) if v <= x) >= tau:
            return float(x)
    return float(d.atoms[-1])


def w1_by_quantiles(d: Distribution, e: Distribution) -> float:
    """W1 as the integral over u of |F^-1(u) - G^-1(u)| (exact: both are step functions)."""
    u = np.union1d(np.cumsum(d.probs), np.cumsum(e.probs))
    u = np.concatenate(([0.0], np.clip(u, 0.0, 1.0)))
    u = np.unique(u)
    mid = (u[:-1] + u[1:]) / 2
    qd = np.array([brute_quantile(d, t) for t in mid])
    qe = np.array([brute_quantile(e, t) for t in mid])
    return float(np.sum(np.abs(qd - qe) * np.diff(u)))


# ---------------------------------------------------------------------- canonical form

def test_atoms_are_sorted_merged_and_zero_masses_dropped():
    d = Distribution([3.0, 1.0, 3.0, 2.0, 5.0], [0.1, 0.2, 0.3, 0.4, 0.0])
    np.testing.assert_array_equal(d.atoms, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(d.probs, [0.2, 0.4, 0.4], rtol=1e-15)
    assert len(d) == 3
    assert d.atoms.dtype == np.float64


def test_merge_tolerance_is_relative_to_the_scale_and_keeps_the_mean():
    # scale 1: atoms 1e-10 apart merge, 1e-8 apart do not
    d = Distribution([0.0, 1e-10, 1.0], [0.25, 0.25, 0.5])
    assert len(d) == 2
    assert d.atoms[0] == pytest.approx(0.5e-10, abs=1e-25)  # probability-weighted position
    assert d.mean() == pytest.approx(0.25e-10 + 0.5, abs=1e-16)
    assert len(Distribution([0.0, 1e-8, 1.0], [0.25, 0.25, 0.5])) == 3
    # scale 1e6: the tolerance is 1e-3
    assert len(Distribution([1e6, 1e6 + 1e-4], [0.5, 0.5])) == 1
    assert len(Distribution([1e6, 1e6 + 1e-2], [0.5, 0.5])) == 2
    assert MERGE_RTOL == 1e-9
    # exact duplicates stay exactly in place
    d = Distribution([0.1, 0.1, 0.1, 0.7], [0.2, 0.3, 0.1, 0.4])
    assert d.atoms[0] == 0.1 and d.atoms[1] == 0.7


def test_a_few_merges_among_many_atoms():
    """A few close pairs among many distinct atoms (the sparse merging path)."""
    atoms = np.arange(100.0)
    atoms = np.concatenate((atoms, [10.0 + 3e-8, 50.0, 50.0 - 2e-8]))
    probs = np.full(atoms.size, 1.0 / atoms.size)
    d = Distribution(atoms, probs)
    assert len(d) == 100
    np.testing.assert_array_equal(np.delete(d.atoms, [10, 50]), np.delete(np.arange(100.0), [10, 50]))
    assert d.atoms[10] == pytest.approx(10.0 + 1.5e-8, abs=1e-14)       # weighted mean of the pair
    assert d.atoms[50] == pytest.approx(50.0 - 2e-8 / 3, abs=1e-14)     # of the triple
    np.testing.assert_allclose(d.probs[[9, 10, 50]], np.array([1, 2, 3]) / atoms.size, rtol=1e-14)
    assert d.mean() == pytest.approx(atoms.mean(), rel=1e-15)


def test_probabilities_are_renormalized_and_negative_zero_is_zero():
    d = Distribution([0.0, 1.0], [0.5, 0.5 + 5e-10])
    assert d.probs.sum() == pytest.approx(1.0, abs=1e-15)
    assert math.copysign(1.0, Distribution([-0.0], [1.0]).atoms[0]) == 1.0


def test_immutable_and_read_only():
    d = Distribution([0.0, 1.0], [0.5, 0.5])
    with pytest.raises(ValueError):
        d.atoms[0] = 5.0
    with pytest.raises(ValueError):
        d.probs.flags.writeable = True
    with pytest.raises(AttributeError):
        d.atoms = np.zeros(2)
    with pytest.raises(AttributeError):
        d.foo = 1
    # the caller's arrays are copied
    a = np.array([0.0, 1.0])
    d = Distribution(a, [0.5, 0.5])
    a[0] = 9.0
    assert d.atoms[0] == 0.0


@pytest.mark.parametrize("atoms, probs, message", [
    ([0.0, 1.0], [1.0], "same length"),
    ([], [], "empty"),
    ([0.0, np.nan], [0.5, 0.5], "atoms has a non-finite entry nan at index 1"),
    ([0.0, np.inf], [0.5, 0.5], "atoms has a non-finite entry inf"),
    ([0.0, 1.0], [np.nan, 0.5], "probs has a non-finite entry"),
    ([0.0, 1.0], [1.5, -0.5], "probs has a negative entry -0.5 at index 1"),
    ([0.0, 1.0], [0.5, 0.4], "sum is 0.9"),
    ([[0.0, 1.0]], [[0.5, 0.5]], "one-dimensional"),
    (["a", "b"], [0.5, 0.5], "atoms must be a numeric array"),
])
def test_bad_input_is_named(atoms, probs, message):
    with pytest.raises(ValueError, match=message):
        Distribution(atoms, probs)


def test_bad_arguments_of_constructors_are_named():
    d = Distribution([0.0, 1.0], [0.5, 0.5])
    cases = [
        (lambda: Distribution.point(np.nan), "x must be a finite"),
        (lambda: Distribution.point("a"), "x must be a real"),
        (lambda: Distribution.bernoulli(1.5), "p must lie in"),
        (lambda: Distribution.bernoulli(0.5, high=np.inf), "high must be a finite"),
        (lambda: Distribution.uniform([]), "values is empty"),
        (lambda: Distribution.from_samples([]), "x is empty"),
        (lambda: Distribution.from_samples([0.0, np.nan]), "samples has a non-finite entry"),
        (lambda: Distribution.poisson(-1.0), "lam must be nonnegative"),
        (lambda: Distribution.poisson(1.0, tail=0.0), "tail must lie in"),
        (lambda: Distribution.binomial(-1, 0.5), "n must be a nonnegative integer"),
        (lambda: Distribution.binomial(2.5, 0.5), "n must be a nonnegative integer"),
        (lambda: Distribution.binomial(3, np.nan), "p must be a finite"),
        (lambda: Distribution.mixture([], []), "laws is empty"),
        (lambda: Distribution.mixture([d, 3], [0.5, 0.5]), r"laws\[1\] is not a Distribution"),
        (lambda: Distribution.mixture([d, d], [1.0]), "2 laws but 1 weights"),
        (lambda: Distribution.mixture([d, d], [1.5, -0.5]), "weights has a negative entry"),
        (lambda: Distribution.mixture([d, d], [0.5, 0.6]), "sum is 1.1"),
        (lambda: Distribution.from_dict({"atoms": [0.0]}), "missing"),
        (lambda: Distribution.from_dict([0.0, 1.0]), "mapping"),
    ]
    for build, message in cases:
        with pytest.raises(ValueError, match=message):
            build()


def test_bad_arguments_of_methods_are_named():
    d = Distribution([0.0, 1.0], [0.5, 0.5])
    cases = [
        (lambda: d.quantile(0.0), r"tau must lie in \(0, 1\], got 0.0"),
        (lambda: d.quantile([0.5, 1.5]), "tau must lie in .* got 1.5"),
        (lambda: d.quantile(np.nan), "tau must lie in"),
        (lambda: d.value_at_risk(-0.1), "alpha must lie in"),
        (lambda: d.cvar(0.0), "alpha must lie in"),
        (lambda: d.evar(2.0), "alpha must lie in"),
        (lambda: d.moment(-1), "k must be a nonnegative integer"),
        (lambda: d.moment(1.5), "k must be a nonnegative integer"),
        (lambda: d.entropic(np.nan), "beta must be a finite"),
        (lambda: d.cdf(np.nan), "x contains NaN"),
        (lambda: d.prob_at_least([0.0, np.nan]), "u contains NaN"),
        (lambda: d.sample(-1, 0), "n must be a nonnegative integer"),
        (lambda: d.sample(3, None), "rng must be a numpy.random.Generator"),
        (lambda: d.sample(3, "seed"), "rng must be"),
        (lambda: d.project([]), "grid is empty"),
        (lambda: d.project([0.0, 2.0, 1.0]), "grid must be strictly increasing"),
        (lambda: d.map(lambda x: x[:1]), "same shape"),
        (lambda: d.map(lambda x: np.log(x - 1.0)), "non-finite value"),
        (lambda: d.map(3.0), "callable"),
        (lambda: d.expected_utility(lambda x: np.sqrt(x - 1.0)), "non-finite value"),
        (lambda: d.shift(np.nan), "c must be a finite"),
        (lambda: d.scale(np.inf), "c must be a finite"),
        (lambda: d.convolve(3.0), "convolve needs a Distribution"),
        (lambda: d.wasserstein1([0.0]), "wasserstein1 needs a Distribution"),
        (lambda: d.ks_distance(None), "ks_distance needs a Distribution"),
        (lambda: d.allclose(d, atol=-1.0), "atol must be nonnegative"),
        (lambda: d / 0, "divide a Distribution by 0"),
    ]
    with np.errstate(invalid="ignore", divide="ignore"):
        for call, message in cases:
            with pytest.raises(ValueError, match=message):
                call()


# ------------------------------------------------------------------------ constructors

def test_simple_constructors():
    assert Distribution.point(2.5) == Distribution([2.5], [1.0])
    b = Distribution.bernoulli(0.3, low=-1.0, high=4.0)
    np.testing.assert_array_equal(b.atoms, [-1.0, 4.0])
    np.testing.assert_allclose(b.probs, [0.7, 0.3], rtol=1e-15)
    assert Distribution.bernoulli(0.0, 2.0, 5.0) == Distribution.point(2.0)
    assert len(Distribution.bernoulli(0.5, 1.0, 1.0)) == 1
    u = Distribution.uniform([3.0, 1.0, 3.0, 2.0])   # a repeated value counts twice
    np.testing.assert_allclose(u.probs, [0.25, 0.25, 0.5], rtol=1e-15)
    x = np.array([2.0, 0.0, 2.0, 2.0, 5.0])
    e = Distribution.from_samples(x)
    np.testing.assert_array_equal(e.atoms, [0.0, 2.0, 5.0])
    np.testing.assert_allclose(e.probs, [0.2, 0.6, 0.2], rtol=1e-15)
    assert e.mean() == pytest.approx(x.mean(), rel=1e-15)
    assert e.var() == pytest.approx(x.var(), rel=1e-14)


def poisson_pmf(k: int, lam: float) -> float:
    return math.exp(k * math.log(lam) - lam - math.lgamma(k + 1))


def poisson_tail(n: int, lam: float) -> float:
    """P(X > n), summed upwards from n + 1 far enough to be exact to round-off."""
    return math.fsum(poisson_pmf(k, lam) for k in range(n + 1, n + 400 + int(10 * lam)))


@pytest.mark.parametrize("lam", [0.05, 1.0, 3.7, 40.0])
@pytest.mark.parametrize("tail", [1e-3, 1e-12])
def test_poisson_pmf_and_truncation(lam, tail):
    d = Distribution.poisson(lam, tail=tail)
    n = int(d.atoms[-1])
    np.testing.assert_array_equal(d.atoms, np.arange(n + 1))
    # n is the smallest integer whose tail mass is below `tail`
    assert poisson_tail(n, lam) < tail <= poisson_tail(n - 1, lam) if n > 0 else poisson_tail(0, lam) < tail
    pmf = np.array([poisson_pmf(k, lam) for k in range(n + 1)])
    np.testing.assert_allclose(d.probs[:-1], pmf[:-1], rtol=1e-11)
    # the tail mass sits on the last atom, so the law is exactly normalized
    assert d.probs[-1] == pytest.approx(pmf[-1] + poisson_tail(n, lam), rel=1e-11)
    assert math.fsum(d.probs) == pytest.approx(1.0, abs=1e-15)
    # truncation error: the CDF is off only at n, by less than the tail; the mean by E[(X - n)_+]
    ks = max(abs(float(d.cdf(k)) - math.fsum(pmf[: k + 1])) for k in range(n + 1))
    assert ks < tail
    shortfall = math.fsum((k - n) * poisson_pmf(k, lam) for k in range(n + 1, n + 400 + int(10 * lam)))
    # rounding the products and their fsum costs at most eps * lam in all, and lam - mean is exact
    # (Sterbenz): the only slack beyond the truncation is a few ulps of lam
    eps = np.finfo(np.float64).eps
    assert lam - math.fsum(d.atoms * d.probs) == pytest.approx(shortfall, rel=1e-6, abs=4 * eps * max(1.0, lam))


def test_poisson_edge_cases_and_large_mean():
    assert Distribution.poisson(0.0) == Distribution.point(0.0)
    d = Distribution.poisson(1e5)
    assert d.mean() == pytest.approx(1e5, rel=1e-12)
    assert d.var() == pytest.approx(1e5, rel=1e-8)
    k = int(round(1e5))
    assert float(d.probs[d.atoms == k][0]) == pytest.approx(poisson_pmf(k, 1e5), rel=1e-9)


@pytest.mark.parametrize("n, p", [(1, 0.3), (20, 0.3), (15, 0.999), (60, 0.01)])
def test_binomial_against_the_formula(n, p):
    d = Distribution.binomial(n, p)
    pmf = np.array([math.comb(n, k) * p ** k * (1 - p) ** (n - k) for k in range(n + 1)])
    keep = pmf > 0
    np.testing.assert_array_equal(d.atoms, np.arange(n + 1)[keep])
    np.testing.assert_allclose(d.probs, pmf[keep], rtol=1e-10, atol=1e-300)


def test_binomial_edge_cases_and_large_n():
    assert Distribution.binomial(0, 0.4) == Distribution.point(0.0)
    assert Distribution.binomial(7, 0.0) == Distribution.point(0.0)
    assert Distribution.binomial(7, 1.0) == Distribution.point(7.0)
    d = Distribution.binomial(100_000, 0.3)
    assert d.mean() == pytest.approx(30_000, rel=1e-12)
    assert d.var() == pytest.approx(100_000 * 0.3 * 0.7, rel=1e-9)


@FAST
@given(st.lists(laws(), min_size=1, max_size=4), st.data())
def test_mixture_is_the_weighted_sum_of_laws(components, data):
    w = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=len(components),
                                    max_size=len(components))))
    assume(w.sum() > 0.1)
    w = w / w.sum()
    m = Distribution.mixture(components, w)
    # compare the CDFs between and outside the atoms, away from merged neighbours
    z = np.unique(np.concatenate([c.atoms for c in components]))
    gaps = np.diff(z)
    x = np.concatenate(([z[0] - 1.0], ((z[:-1] + z[1:]) / 2)[gaps > 100 * tol(m)], [z[-1] + 1.0]))
    expected = sum(wj * c.cdf(x) for wj, c in zip(w, components))
    np.testing.assert_allclose(m.cdf(x), expected, atol=1e-12)
    assert m.mean() == pytest.approx(sum(wj * c.mean() for wj, c in zip(w, components)), abs=tol(m))


# -------------------------------------------------------------------------- operations

def test_affine_maps_and_operators():
    d = Distribution([0.0, 1.0, 3.0], [0.2, 0.3, 0.5])
    assert (d + 2.0) == d.shift(2.0) == (2.0 + d)
    np.testing.assert_array_equal((d + 2.0).atoms, [2.0, 3.0, 5.0])
    assert (3 * d) == d.scale(3) == (d * 3)
    np.testing.assert_array_equal((-2.0 * d).atoms, [-6.0, -2.0, 0.0])
    np.testing.assert_array_equal((-2.0 * d).probs, d.probs[::-1])
    assert d.scale(0.0) == Distribution.point(0.0)
    assert (-d) == d.scale(-1.0)
    assert (d - 1.0) == d.shift(-1.0)
    assert (1.0 - d) == d.scale(-1.0).shift(1.0)
    assert (d / 2.0).allclose(d.scale(0.5))
    assert isinstance(np.float64(2.0) * d, Distribution)   # numpy scalars defer to the class
    assert isinstance(d + np.int64(1), Distribution)
    assert sum([d, d, d]).allclose(d + d + d)
    diff = d - d
    assert diff.mean() == pytest.approx(0.0, abs=1e-15)
    assert diff.var() == pytest.approx(2 * d.var(), rel=1e-14)


def test_exercise_1_5_two_risky_steps():
    """Playing b twice (Example 1.19, Exercise 1.5): W in {0, 2, 4} with probabilities 1/4, 1/2, 1/4."""
    b = Distribution([0.0, 2.0], [0.5, 0.5])
    bb = b + b
    np.testing.assert_array_equal(bb.atoms, [0.0, 2.0, 4.0])
    np.testing.assert_allclose(bb.probs, [0.25, 0.5, 0.25], rtol=1e-15)
    assert bb.prob_at_least(2.0) == pytest.approx(0.75, abs=1e-15)
    assert bb.prob_at_least(3.0) == pytest.approx(0.25, abs=1e-15)


@FAST
@given(laws(integer=True), laws(integer=True))
def test_convolution_equals_enumeration_of_pairs_on_integers(d, e):
    table: dict[float, list[float]] = {}
    for (x, p), (y, q) in itertools.product(zip(d.atoms, d.probs), zip(e.atoms, e.probs)):
        table.setdefault(float(x + y), []).append(p * q)
    keys = sorted(table)
    c = d.convolve(e)
    np.testing.assert_array_equal(c.atoms, keys)
    np.testing.assert_allclose(c.probs, [math.fsum(table[k]) for k in keys], rtol=1e-12)
    assert (d + e) == c
    # off the integers (half-integer atoms) the sort-and-merge path gives the same law
    general = ((d + 0.5) + e) - 0.5
    np.testing.assert_array_equal(general.atoms, c.atoms)
    np.testing.assert_allclose(general.probs, c.probs, rtol=1e-12)


@FAST
@given(laws(integer=False), laws(integer=False))
def test_convolution_of_real_laws_against_enumeration(d, e):
    pairs = [(float(x + y), float(p * q))
             for (x, p), (y, q) in itertools.product(zip(d.atoms, d.probs), zip(e.atoms, e.probs))]
    c = d + e
    t = tol(c)
    assert c.mean() == pytest.approx(d.mean() + e.mean(), abs=t)
    assert c.var() == pytest.approx(d.var() + e.var(), abs=1e3 * t, rel=1e-9)
    # the CDFs agree at every pairwise sum, once moved past the merge tolerance
    for z in {v for v, _ in pairs}:
        assert float(c.cdf(z + 2 * MERGE_RTOL * max(1.0, abs(z)) * 100)) >= brute_cdf(pairs, z) - 1e-12
    assert w1_by_quantiles(c, Distribution([v for v, _ in pairs], [p for _, p in pairs])) <= 10 * t


def best_time(f, repeat: int = 5) -> float:
    """Smallest CPU time of the process over a few runs (less sensitive to other processes)."""
    best = math.inf
    for _ in range(repeat):
        start = time.process_time()
        f()
        best = min(best, time.process_time() - start)
    return best


def test_convolution_of_large_laws_is_fast():
    rng = np.random.default_rng(3)
    d = Distribution(rng.normal(size=1000), rng.dirichlet(np.ones(1000)))
    e = Distribution(rng.normal(size=1000), rng.dirichlet(np.ones(1000)))
    c = d.convolve(e)
    assert c.mean() == pytest.approx(d.mean() + e.mean(), abs=1e-12)
    assert np.all(np.diff(c.atoms) > 0)
    seconds = best_time(lambda: d.convolve(e))
    # 0.1 s; on a loaded machine (shared caches), compare with the one sort that cannot be avoided
    x = rng.normal(size=1_000_000)
    reference = best_time(lambda: np.argsort(x))
    assert seconds < 0.1 or seconds < 4 * reference, (seconds, reference)


def test_map_gives_the_law_of_the_image():
    d = Distribution([-1.0, 0.0, 1.0, 2.0], [0.1, 0.2, 0.3, 0.4])
    sq = d.map(np.square)
    np.testing.assert_array_equal(sq.atoms, [0.0, 1.0, 4.0])
    np.testing.assert_allclose(sq.probs, [0.2, 0.4, 0.4], rtol=1e-15)
    assert d.map(lambda x: 7.0) == Distribution.point(7.0)
    assert d.expected_utility(np.square) == pytest.approx(sq.mean(), rel=1e-15)
    assert d.expected_utility(lambda x: x) == pytest.approx(d.mean(), rel=1e-15)


def dkw_radius(n: int, delta: float) -> float:
    """Dvoretzky-Kiefer-Wolfowitz: P(sup |F_n - F| > r) <= 2 exp(-2 n r^2) = delta."""
    return math.sqrt(math.log(2 / delta) / (2 * n))


@FAST
@given(laws(), st.integers(0, 2**32 - 1))
def test_sample_follows_the_law(d, seed):
    n = 4000
    x = d.sample(n, seed)
    assert x.shape == (n,)
    assert set(np.unique(x)) <= set(d.atoms)
    assert Distribution.from_samples(x).ks_distance(d) <= dkw_radius(n, 1e-9)


def test_sample_is_reproducible_and_matches_probabilities():
    d = Distribution([0.0, 1.0, 5.0], [0.5, 0.3, 0.2])
    a = d.sample(200_000, 11)
    b = d.sample(200_000, np.random.default_rng(11))
    np.testing.assert_array_equal(a, b)
    assert d.sample(0, 1).shape == (0,)
    # chi-square with 2 degrees of freedom: P(chi2 > 30) = exp(-15) < 1e-6
    counts = np.array([(a == v).sum() for v in d.atoms])
    expected = 200_000 * d.probs
    assert np.sum((counts - expected) ** 2 / expected) < 30.0


@FAST
@given(laws(), st.lists(st.floats(-120, 120), min_size=2, max_size=10, unique=True))
def test_projection_preserves_the_mean_and_meets_its_error_bound(d, points):
    grid = np.sort(np.array(points))
    assume(np.min(np.diff(grid)) > 1e-3)
    grid = np.concatenate(([d.min() - 1.0], grid, [d.max() + 1.0]))   # the law lies inside
    grid = np.unique(grid)
    assume(np.min(np.diff(grid)) > 1e-3)
    proj = d.project(grid)
    assert set(proj.atoms) <= set(grid)
    assert proj.mean() == pytest.approx(d.mean(), abs=tol(proj))
    # coupling cost of the split, and the bound by half the largest spacing
    j = np.clip(np.searchsorted(grid, d.atoms, side="right") - 1, 0, grid.size - 2)
    h = grid[j + 1] - grid[j]
    w = (d.atoms - grid[j]) / h
    coupling = float(np.sum(d.probs * 2 * w * (1 - w) * h))
    distance = d.wasserstein1(proj)
    assert distance <= coupling + tol(proj)
    assert distance <= 0.5 * np.max(np.diff(grid)) + tol(proj)


def test_projection_hand_case_and_outside_mass():
    d = Distribution([0.25, 1.0, -3.0, 7.0], [0.4, 0.2, 0.1, 0.3])
    proj = d.project([0.0, 1.0, 2.0])
    # 0.25 -> 0.3 at 0 and 0.1 at 1; -3 -> 0; 7 -> 2
    np.testing.assert_array_equal(proj.atoms, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(proj.probs, [0.4, 0.3, 0.3], rtol=1e-14)
    assert d.project([4.0]) == Distribution.point(4.0)


# -------------------------------------------------------------------- moments and CDF

def test_example_1_19_safe_or_risky():
    a = Distribution.point(1.0)
    b = Distribution([0.0, 2.0], [0.5, 0.5])
    assert a.mean() == b.mean() == 1.0
    assert a.var() == 0.0 and b.var() == 1.0 and b.std() == 1.0
    assert b.cdf(0.0) == 0.5            # a zero return has probability 1/2 under b
    assert b.quantile(0.5) == 0.0       # the lower median of b
    assert a.quantile(0.5) == 1.0
    assert b.cvar(0.5) == 0.0
    assert a.cvar(0.5) == 1.0
    assert a.prob_at_least(1.0) == 1.0 and b.prob_at_least(1.0) == 0.5
    assert a.prob_at_least(2.0) == 0.0 and b.prob_at_least(2.0) == 0.5


def test_moments_and_extremes():
    d = Distribution([-1.0, 2.0, 4.0], [0.5, 0.25, 0.25])
    assert d.moment(0) == 1.0
    assert d.moment(1) == pytest.approx(d.mean(), rel=1e-15) == pytest.approx(1.0)
    assert d.moment(2) == pytest.approx(0.5 + 1.0 + 4.0)
    assert d.moment(3.0) == pytest.approx(-0.5 + 2.0 + 16.0)
    assert d.var() == pytest.approx(d.moment(2) - d.mean() ** 2, rel=1e-14)
    assert (d.min(), d.max()) == (-1.0, 4.0)


def test_cdf_and_tail_are_vectorized_and_exact_at_atoms():
    d = Distribution([0.0, 1.0, 3.0], [0.2, 0.3, 0.5])
    x = np.array([[-1.0, 0.0, 0.5], [1.0, 3.0, np.inf]])
    np.testing.assert_allclose(d.cdf(x), [[0.0, 0.2, 0.2], [0.5, 1.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(d.prob_at_least(x), [[1.0, 1.0, 0.8], [0.8, 0.5, 0.0]], atol=1e-15)
    assert isinstance(d.cdf(0.5), float) and d.cdf(-np.inf) == 0.0
    # a tiny upper tail is not lost to cancellation
    tiny = Distribution([0.0, 1.0], [1.0 - 1e-20, 1e-20])
    assert tiny.prob_at_least(1.0) == 1e-20


# --------------------------------------------------------------------------- quantiles

@FAST
@given(laws(), levels)
def test_quantile_is_the_lower_generalized_inverse(d, tau):
    q = d.quantile(tau)
    assert q in d.atoms
    assert d.cdf(q) >= tau - QUANTILE_TOL                   # F(q(tau)) >= tau
    below = d.atoms[d.atoms < q]
    if below.size:
        assert d.cdf(below[-1]) < tau                         # F(x) < tau for every x < q(tau)
    cum = np.cumsum(d.probs)
    if np.min(np.abs(cum - tau)) > 1e-10:                    # away from ties with a cumulative sum
        assert q == brute_quantile(d, tau)
    assert d.value_at_risk(tau) == q


def test_quantile_is_vectorized_and_guards_round_off():
    d = Distribution(np.arange(10.0), [0.1] * 10)
    # np.cumsum gives 0.7999999999999999 for F(7), mathematically 0.8
    assert d.quantile(0.8) == 7.0
    assert d.cvar(0.8) == pytest.approx(3.5, rel=1e-14)
    np.testing.assert_array_equal(d.quantile([0.05, 0.1, 0.15, 1.0]), [0.0, 0.0, 1.0, 9.0])
    assert d.quantile(np.array([[0.5]])).shape == (1, 1)
    assert isinstance(d.quantile(0.5), float)


# ------------------------------------------------------------------------------- CVaR

def test_cvar_hand_computation_with_a_split_atom():
    d = Distribution([0.0, 1.0, 3.0], [0.2, 0.3, 0.5])
    # alpha = 0.4: mass 0.2 at 0 and 0.2 of the atom 1 -> 0.2 / 0.4
    assert d.cvar(0.4) == pytest.approx(0.5, rel=1e-14)
    # alpha = 0.6: 0.2 at 0, 0.3 at 1 and 0.1 of the atom 3 -> (0.3 + 0.3) / 0.6
    assert d.cvar(0.6) == pytest.approx(1.0, rel=1e-14)
    assert d.cvar(0.1) == 0.0
    assert d.cvar(1.0) == d.mean() == pytest.approx(1.8)
    np.testing.assert_allclose(d.cvar([0.4, 0.6, 1.0]), [0.5, 1.0, 1.8], rtol=1e-14)


def cvar_rockafellar_uryasev(d: Distribution, alpha: float) -> float:
    """max over z of z - E[(z - X)_+] / alpha, attained at an atom (the objective is piecewise linear)."""
    z = d.atoms[:, None]
    return float(np.max(z[:, 0] - np.sum(d.probs * np.maximum(z - d.atoms, 0.0), axis=1) / alpha))


@FAST
@given(laws(), levels)
def test_cvar_variational_formula_and_order(d, alpha):
    t = tol(d)
    c = d.cvar(alpha)
    assert c == pytest.approx(cvar_rockafellar_uryasev(d, alpha), abs=10 * t)
    assert d.min() <= d.evar(alpha) + t
    assert d.evar(alpha) <= c + t
    assert c <= d.value_at_risk(alpha) + t
    assert c <= d.mean() + t


@FAST
@given(laws())
def test_cvar_is_monotone_and_its_integral_convex_in_alpha(d):
    a = np.linspace(0.01, 1.0, 100)
    c = d.cvar(a)
    t = tol(d)
    assert np.all(np.diff(c) >= -t)
    assert c[-1] == d.mean()
    # alpha * cvar(alpha) = integral of the quantile function from 0 to alpha: convex
    g = a * c
    assert np.all(g[2:] - 2 * g[1:-1] + g[:-2] >= -10 * t)


def test_cvar_is_not_concave_in_alpha():
    """The brief asked for concavity in alpha; it fails, e.g. for b of Example 1.19 at alpha = 1/2."""
    b = Distribution([0.0, 2.0], [0.5, 0.5])
    left, mid, right = b.cvar([0.4, 0.5, 0.6])
    assert mid < (left + right) / 2     # cvar = 0 up to 1/2, then 2 - 1/alpha


@FAST
@given(laws(max_atoms=5), laws(max_atoms=5), levels)
def test_cvar_is_superadditive_on_independent_sums(d, e, alpha):
    """CVaR of gains is concave and positively homogeneous, hence superadditive."""
    assert (d + e).cvar(alpha) >= d.cvar(alpha) + e.cvar(alpha) - tol(d, e, d + e)


# -------------------------------------------------------------------- entropic and EVaR

def test_entropic_special_values_and_two_point_closed_form():
    b = Distribution([0.0, 10.0], [0.6, 0.4])
    assert b.entropic(0.0) == b.mean()
    assert b.entropic(-np.inf) == 0.0 and b.entropic(np.inf) == 10.0
    for beta in [-1e3, -3.0, -1e-3, 1e-3, 0.5, 1e3]:
        # (1/beta) log(0.6 + 0.4 e^{10 beta}), rearranged by hand to avoid overflow
        if beta > 0:
            expected = 10.0 + math.log(0.4 + 0.6 * math.exp(-10 * beta)) / beta
        else:
            expected = math.log(0.6 + 0.4 * math.exp(10 * beta)) / beta
        assert b.entropic(beta) == pytest.approx(expected, rel=1e-12, abs=1e-12)
    big = Distribution([1e3, 2e3], [0.5, 0.5])   # exp(1e3 * 2e3) would overflow
    assert big.entropic(1e3) == pytest.approx(2e3 + math.log(0.5) / 1e3, rel=1e-14)
    assert big.entropic(-1e3) == pytest.approx(1e3 - math.log(0.5) / 1e3, rel=1e-14)


@FAST
@given(laws())
def test_entropic_is_monotone_with_limits(d):
    betas = np.concatenate((-np.logspace(3, -6, 40), [0.0], np.logspace(-6, 3, 40)))
    values = np.array([d.entropic(b) for b in betas])
    t = tol(d)
    assert np.all(np.diff(values) >= -t)
    assert np.all(values[betas < 0] <= d.mean() + t) and np.all(values[betas > 0] >= d.mean() - t)
    # min <= entropic(-b) <= min - log P(X = min) / b, and symmetrically at the top
    for b in [1.0, 10.0, 1e3]:
        assert d.min() - t <= d.entropic(-b) <= d.min() - math.log(d.probs[0]) / b + t
        assert d.max() + math.log(d.probs[-1]) / b - t <= d.entropic(b) <= d.max() + t
    # near 0: mean + beta var / 2, up to a third-cumulant term bounded by range^3 beta^2
    spread = d.max() - d.min()
    for beta in [-1e-7, 1e-7, 1e-12]:
        assert abs(d.entropic(beta) - d.mean() - beta * d.var() / 2) <= beta ** 2 * spread ** 3 + t * 1e-3


def evar_bernoulli_dual(p: float, alpha: float) -> float:
    """EVaR of Bernoulli(p) on {0, 1}: min q subject to KL(Ber(q) || Ber(p)) <= -log(alpha), by bisection."""
    c = -math.log(alpha)

    def kl(q):
        first = q * math.log(q / p) if q > 0 else 0.0
        return first + (1 - q) * math.log((1 - q) / (1 - p))

    if kl(0.0) <= c:
        return 0.0
    lo, hi = 0.0, p        # kl decreases on [0, p]
    for _ in range(200):
        mid = (lo + hi) / 2
        if kl(mid) > c:
            lo = mid
        else:
            hi = mid
    return hi


@pytest.mark.parametrize("p", [0.3, 0.7, 0.999])
@pytest.mark.parametrize("alpha", [0.0005, 0.05, 0.4, 0.9, 0.999])
def test_evar_of_a_bernoulli_against_grid_search_and_duality(p, alpha):
    d = Distribution.bernoulli(p)
    ev = d.evar(alpha)
    beta = -np.logspace(-5, 5, 200_001)
    objective = np.log1p(p * np.expm1(beta)) / beta - math.log(alpha) / beta
    best = float(np.max(objective))
    assert ev >= best - 1e-12            # evar is the supremum over beta < 0
    if alpha > 1 - p:
        assert ev <= best + 1e-6         # attained inside the grid, which comes close to it
    else:
        assert ev == 0.0 and best > -1e-3    # alpha <= P(X = min): the sup is the limit beta -> -inf
    assert ev == pytest.approx(evar_bernoulli_dual(p, alpha), abs=1e-11)


def test_evar_special_cases():
    d = Distribution([-2.0, 0.0, 5.0], [0.1, 0.6, 0.3])
    assert d.evar(1.0) == d.mean()
    assert d.evar(0.1) == -2.0 and d.evar(0.01) == -2.0    # alpha <= P(X = min)
    assert d.min() < d.evar(0.1000001) < d.evar(0.5) < d.evar(0.99) < d.mean()
    assert Distribution.point(3.0).evar(0.3) == 3.0
    # scale equivariance and translation: EVaR(aX + c) = a EVaR(X) + c for a > 0
    assert (2.0 * d + 1.0).evar(0.4) == pytest.approx(2.0 * d.evar(0.4) + 1.0, rel=1e-12)


@FAST
@given(laws(), levels, st.floats(-50.0, -1e-3))
def test_evar_dominates_every_entropic_bound(d, alpha, beta):
    assert d.evar(alpha) >= d.entropic(beta) - math.log(alpha) / beta - tol(d)


@FAST
@given(laws(), levels, levels)
def test_evar_is_monotone_in_alpha(d, a1, a2):
    lo, hi = sorted((a1, a2))
    assert d.evar(lo) <= d.evar(hi) + tol(d)


# ----------------------------------------------------------------- distances and I/O

@FAST
@given(laws(), laws())
def test_wasserstein_and_ks_against_direct_formulas(d, e):
    assert d.wasserstein1(e) == pytest.approx(w1_by_quantiles(d, e), abs=tol(d, e))
    assert d.wasserstein1(e) == pytest.approx(e.wasserstein1(d), abs=tol(d, e))
    z = np.union1d(d.atoms, e.atoms)
    brute = max(abs(brute_cdf(list(zip(d.atoms, d.probs)), x) - brute_cdf(list(zip(e.atoms, e.probs)), x))
                for x in z)
    assert d.ks_distance(e) == pytest.approx(brute, abs=1e-12)
    assert d.wasserstein1(d) == 0.0 and d.ks_distance(d) == 0.0


def test_distances_hand_values():
    assert Distribution.point(1.0).wasserstein1(Distribution.point(3.5)) == 2.5
    b = Distribution([0.0, 2.0], [0.5, 0.5])
    assert Distribution.point(1.0).wasserstein1(b) == 1.0
    assert Distribution.point(1.0).ks_distance(b) == 0.5


def test_allclose():
    d = Distribution([0.0, 1.0, 3.0], [0.2, 0.3, 0.5])
    assert d.allclose(d)
    assert d.allclose(d.shift(1e-12)) and d.shift(1e-12).allclose(d)
    assert d.shift(-1e-12).allclose(d) and d.allclose(d.shift(-1e-12))
    assert not d.allclose(d.shift(1e-6))
    assert d.allclose(Distribution([0.0, 1.0, 3.0], [0.2 + 1e-12, 0.3, 0.5 - 1e-12]))
    assert not d.allclose(Distribution([0.0, 1.0, 3.0], [0.2 + 1e-6, 0.3, 0.5 - 1e-6]))
    extra = Distribution.mixture([d, Distribution.point(10.0)], [1 - 1e-12, 1e-12])
    assert len(extra) == 4 and d.allclose(extra) and extra.allclose(d)
    assert not d.allclose(Distribution.point(d.mean()))


@FAST
@given(laws())
def test_dict_and_json_round_trip_is_exact(d):
    again = Distribution.from_dict(json.loads(json.dumps(d.to_dict())))
    assert again == d
    assert pickle.loads(pickle.dumps(d)) == d
    assert hash(again) == hash(d)
    assert isinstance(d.to_dict()["atoms"], list) and isinstance(d.to_dict()["probs"][0], float)


def test_repr_is_short():
    assert repr(Distribution([0.0, 2.0], [0.5, 0.5])) == "Distribution(2 atoms, mean 1; {0: 0.5, 2: 0.5})"
    text = repr(Distribution.uniform(np.arange(1000.0)))
    assert len(text) < 200 and "1000 atoms" in text and "..." in text


def test_merge_close_values_groups_like_a_plain_loop():
    from course.distribution import merge_close_values

    rng = np.random.default_rng(7)
    values = np.concatenate([rng.integers(-5, 6, 200) + rng.choice([0.0, 1e-12, -1e-12, 0.3], 200),
                             [2.0 + 0.4e-9, 2.0 + 0.8e-9]])  # a chain of gaps below the tolerance
    reps, index = merge_close_values(values)
    # independent truth: walk the sorted values once, opening a group at each gap above tol
    tol = 1e-9 * max(1.0, np.abs(values).max())
    ordered = sorted(values)
    groups = [[ordered[0]]]
    for x in ordered[1:]:
        (groups[-1].append(x) if x - groups[-1][-1] <= tol else groups.append([x]))
    np.testing.assert_array_equal(reps, [g[0] for g in groups])
    for v, i in zip(values, index):
        assert any(v == x for x in groups[i])
