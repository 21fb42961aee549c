"""Bandit algorithms (Chapter 13) against closed forms, published bounds and Monte Carlo truths.

Monte Carlo tolerances use the standard error over the independent runs (z = 4, a false alarm
probability below 1e-4 per check under a normal approximation); the seeds are fixed.  The
long runs are shared through module-scoped fixtures.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from course import bandits
from course.bandits import (KLUCB, UCB1, BanditAlgorithm, DecayingEpsilonGreedy, EpsilonGreedy,
                            RegretCurves, ThompsonSampling, bernoulli_kl, kl_ucb_index, kl_upper_confidence,
                            lai_robbins_constant, regret_curves, run_bandit, ucb1_index,
                            ucb1_regret_bound)
from course.examples.treatments import BanditEnvironment

MEANS = np.array([0.5, 0.4, 0.3])
GAPS = MEANS.max() - MEANS
T_LONG, RUNS = 10_000, 200
Z = 4.0


def kl_scalar(p, q):
    """kl(p, q) for one pair, written out with the conventions 0 log 0 = 0."""
    out = 0.0
    if p > 0:
        out += math.inf if q == 0 else p * math.log(p / q)
    if p < 1:
        out += math.inf if q == 1 else (1 - p) * math.log((1 - p) / (1 - q))
    return out


def bisection_index(p, d, steps=200):
    """Largest q in [p, 1] with kl(p, q) <= d, by bisection on the increasing branch."""
    lo, hi = p, 1.0
    for _ in range(steps):
        mid = (lo + hi) / 2
        if kl_scalar(p, mid) <= d:
            lo = mid
        else:
            hi = mid
    return lo


@pytest.fixture(scope="module")
def klucb_run():
    return run_bandit(KLUCB(), MEANS, T_LONG, RUNS, 11)


@pytest.fixture(scope="module")
def greedy_run():
    return run_bandit(EpsilonGreedy(0.1), MEANS, T_LONG, RUNS, 11)


def log_fit(curve, lo, hi, n=25):
    """Least-squares fit of curve[T - 1] ~ a + b log T on log-spaced T; returns (a, b, r2)."""
    T = np.unique(np.geomspace(lo, hi, n).astype(int))
    y = curve[T - 1]
    b, a = np.polyfit(np.log(T), y, 1)
    residual = y - (a + b * np.log(T))
    return a, b, 1 - residual.var() / y.var()


# --------------------------------------------------------------------------- divergences and indices

def test_bernoulli_kl_matches_the_definition_and_its_edge_cases():
    rng = np.random.default_rng(0)
    p, q = rng.random(500), rng.random(500)
    expected = [kl_scalar(a, b) for a, b in zip(p, q)]
    np.testing.assert_allclose(bernoulli_kl(p, q), expected, rtol=1e-12)
    np.testing.assert_array_equal(bernoulli_kl(p, p), 0.0)
    np.testing.assert_allclose(bernoulli_kl(0.0, q), -np.log1p(-q), rtol=1e-12)
    np.testing.assert_allclose(bernoulli_kl(1.0, q), -np.log(q), rtol=1e-12)
    assert bernoulli_kl(0.3, 0.0) == np.inf and bernoulli_kl(0.3, 1.0) == np.inf
    assert bernoulli_kl(0.0, 0.0) == 0.0 and bernoulli_kl(1.0, 1.0) == 0.0


def test_kl_index_solves_the_kl_equation():
    # kl(p_hat, q) = log(t) / n on the branch q >= p_hat, and q is the largest such point
    rng = np.random.default_rng(1)
    p = np.round(rng.random(400), 3)
    p[:20], p[20:40] = 0.0, 1.0
    n = rng.integers(1, 2000, 400)
    t = 12_345
    q = kl_ucb_index(p, n, t)
    d = np.log(t) / n
    assert np.all(q >= p) and np.all(q <= 1)
    np.testing.assert_array_equal(q[20:40], 1.0)
    interior = q < 1 - 1e-6
    assert interior.sum() > 300
    got = np.array([kl_scalar(a, b) for a, b in zip(p[interior], q[interior])])
    np.testing.assert_allclose(got, d[interior], rtol=1e-9, atol=1e-13)
    # maximality: a slightly larger q already exceeds the budget
    above = np.array([kl_scalar(a, min(b + 1e-7, 1.0)) for a, b in zip(p[interior], q[interior])])
    assert np.all(above > d[interior])
    # an independent solver: bisection
    for i in np.flatnonzero(interior)[:60]:
        assert q[i] == pytest.approx(bisection_index(p[i], d[i]), abs=1e-11)


def test_kl_index_special_cases():
    assert kl_ucb_index(0.4, 0, 100) == np.inf                     # never pulled
    assert kl_ucb_index(0.4, 5, 1) == 0.4                           # log 1 = 0: no exploration bonus
    assert kl_ucb_index(0.0, 3, 50) == pytest.approx(-np.expm1(-np.log(50) / 3), rel=1e-12)
    np.testing.assert_array_equal(kl_upper_confidence([0.2, 0.7], [0.0, np.inf]), [0.2, 1.0])
    # the log log t term enlarges the budget
    assert kl_ucb_index(0.3, 10, 1000, c=3.0) > kl_ucb_index(0.3, 10, 1000)
    budget = np.log(1000) + 3 * np.log(np.log(1000))
    assert kl_scalar(0.3, float(kl_ucb_index(0.3, 10, 1000, c=3.0))) == pytest.approx(budget / 10, rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(1e-9, 30.0))
def test_kl_upper_confidence_is_the_boundary_of_the_budget(p, d):
    q = float(kl_upper_confidence(p, d))
    assert p <= q <= 1.0
    if q == 1.0:
        return
    # rounding q to a double moves kl by up to about eps / (1 - q)
    slack = 1e-9 * d + 4 * np.finfo(float).eps / (1 - q)
    assert kl_scalar(p, q) <= d + slack
    assert kl_scalar(p, min(1.0, q + 1e-6 * (1 - q) + 1e-12)) >= d - slack


def test_ucb1_index_formula():
    np.testing.assert_allclose(ucb1_index([0.2, 0.5], [4, 9], 100), [0.2 + np.sqrt(2 * np.log(100) / 4),
                                                                    0.5 + np.sqrt(2 * np.log(100) / 9)])
    assert ucb1_index(0.5, 0, 100) == np.inf


def test_lai_robbins_constant_by_hand():
    # two arms: Delta / kl(mu, mu*)
    expected = 0.1 / kl_scalar(0.8, 0.9)
    assert lai_robbins_constant([0.9, 0.8]) == pytest.approx(expected, rel=1e-12)
    expected = sum((0.5 - m) / kl_scalar(m, 0.5) for m in (0.4, 0.3))
    assert lai_robbins_constant(MEANS) == pytest.approx(expected, rel=1e-12)
    assert lai_robbins_constant([0.3, 0.3]) == 0.0                  # no suboptimal arm
    assert lai_robbins_constant([1.0, 0.5]) == 0.0                  # one failure rules the arm out


def test_ucb1_bound_formula():
    got = ucb1_regret_bound([0.9, 0.8, 0.5], [1, 1000])
    np.testing.assert_allclose(got, [(1 + np.pi ** 2 / 3) * 0.5,
                                     8 * np.log(1000) * (1 / 0.1 + 1 / 0.4) + (1 + np.pi ** 2 / 3) * 0.5])


# --------------------------------------------------------------------------- the driver

def test_run_bandit_bookkeeping():
    run = run_bandit(UCB1(), MEANS, 500, 40, 3)
    assert run.arms.shape == run.rewards.shape == run.regret.shape == (40, 500)
    assert np.all(run.counts.sum(axis=1) == 500)
    counts, sums = run.statistics(500)
    np.testing.assert_array_equal(counts, run.counts)
    np.testing.assert_allclose(sums, run.sums)
    # pseudo-regret = sum_a Delta_a N_a(t), at every t
    for t in (1, 3, 77, 500):
        np.testing.assert_allclose(run.regret[:, t - 1], run.statistics(t)[0] @ GAPS, atol=1e-9)
    assert set(np.unique(run.rewards)) <= {0.0, 1.0}
    # the index algorithms try every arm once first
    np.testing.assert_array_equal(np.sort(run.arms[:, :3], axis=1), np.tile(np.arange(3), (40, 1)))
    np.testing.assert_allclose(run.realized_regret[:, -1], 500 * 0.5 - run.rewards.sum(axis=1))
    # the band is mean -/+ z s / sqrt(R), with s the sample standard deviation over the runs
    lo, hi = run.regret_band(z=2.5)
    mean = run.regret.sum(axis=0) / 40
    s = np.sqrt(((run.regret - mean) ** 2).sum(axis=0) / 39)
    np.testing.assert_allclose(lo, mean - 2.5 * s / np.sqrt(40), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(hi, mean + 2.5 * s / np.sqrt(40), rtol=1e-12, atol=1e-12)


def test_outcomes_have_the_arm_means():
    # each arm's outcomes are Bernoulli(mu_a): pooled frequency within Z standard errors
    run = run_bandit(EpsilonGreedy(1.0), MEANS, 2000, 50, 4)       # uniform pulls
    for a, mu in enumerate(MEANS):
        x = run.rewards[run.arms == a]
        assert abs(x.mean() - mu) <= Z * np.sqrt(mu * (1 - mu) / x.size)


def test_same_seed_same_run_and_environment_option():
    a = run_bandit(ThompsonSampling(), MEANS, 300, 10, 5)
    b = run_bandit(ThompsonSampling(), MEANS, 300, 10, np.random.default_rng(5))
    np.testing.assert_array_equal(a.arms, b.arms)
    env = BanditEnvironment(MEANS, 6, kind="beta", concentration=3.0)
    run = run_bandit(KLUCB(), env, 200, 8, 7)
    assert np.all((run.rewards > 0) & (run.rewards < 1))


# --------------------------------------------------------------------------- regret

def test_klucb_regret_grows_logarithmically(klucb_run):
    curve = klucb_run.mean_regret
    C = lai_robbins_constant(MEANS)
    a, b, r2 = log_fit(curve, 300, T_LONG)
    assert r2 >= 0.98
    assert C / 2 <= b <= 2 * C                     # the slope is that of the Lai-Robbins bound, within 2
    # a straight line in T fits far worse, and ten times more pulls multiply the regret by less than
    # sqrt(10), the factor of a sqrt(T) growth (a linear regret would be multiplied by 10)
    T = np.unique(np.geomspace(300, T_LONG, 25).astype(int))
    slope, intercept = np.polyfit(T, curve[T - 1], 1)
    r2_linear = 1 - (curve[T - 1] - intercept - slope * T).var() / curve[T - 1].var()
    assert r2_linear < r2 - 0.05
    assert curve[T_LONG - 1] / curve[T_LONG // 10 - 1] < np.sqrt(10)   # slower than sqrt(T), let alone T


def test_klucb_beats_constant_epsilon_greedy(klucb_run, greedy_run):
    diff = greedy_run.regret[:, -1] - klucb_run.regret[:, -1]
    se = np.sqrt(greedy_run.regret[:, -1].var() / RUNS + klucb_run.regret[:, -1].var() / RUNS)
    assert diff.mean() > Z * se
    assert klucb_run.mean_regret[-1] < 0.6 * greedy_run.mean_regret[-1]


def test_constant_epsilon_greedy_regret_is_linear(greedy_run):
    # every pull explores with probability epsilon, and an exploring pull costs mean(Delta) on
    # average: E[regret increments] >= epsilon * mean(Delta) per pull, so the regret is linear
    eps, half = 0.1, T_LONG // 2
    gain = greedy_run.regret[:, -1] - greedy_run.regret[:, half - 1]
    rate = eps * GAPS.mean()
    assert gain.mean() >= rate * half - Z * gain.std() / np.sqrt(RUNS)
    # and each arm is pulled at rate at least epsilon / K
    counts = greedy_run.counts.mean(axis=0)
    assert np.all(counts >= eps * T_LONG / 3 - Z * np.sqrt(T_LONG))


def test_ucb1_regret_below_its_finite_time_bound():
    T, R = 5000, 100
    run = run_bandit(UCB1(), MEANS, T, R, 8)
    t = np.arange(1, T + 1)
    upper = run.mean_regret + Z * run.regret.std(axis=0) / np.sqrt(R)
    assert np.all(run.mean_regret <= ucb1_regret_bound(MEANS, t))
    assert np.all(upper <= ucb1_regret_bound(MEANS, t))
    # the per-arm statement behind the bound: E[N_a(T)] <= 8 log T / Delta_a^2 + 1 + pi^2 / 3
    for a in (1, 2):
        assert run.counts[:, a].mean() <= 8 * np.log(T) / GAPS[a] ** 2 + 1 + np.pi ** 2 / 3


def test_decaying_epsilon_greedy_rate():
    alg = DecayingEpsilonGreedy(c=2.0, gap=0.2)
    assert alg.rate(0, 3) == 1.0
    assert alg.rate(100, 3) == 1.0                                   # 2 * 3 / (0.04 * 100) > 1
    assert alg.rate(1000, 3) == pytest.approx(2 * 3 / (0.04 * 1000))
    run = run_bandit(alg, MEANS, 3000, 30, 9)
    # the exploration budget up to T is sum_t min(1, cK / (gap^2 t)), about cK/gap^2 (1 + log(...)):
    # the regret after the first phase grows much slower than epsilon-greedy's linear rate
    late = run.mean_regret[-1] - run.mean_regret[1499]
    assert late < 0.1 * GAPS.mean() * 1500


# --------------------------------------------------------------------------- Thompson sampling

def test_thompson_posterior_means_converge():
    T, R = 5000, 100
    alg = ThompsonSampling()
    run = run_bandit(alg, MEANS, T, R, 10)
    errors = {}
    for t in (100, T):
        counts, sums = run.statistics(t)
        post = alg.posterior_means(counts, sums)
        np.testing.assert_allclose(post, (sums + 1) / (counts + 2))     # Beta(1 + S, 1 + N - S) mean
        errors[t] = np.sqrt(((post - MEANS) ** 2).mean(axis=0))         # RMS error per arm
        if t == T:
            # the best arm is pulled almost always: its error is that of a mean of ~T draws
            n_best = counts[:, 0].mean()
            assert n_best > 0.9 * T
            assert errors[t][0] <= 2 * np.sqrt(0.25 / n_best) + 1 / n_best
            # every arm keeps being sampled (on the order of log T times for the others)
            assert counts.min() >= 5
    assert np.all(errors[T] < errors[100])
    # and the regret is logarithmic, below KL-UCB's constant slope bound at this horizon
    assert run.mean_regret[-1] < 2 * lai_robbins_constant(MEANS) * np.log(T)


# --------------------------------------------------------------------------- errors

def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="epsilon must be a probability"):
        EpsilonGreedy(1.5)
    with pytest.raises(ValueError, match="gap must lie in"):
        DecayingEpsilonGreedy(gap=0.0)
    with pytest.raises(ValueError, match="exploration must be nonnegative"):
        UCB1(-1.0)
    with pytest.raises(ValueError, match="c must be nonnegative"):
        KLUCB(c=-1)
    with pytest.raises(ValueError, match="prior parameters must be positive"):
        ThompsonSampling((0.0, 1.0))
    with pytest.raises(ValueError, match="means must lie in"):
        run_bandit(UCB1(), [0.5, 1.2], 10, 2, 0)
    with pytest.raises(ValueError, match="horizon must be a positive integer"):
        run_bandit(UCB1(), MEANS, 0, 2, 0)
    with pytest.raises(ValueError, match="runs must be a positive integer"):
        run_bandit(UCB1(), MEANS, 10, 2.5, 0)
    with pytest.raises(ValueError, match="algorithm must be a BanditAlgorithm"):
        run_bandit("ucb", MEANS, 10, 2, 0)
    with pytest.raises(ValueError, match="level must be a nonnegative"):
        kl_upper_confidence(0.5, -1.0)
    with pytest.raises(ValueError, match="p_hat must lie in"):
        kl_upper_confidence(1.5, 1.0)
    with pytest.raises(ValueError, match="counts must be nonnegative"):
        kl_ucb_index(0.5, -1, 10)
    with pytest.raises(ValueError, match="t must be at least 1"):
        ucb1_regret_bound(MEANS, 0)
    with pytest.raises(ValueError, match="t must be an integer in"):
        run_bandit(UCB1(), MEANS, 10, 2, 0).statistics(11)

    class Broken(BanditAlgorithm):
        def select(self, t, counts, sums, rng):
            return np.zeros(counts.shape[0] + 1, dtype=int)

    with pytest.raises(ValueError, match="returned arms of shape"):
        run_bandit(Broken(), MEANS, 5, 3, 0)


# --------------------------------------------------------------------------- regret_curves


ALGORITHMS = [EpsilonGreedy(0.1), DecayingEpsilonGreedy(5.0, 0.2), UCB1(), KLUCB(), ThompsonSampling()]


@pytest.mark.parametrize("algorithm, means", [(a, [0.5, 0.4, 0.2]) for a in ALGORITHMS]
                         + [(ThompsonSampling(), [0.6, 0.45])], ids=lambda x: getattr(type(x), "__name__", None))
def test_regret_curves_of_one_problem_are_those_of_run_bandit(algorithm, means):
    """Through select (any arms, or Thompson sampling), the same seed gives run_bandit's curves exactly."""
    assert not (len(means) == 2 and type(algorithm) in bandits._TWO_ARM_RULES)
    curves = regret_curves(algorithm, means, 200, 40, rng=11)
    run = run_bandit(algorithm, means, 200, 40, rng=11)
    lower, upper = run.regret_band()
    assert curves.mean.shape == curves.lower.shape == curves.upper.shape == (1, 200)
    np.testing.assert_allclose(curves.mean[0], run.mean_regret, rtol=0, atol=1e-12)
    np.testing.assert_allclose(curves.lower[0], lower, rtol=0, atol=1e-12)
    np.testing.assert_allclose(curves.upper[0], upper, rtol=0, atol=1e-12)


