"""Monte Carlo estimation (Chapter 2): intervals, sample sizes and importance sampling.

Independent truths used here:

- coverage of the intervals by repeated seeded experiments: over R independent experiments the
  frequency of covering the true mean is a Binomial(R, c) / R variable; the tests accept it when
  it is at least ``nominal - 4 sqrt(nominal (1 - nominal) / R)``, a deviation below nominal that
  a correct interval (c >= nominal) shows with probability below 1e-4 (and the seeds are fixed);
- the sample sizes against the inequality they invert (the half-width at n is at most epsilon,
  at n - 1 it is not);
- likelihood ratios against a product written out by hand, and importance sampling against the
  exact values of ``course.dp.evaluate`` and the enumeration of all trajectories of
  ``tests/bruteforce.py`` (formula (1.1) of Theorem 1.14).
"""

import math
from statistics import NormalDist

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bruteforce import random_policy, trajectories
from course import montecarlo as mc
from course.dp import evaluate
from course.examples.windy_hike import child_policy, mother_policy, windy_hike
from course.policies import as_randomized
from course.simulate import simulate

#: Number of standard deviations of a binomial frequency allowed below the nominal coverage.
COVERAGE_SIGMAS = 4.0


def coverage_floor(nominal: float, repetitions: int) -> float:
    return nominal - COVERAGE_SIGMAS * math.sqrt(nominal * (1 - nominal) / repetitions)


# ---------------------------------------------------------------------------- plain estimates


def test_mean_estimate_is_the_sample_mean_along_axis_0():
    x = np.arange(12.0).reshape(4, 3)
    assert mc.mean_estimate([1.0, 2.0, 6.0]) == 3.0
    np.testing.assert_allclose(mc.mean_estimate(x), [4.5, 5.5, 6.5])


def test_hoeffding_interval_is_the_closed_form():
    x = np.array([0.0, 1.0, 1.0, 0.0, 1.0])
    low, high = mc.hoeffding_interval(x, 0.0, 1.0, 0.1)
    half = math.sqrt(math.log(2 / 0.1) / (2 * 5))
    assert low == pytest.approx(0.6 - half, abs=1e-15) and high == pytest.approx(0.6 + half, abs=1e-15)
    # the width scales with the range, not with the spread of the samples
    low3, high3 = mc.hoeffding_interval(3 * x, 0.0, 3.0, 0.1)
    assert high3 - low3 == pytest.approx(3 * (high - low))


def test_clt_interval_uses_the_normal_quantile_and_ddof_1():
    x = np.array([1.0, 2.0, 4.0, 7.0])
    low, high = mc.clt_interval(x, 0.95)
    z = 1.959963984540054  # the 0.975 quantile of N(0, 1)
    assert 0.5 * (1 + math.erf(z / math.sqrt(2))) == pytest.approx(0.975, abs=1e-15)
    s = math.sqrt(sum((v - 3.5) ** 2 for v in x) / 3)
    assert low == pytest.approx(3.5 - z * s / 2, rel=1e-12)
    assert high == pytest.approx(3.5 + z * s / 2, rel=1e-12)
    assert mc.clt_interval(np.full(5, 2.5), 0.9) == (2.5, 2.5)


def test_intervals_are_vectorized_along_axis_0():
    rng = np.random.default_rng(0)
    x = rng.random((30, 4))
    h_low, h_high = mc.hoeffding_interval(x, 0.0, 1.0, 0.05)
    c_low, c_high = mc.clt_interval(x, 0.9)
    for j in range(4):
        assert (h_low[j], h_high[j]) == pytest.approx(mc.hoeffding_interval(x[:, j], 0.0, 1.0, 0.05))
        assert (c_low[j], c_high[j]) == pytest.approx(mc.clt_interval(x[:, j], 0.9))


