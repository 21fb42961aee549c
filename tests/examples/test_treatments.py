"""Treatments (Example 1.9, Exercise 1.6): the bandit environment and the Bayes information-state MDP."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction
from functools import lru_cache

import numpy as np
import pytest

from course.dp import backward_induction, state_marginals
from course.laws import return_distribution
from course.policies import uniform_policy
from course.examples.treatments import (BanditEnvironment, bayes_bandit, count_information_states,
                                        information_states, posterior_predictive)


# ------------------------------------------------------------------------------ Exercise 1.6

@pytest.mark.parametrize("u,v", [(0, 0), (1, 0), (0, 3), (4, 2), (7, 11)])
@pytest.mark.parametrize("prior", [(1.0, 1.0), (2.0, 3.5)])
def test_posterior_predictive_is_the_mean_of_the_beta_posterior(u, v, prior):
    # P(recovery | u, v) = int theta pi(theta | u, v) dtheta with pi proportional to
    # theta^(u + alpha - 1) (1 - theta)^(v + beta - 1): integrate numerically on a fine grid.
    alpha, beta = prior
    theta = np.linspace(0.0, 1.0, 400_001)[1:-1]
    density = theta ** (u + alpha - 1) * (1 - theta) ** (v + beta - 1)
    numeric = np.trapezoid(theta * density, theta) / np.trapezoid(density, theta)
    assert posterior_predictive(u, v, prior) == pytest.approx(numeric, abs=2e-5)
    if prior == (1.0, 1.0):
        assert posterior_predictive(u, v) == pytest.approx((u + 1) / (u + v + 2), rel=1e-15)


def _enumerate(K, total_max):
    """All 2K-tuples of nonnegative integers with sum <= total_max, by brute force."""
    return [c for c in itertools.product(range(total_max + 1), repeat=2 * K) if sum(c) <= total_max]


@pytest.mark.parametrize("K,H", [(1, 1), (1, 5), (2, 1), (2, 4), (3, 3), (4, 2)])
def test_state_count_formula_against_enumeration(K, H):
    assert count_information_states(K, H) == len(_enumerate(K, H)) == math.comb(H + 2 * K, 2 * K)
    assert count_information_states(K, H, include_final=False) == len(_enumerate(K, H - 1))
    states = information_states(K, H)
    flat = states.reshape(len(states), -1)
    assert sorted(map(tuple, flat.tolist())) == sorted(_enumerate(K, H))
    assert np.all(np.diff(flat.sum(axis=1)) >= 0)          # grouped by the number of patients
    assert bayes_bandit(K, H).n_states == count_information_states(K, H)


def _brute_force_value(K, H):
    """Bayes-optimal expected number of recoveries by a memoized recursion on the counts, in fractions."""

    @lru_cache(maxsize=None)
    def value(counts, left):
        if left == 0:
            return Fraction(0)
        best = Fraction(-1)
        for a in range(K):
            u, v = counts[2 * a], counts[2 * a + 1]
            p = Fraction(u + 1, u + v + 2)
            win = list(counts); win[2 * a] += 1
            lose = list(counts); lose[2 * a + 1] += 1
            best = max(best, p * (1 + value(tuple(win), left - 1)) + (1 - p) * value(tuple(lose), left - 1))
        return best

    return value((0,) * (2 * K), H)


@pytest.mark.parametrize("H", [1, 2, 3, 4, 6])
def test_bayes_optimal_value_for_two_treatments_by_brute_force(H):
    assert backward_induction(bayes_bandit(2, H)).value == pytest.approx(float(_brute_force_value(2, H)), rel=1e-12)


def test_two_patients_by_hand():
    # First patient: 1/2.  Then keep a treatment that cured (2/3), switch after a failure (1/2):
    # 1/2 + (1/2)(2/3) + (1/2)(1/2) = 13/12.
    assert backward_induction(bayes_bandit(2, 2)).value == pytest.approx(13 / 12, rel=1e-14)
    assert backward_induction(bayes_bandit(3, 3)).value == pytest.approx(float(_brute_force_value(3, 3)), rel=1e-12)


@pytest.mark.parametrize("H", [1, 3, 6])
def test_one_treatment_gives_a_uniform_number_of_recoveries(H):
    # With a uniform prior the number of recoveries among H patients is uniform on {0..H}
    # (Beta-binomial with parameters (1, 1)); whatever the policy, the value is H/2.
    mdp = bayes_bandit(1, H)
    law = return_distribution(mdp, np.zeros((H, mdp.n_states), dtype=int))
    np.testing.assert_allclose(law.atoms, np.arange(H + 1))
    np.testing.assert_allclose(law.probs, 1 / (H + 1), rtol=1e-12)
    assert backward_induction(mdp).value == pytest.approx(H / 2)


def test_counts_of_time_t_are_the_only_reachable_states():
    K, H = 2, 4
    mdp = bayes_bandit(K, H)
    totals = information_states(K, H).sum(axis=(1, 2))
    marginals = state_marginals(mdp, uniform_policy(mdp))
    for t in range(H + 1):
        assert marginals[t, totals != t].sum() == 0.0
        assert marginals[t, totals == t].sum() == pytest.approx(1.0)
    assert mdp.state_names[0] == "u=(0, 0) v=(0, 0)" and mdp.action_names == ("treatment 1", "treatment 2")


# ------------------------------------------------------------------------------ environment

def test_bernoulli_environment_means_and_shapes():
    env = BanditEnvironment([0.2, 0.5, 0.9], rng=3)
    n = 100_000
    arms = np.repeat(np.arange(3), n).reshape(3, n)
    out = env.pull(arms)
    assert out.shape == (3, n) and set(np.unique(out)) <= {0.0, 1.0}
    se = np.sqrt(env.means * (1 - env.means) / n)
    assert np.all(np.abs(out.mean(axis=1) - env.means) < 4 * se)
    np.testing.assert_allclose(env.pseudo_regret([0, 1, 2]), [0.7, 0.4, 0.0])
    again = BanditEnvironment([0.2, 0.5, 0.9], rng=3).pull(arms)
    np.testing.assert_array_equal(out, again)


def test_beta_environment_has_the_given_means_and_variance():
    theta, kappa, n = np.array([0.3, 0.8]), 4.0, 100_000
    env = BanditEnvironment(theta, rng=np.random.default_rng(5), kind="beta", concentration=kappa)
    out = env.pull(np.repeat([[0], [1]], n, axis=1))
    assert np.all((out >= 0) & (out <= 1))
    var = theta * (1 - theta) / (kappa + 1)
    assert np.all(np.abs(out.mean(axis=1) - theta) < 4 * np.sqrt(var / n))
    np.testing.assert_allclose(out.var(axis=1), var, rtol=0.03)


@pytest.mark.parametrize("make", [
    lambda: BanditEnvironment([0.2, 1.2], 0),
    lambda: BanditEnvironment([0.2, 1.0], 0, kind="beta"),
    lambda: BanditEnvironment([0.2], 0, kind="gauss"),
    lambda: BanditEnvironment([0.2, 0.4], 0).pull([2]),
    lambda: bayes_bandit(0, 3),
    lambda: bayes_bandit(2, 3, prior=(0.0, 1.0)),
    lambda: bayes_bandit(2, 20),                      # 10626 states: too large for a dense kernel
    lambda: posterior_predictive(-1, 0),
])
def test_bad_input_is_rejected(make):
    with pytest.raises(ValueError):
        make()