@pytest.mark.parametrize("algorithm", [EpsilonGreedy(0.0), UCB1(), UCB1(0.5), KLUCB(), KLUCB(3.0)],
                         ids=lambda a: repr(a))
def test_two_arm_rules_choose_the_arm_of_select(algorithm):
    """Each two-arm rule picks select's arm wherever the two indices differ (unseen, 0 and 1 means too)."""
    rng = np.random.default_rng(3)
    rule = bandits._TWO_ARM_RULES[type(algorithm)]
    for t, low in [(0, 0), (1, 0), (2, 0), (3, 1), (10, 0), (10, 1), (80, 1), (5000, 1)]:
        counts = rng.integers(low, 40, size=(4000, 2))                  # low 1: every arm seen
        sums = np.floor(rng.random((4000, 2)) * (counts + 1))          # from 0 to all successes
        index = {EpsilonGreedy: lambda: bandits._empirical_means(counts, sums, np.inf),
                 UCB1: lambda: ucb1_index(bandits._empirical_means(counts, sums, 0.0), counts, t,
                                          algorithm.exploration),
                 KLUCB: lambda: kl_ucb_index(np.clip(bandits._empirical_means(counts, sums, 0.0), 0, 1),
                                             counts, t, algorithm.c)}[type(algorithm)]()
        untied = index[:, 0] != index[:, 1]
        assert untied.mean() > 0.5
        chosen = algorithm.select(t, counts, sums, rng)
        one = rule(algorithm, t, counts.T.astype(np.float64), sums.T.copy(), rng)
        np.testing.assert_array_equal(one[untied], chosen[untied] == 1)