def test_hoeffding_covers_at_least_its_level_even_for_a_skewed_law():
    # Bernoulli(0.02) with n = 30: far from normal, Hoeffding's guarantee still holds
    rng = np.random.default_rng(1)
    R, n, p, delta = 4000, 30, 0.02, 0.1
    x = (rng.random((n, R)) < p).astype(float)
    low, high = mc.hoeffding_interval(x, 0.0, 1.0, delta)
    covered = np.mean((low <= p) & (p <= high))
    assert covered >= coverage_floor(1 - delta, R)


def test_clt_covers_its_level_for_a_smooth_law_and_a_large_n():
    rng = np.random.default_rng(2)
    R, n, level = 4000, 200, 0.9
    x = rng.exponential(1.0, size=(n, R))
    low, high = mc.clt_interval(x, level)
    covered = np.mean((low <= 1.0) & (1.0 <= high))
    assert covered >= coverage_floor(level, R)
    # and it is not absurdly conservative: the frequency is below 1 - (1 - level) / 2
    assert covered <= 1 - (1 - level) / 2


def test_clt_undercovers_a_rare_event_with_few_samples():
    # the asymptotic interval is not a guarantee: Bernoulli(0.05), n = 20 misses far more than 5 %
    rng = np.random.default_rng(3)
    R, n, p = 4000, 20, 0.05
    x = (rng.random((n, R)) < p).astype(float)
    low, high = mc.clt_interval(x, 0.95)
    assert np.mean((low <= p) & (p <= high)) < 0.8   # all-zero runs (36 %) give [0, 0]


def test_running_intervals_match_the_intervals_of_each_prefix():
    rng = np.random.default_rng(4)
    x = (rng.random(500) < 0.3).astype(float)
    sizes = np.array([2, 3, 10, 57, 500])
    run = mc.running_intervals(x, 0.0, 1.0, 0.05, sizes)
    np.testing.assert_array_equal(run.n, sizes)
    for j, k in enumerate(sizes):
        assert run.mean[j] == pytest.approx(x[:k].mean(), abs=1e-12)
        h = mc.hoeffding_interval(x[:k], 0.0, 1.0, 0.05)
        c = mc.clt_interval(x[:k], 0.95)
        assert (run.hoeffding_low[j], run.hoeffding_high[j]) == pytest.approx(h, abs=1e-12)
        assert (run.clt_low[j], run.clt_high[j]) == pytest.approx(c, abs=1e-9)
    default = mc.running_intervals(x, 0.0, 1.0, 0.05)
    np.testing.assert_array_equal(default.n, np.arange(2, 501))


# ---------------------------------------------------------------------------- sample sizes


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-4, 0.5), st.floats(1e-6, 0.9), st.floats(-10, 10), st.floats(0.01, 20))
def test_hoeffding_sample_size_inverts_the_halfwidth(epsilon, delta, low, width):
    high = low + width
    n = mc.hoeffding_sample_size(epsilon, delta, low, high)
    assert mc.hoeffding_halfwidth(n, delta, low, high) <= epsilon
    assert n == 1 or mc.hoeffding_halfwidth(n - 1, delta, low, high) > epsilon
    # and the bound it inverts: 2 exp(-2 n eps^2 / width^2) <= delta
    assert 2 * math.exp(-2 * n * epsilon ** 2 / width ** 2) <= delta * (1 + 1e-9)


def test_hoeffding_sample_size_known_value():
    # log(40) / (2 * 0.01^2) = 18444.4
    assert mc.hoeffding_sample_size(0.01, 0.05, 0.0, 1.0) == 18445


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-4, 1.0), st.floats(0.5, 0.999), st.floats(0.0, 10.0))
def test_clt_sample_size_inverts_the_halfwidth(epsilon, level, std):
    n = mc.clt_sample_size(epsilon, level, std)
    z = NormalDist().inv_cdf(0.5 + level / 2)
    assert z * std / math.sqrt(n) <= epsilon * (1 + 1e-12)
    assert n == 1 or z * std / math.sqrt(n - 1) > epsilon