@pytest.mark.parametrize("algorithm", ALGORITHMS, ids=lambda a: type(a).__name__)
def test_regret_curves_agree_with_run_bandit(algorithm):
    """The two-arm batch has the law of run_bandit: mean regrets within four standard errors."""
    problems = np.array([[0.6, 0.45], [0.3, 0.0], [0.2, 0.9]])
    curves = regret_curves(algorithm, problems, 300, 200, rng=5)
    assert isinstance(curves, RegretCurves)
    assert curves.mean.shape == curves.lower.shape == curves.upper.shape == (3, 300)
    assert np.all(np.diff(curves.mean, axis=1) >= -1e-12)            # regret never decreases
    np.testing.assert_allclose(curves.mean - curves.lower, curves.upper - curves.mean)
    for k, means in enumerate(problems):
        run = run_bandit(algorithm, means, 300, 200, rng=6)
        sd_curves = (curves.upper[k, -1] - curves.mean[k, -1]) / 1.96 * math.sqrt(200)
        se = math.hypot(run.regret[:, -1].std(ddof=1), sd_curves) / math.sqrt(200)
        assert abs(curves.mean[k, -1] - run.mean_regret[-1]) <= 4 * se, (means, curves.mean[k, -1],
                                                                         run.mean_regret[-1])


def test_regret_curves_on_a_deterministic_bandit():
    """One run, outcomes 1 and 0: UCB1's two-arm rule makes run_bandit's pulls, with a band of width 0."""
    exact = regret_curves(UCB1(), [[1.0, 0.0]], 50, 1, rng=0)
    run = run_bandit(UCB1(), [1.0, 0.0], 50, 1, rng=0)
    # the first two pulls try both arms, in either order; from then on nothing is random
    np.testing.assert_array_equal(exact.mean[0, 1:], run.regret[0, 1:])
    assert exact.mean[0, 1] == 1.0 and 1 < exact.mean[0, -1] < 25
    assert np.all(exact.lower == exact.mean) and np.all(exact.upper == exact.mean)
    same = regret_curves(UCB1(), [[0.6, 0.4], [0.5, 0.45]], 100, 20, rng=1)
    again = regret_curves(UCB1(), [[0.6, 0.4], [0.5, 0.45]], 100, 20, rng=1)
    np.testing.assert_array_equal(same.mean, again.mean)              # seeded: reproducible


def test_regret_curves_reject_bad_inputs():
    with pytest.raises(ValueError, match="BanditAlgorithm"):
        regret_curves("UCB1", [0.5, 0.4], 10, 2, rng=0)
    with pytest.raises(ValueError, match="shape"):
        regret_curves(UCB1(), np.zeros((2, 2, 2)), 10, 2, rng=0)
    with pytest.raises(ValueError, match="lie in"):
        regret_curves(UCB1(), [0.5, 1.5], 10, 2, rng=0)