def test_clt_sample_size_known_value():
    # (1.959964 * 0.5 / 0.01)^2 = 9603.6
    assert mc.clt_sample_size(0.01, 0.95, 0.5) == 9604
    assert mc.clt_sample_size(0.01, 0.95, 0.0) == 1


def test_hoeffding_halfwidth_is_vectorized_in_n():
    n = np.array([1, 4, 100])
    np.testing.assert_allclose(mc.hoeffding_halfwidth(n, 0.05, 0.0, 2.0),
                               2.0 * np.sqrt(math.log(40) / (2 * n)))
    assert isinstance(mc.hoeffding_halfwidth(7, 0.05, 0.0, 1.0), float)


# ---------------------------------------------------------------------------- likelihood ratios


def test_likelihood_ratio_against_a_hand_product():
    # H = 2, S = 2, A = 2, one trajectory written out
    target = np.array([[[0.2, 0.8], [0.5, 0.5]], [[1.0, 0.0], [0.3, 0.7]]])
    behaviour = np.array([[[0.5, 0.5], [0.9, 0.1]], [[0.25, 0.75], [0.6, 0.4]]])
    states, actions = np.array([0, 1, 1]), np.array([1, 1])
    hand = (0.8 / 0.5) * (0.7 / 0.4)
    assert mc.likelihood_ratios(states, actions, target, behaviour) == pytest.approx(hand, rel=1e-14)
    np.testing.assert_allclose(mc.likelihood_ratios(states, actions, target, behaviour, cumulative=True),
                               [1.0, 0.8 / 0.5, hand])
    # a target that never takes the action gives 0, not an error
    assert mc.likelihood_ratios(np.array([1, 0, 0]), np.array([0, 1]), target, behaviour) == 0.0


def test_importance_weights_against_the_product_on_simulated_trajectories(tiny_mdp):
    rng = np.random.default_rng(5)
    target = random_policy(rng, tiny_mdp)
    behaviour = mc.epsilon_greedy(tiny_mdp, random_policy(rng, tiny_mdp), 0.3)
    data = simulate(tiny_mdp, behaviour, 50, rng)
    weights = mc.importance_weights(tiny_mdp, data, target, behaviour)
    cumulative = mc.importance_weights(tiny_mdp, data, target, behaviour, cumulative=True)
    for i in range(50):
        prefix = 1.0
        for t in range(tiny_mdp.horizon):
            s, a = data.states[i, t], data.actions[i, t]
            prefix *= target[t, s, a] / behaviour[t, s, a]
            assert cumulative[i, t + 1] == pytest.approx(prefix, rel=1e-12)
        assert weights[i] == pytest.approx(prefix, rel=1e-12)


def test_deterministic_target_on_the_windy_hike():
    mdp = windy_hike(3, 3, 0.1, 6)
    behaviour = mc.epsilon_greedy(mdp, mother_policy(mdp), 0.4)
    data = simulate(mdp, behaviour, 200, 6)
    weights = mc.importance_weights(mdp, data, child_policy(mdp), behaviour)
    child = child_policy(mdp)
    follows = (data.actions == child[0][data.states[:, :-1]]).all(axis=1)
    # nonzero exactly for the walks that took the child's action at every decision
    np.testing.assert_array_equal(weights > 0, follows)
    agree = child[0][data.states[:, :-1]] == mother_policy(mdp)[0][data.states[:, :-1]]
    expected = np.prod(np.where(agree, 1 / (1 - 0.4 * 3 / 4), 4 / 0.4), axis=1)
    np.testing.assert_allclose(weights[follows], expected[follows], rtol=1e-12)


# ---------------------------------------------------------------------------- importance sampling


def _enumerated(mdp, target, behaviour):
    """Exact expectations under the behaviour policy, by enumerating its trajectories (formula (1.1)).

    Returns a dict with, for rho the full ratio, W the return and D = sum_t rho_{0:t} r_t the
    per-decision return: ``ordinary`` = E_b[rho W], ``ordinary2`` = E_b[(rho W)^2],
    ``per_decision`` = E_b[D], ``per_decision2`` = E_b[D^2], ``moments`` = E_b[rho_{0:h}^2] for
    h = 0..H, and the function ``snis2(v)`` = E_b[rho^2 (W - v)^2].
    """
    rows = []
    for tr in trajectories(mdp, behaviour):
        factors = np.array([target[t, s, a] / behaviour[t, s, a]
                            for t, (s, a) in enumerate(zip(tr.states[:-1], tr.actions))])
        prefix = np.concatenate([[1.0], np.cumprod(factors)])
        rows.append((tr.probability, prefix, tr.rewards.sum(), float(np.dot(prefix[1:], tr.rewards))))
    prob = np.array([r[0] for r in rows])
    prefix = np.array([r[1] for r in rows])
    W = np.array([r[2] for r in rows])
    D = np.array([r[3] for r in rows])
    rho = prefix[:, -1]
    return {"ordinary": prob @ (rho * W), "ordinary2": prob @ (rho * W) ** 2,
            "per_decision": prob @ D, "per_decision2": prob @ D ** 2,
            "moments": prob @ prefix ** 2,
            "snis2": lambda v: prob @ (rho ** 2 * (W - v) ** 2)}


@pytest.mark.parametrize("deterministic", [True, False], ids=["deterministic", "randomized"])
def test_importance_sampling_is_unbiased_exactly_by_enumeration(tiny_mdp, deterministic):
    rng = np.random.default_rng(7)
    target = as_randomized(tiny_mdp, random_policy(rng, tiny_mdp, deterministic=deterministic))
    behaviour = mc.epsilon_greedy(tiny_mdp, random_policy(rng, tiny_mdp), 0.5)
    value = tiny_mdp.mu @ evaluate(tiny_mdp, target)[0]
    exact = _enumerated(tiny_mdp, target, behaviour)
    assert exact["ordinary"] == pytest.approx(value, rel=1e-10, abs=1e-12)
    assert exact["per_decision"] == pytest.approx(value, rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(mc.likelihood_ratio_second_moments(tiny_mdp, target, behaviour),
                               exact["moments"], rtol=1e-10)


def test_importance_sampling_estimates_within_monte_carlo_error(tiny_mdp):
    rng = np.random.default_rng(8)
    target = random_policy(rng, tiny_mdp)
    behaviour = mc.epsilon_greedy(tiny_mdp, random_policy(rng, tiny_mdp), 0.5)
    value = tiny_mdp.mu @ evaluate(tiny_mdp, target)[0]
    exact = _enumerated(tiny_mdp, target, behaviour)
    n = 100_000
    data = simulate(tiny_mdp, behaviour, n, rng)
    rho = mc.importance_weights(tiny_mdp, data, target, behaviour, cumulative=True)
    # exact standard errors (5 of them allowed, with fixed seeds)
    se_ordinary = math.sqrt(max(exact["ordinary2"] - value ** 2, 0.0) / n)
    se_per_decision = math.sqrt(max(exact["per_decision2"] - value ** 2, 0.0) / n)
    se_weighted = math.sqrt(exact["snis2"](value) / n)    # delta method; its bias is O(1/n)
    ordinary = mc.importance_sampling_estimate(data.returns, rho[:, -1])
    per_decision = mc.mean_estimate(mc.per_decision_returns(data.rewards, rho))
    weighted = mc.importance_sampling_estimate(data.returns, rho[:, -1], weighted=True)
    assert abs(ordinary - value) <= 5 * se_ordinary + 1e-12
    assert abs(per_decision - value) <= 5 * se_per_decision + 1e-12
    assert abs(weighted - value) <= 5 * se_weighted + 10 / n


def test_weighted_estimate_is_an_average_of_the_returns():
    returns = np.array([0.0, 1.0, 1.0, 0.0])
    weights = np.array([2.0, 0.0, 6.0, 0.0])
    assert mc.importance_sampling_estimate(returns, weights) == 1.5
    assert mc.importance_sampling_estimate(returns, weights, weighted=True) == 0.75


def test_per_decision_returns_weight_each_reward_by_its_prefix():
    rewards = np.array([[1.0, 2.0, 0.0]])
    prefix = np.array([[1.0, 2.0, 0.5, 4.0]])
    np.testing.assert_allclose(mc.per_decision_returns(rewards, prefix), [1.0 * 2.0 + 2.0 * 0.5])
    np.testing.assert_allclose(mc.per_decision_returns(rewards, prefix, cumulative=True), [[2.0, 3.0, 3.0]])


@pytest.mark.parametrize("m, n, H", [(3, 3, 5), (4, 6, 9)])
def test_second_moment_of_the_ratio_on_the_hike(m, n, H):
    # E_b[rho^2] = E_pi[rho]: an enumeration of the (few) trajectories of the deterministic child
    mdp = windy_hike(m, n, 0.1, H)
    child = as_randomized(mdp, child_policy(mdp))
    behaviour = mc.epsilon_greedy(mdp, mother_policy(mdp), 0.5)
    exact = mc.likelihood_ratio_second_moments(mdp, child, behaviour)
    expected = np.zeros(H + 1)
    for tr in trajectories(mdp, child):
        factors = [child[t, s, a] / behaviour[t, s, a] for t, (s, a) in enumerate(zip(tr.states[:-1], tr.actions))]
        expected += tr.probability * np.concatenate([[1.0], np.cumprod(factors)])
    np.testing.assert_allclose(exact, expected, rtol=1e-10)
    assert np.all(np.diff(exact) > 0)   # every decision costs a factor > 1


def test_the_ratio_has_mean_one_under_the_behaviour_policy():
    mdp = windy_hike(3, 3, 0.1, 5)
    target, behaviour = child_policy(mdp), mc.epsilon_greedy(mdp, mother_policy(mdp), 0.5)
    exact = mc.likelihood_ratio_second_moments(mdp, target, behaviour)
    n = 200_000
    rho = mc.importance_weights(mdp, simulate(mdp, behaviour, n, 9), target, behaviour, cumulative=True)
    # E_b[rho_{0:h}] = 1 with variance exact[h] - 1: within 5 standard errors
    assert np.all(np.abs(rho.mean(axis=0) - 1) <= 5 * np.sqrt((exact - 1) / n) + 1e-12)


# ---------------------------------------------------------------------------- effective sample size


def test_effective_sample_size():
    assert mc.effective_sample_size(np.full(10, 3.0)) == pytest.approx(10.0)
    assert mc.effective_sample_size(np.array([0.0, 5.0, 0.0])) == pytest.approx(1.0)
    assert mc.effective_sample_size(np.array([1.0, 3.0])) == pytest.approx(16 / 10)
    assert mc.effective_sample_size(np.zeros(4)) == 0.0
    w = np.random.default_rng(10).random((20, 3))
    np.testing.assert_allclose(mc.effective_sample_size(w), w.sum(0) ** 2 / (w ** 2).sum(0))
    np.testing.assert_allclose(mc.effective_sample_size(7 * w), mc.effective_sample_size(w))


def test_epsilon_greedy_puts_epsilon_uniformly_on_the_admissible_actions(tiny_mdp):
    policy = random_policy(np.random.default_rng(11), tiny_mdp, deterministic=True)
    b = mc.epsilon_greedy(tiny_mdp, policy, 0.2)
    np.testing.assert_allclose(b.sum(-1), 1.0)
    assert np.all(b[~tiny_mdp.allowed] == 0)
    counts = tiny_mdp.allowed.sum(-1, keepdims=True)
    np.testing.assert_allclose(b, 0.8 * as_randomized(tiny_mdp, policy) + 0.2 * tiny_mdp.allowed / counts)


# ---------------------------------------------------------------------------- errors


@pytest.mark.parametrize("delta", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_delta_outside_the_unit_interval_is_refused(delta):
    with pytest.raises(ValueError, match="delta"):
        mc.hoeffding_interval([0.5, 0.2], 0.0, 1.0, delta)
    with pytest.raises(ValueError, match="delta"):
        mc.hoeffding_sample_size(0.1, delta, 0.0, 1.0)


def test_bad_inputs_raise_value_errors_naming_the_problem():
    with pytest.raises(ValueError, match="empty"):
        mc.mean_estimate([])
    with pytest.raises(ValueError, match="empty"):
        mc.hoeffding_interval(np.zeros(0), 0.0, 1.0, 0.05)
    with pytest.raises(ValueError, match="at least 2"):
        mc.clt_interval([1.0], 0.95)
    with pytest.raises(ValueError, match="level"):
        mc.clt_interval([1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match="outside"):
        mc.hoeffding_interval([0.5, 1.5], 0.0, 1.0, 0.05)
    with pytest.raises(ValueError, match="exceeds"):
        mc.hoeffding_halfwidth(10, 0.05, 1.0, 0.0)
    with pytest.raises(ValueError, match="epsilon"):
        mc.hoeffding_sample_size(0.0, 0.05, 0.0, 1.0)
    with pytest.raises(ValueError, match="std"):
        mc.clt_sample_size(0.1, 0.95, -1.0)
    with pytest.raises(ValueError, match="non-negative"):
        mc.importance_sampling_estimate([1.0, 2.0], [1.0, -1.0])
    with pytest.raises(ValueError, match="all importance weights are zero"):
        mc.importance_sampling_estimate([1.0, 2.0], [0.0, 0.0], weighted=True)
    with pytest.raises(ValueError, match="shape"):
        mc.importance_sampling_estimate([1.0, 2.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="epsilon"):
        mc.epsilon_greedy(windy_hike(H=2), child_policy(windy_hike(H=2)), 1.5)


def test_a_target_that_is_not_absolutely_continuous_is_refused():
    mdp = windy_hike(3, 3, 0.1, 5)
    mother = mother_policy(mdp)
    data = simulate(mdp, mother, 5, 0)
    with pytest.raises(ValueError, match="not absolutely continuous"):
        mc.importance_weights(mdp, data, child_policy(mdp), mother)
    with pytest.raises(ValueError, match="not absolutely continuous"):
        mc.likelihood_ratio_second_moments(mdp, child_policy(mdp), mother)


def test_a_trajectory_impossible_under_the_behaviour_policy_is_refused():
    target = np.full((1, 1, 2), 0.5)
    behaviour = np.array([[[1.0, 0.0]]])
    with pytest.raises(ValueError, match="not absolutely continuous"):
        mc.likelihood_ratios(np.array([0, 0]), np.array([1]), target, behaviour)
    with pytest.raises(ValueError, match="probability 0 under the behaviour policy"):
        mc.likelihood_ratios(np.array([0, 0]), np.array([1]), np.array([[[1.0, 0.0]]]), behaviour)


def test_mismatched_shapes_are_refused():
    pi = np.full((2, 1, 2), 0.5)
    with pytest.raises(ValueError, match="actions must have shape"):
        mc.likelihood_ratios(np.zeros((3, 3), int), np.zeros((3, 1), int), pi, pi)
    with pytest.raises(ValueError, match="same shape"):
        mc.likelihood_ratios(np.zeros(3, int), np.zeros(2, int), pi, np.full((2, 2, 2), 0.5))
    with pytest.raises(ValueError, match="sum to"):
        mc.likelihood_ratios(np.zeros(3, int), np.zeros(2, int), pi, np.full((2, 1, 2), 0.4))
