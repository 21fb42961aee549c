"""Tests of course.average_reward (Chapter 8) against independent truths: eigenvectors and Cesaro
averages of the chain, the Poisson equation, the vanishing-discount limit, brute force over all
stationary deterministic policies, and the finite-horizon values of backward induction."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from bruteforce import random_mdp, random_policy
from course.average_reward import (average_reward_of, gain_and_bias, gain_vector, is_unichain, limit_matrix,
                                   recurrent_classes, relative_value_iteration, stationary_distribution)
from course.discounted import induced_chain, policy_evaluation
from course.dp import backward_induction, evaluate
from course.examples.machine_replacement import REPLACE, machine_replacement, threshold_policy
from course.mdp import FiniteMDP


def dense_mdp(seed, S=5, A=3):
    """All transition probabilities positive: every stationary policy is unichain and aperiodic."""
    return random_mdp(np.random.default_rng(seed), S, A, 4, stationary=True, sparsity=0.0)


def sparse_mdp(seed, S=6, A=2):
    """Many zero probabilities, but state 0 is reachable from everywhere: every policy is unichain
    (its single recurrent class holds 0; the states that 0 cannot reach are transient)."""
    base = random_mdp(np.random.default_rng(seed), S, A, 4, stationary=True, sparsity=0.7)
    P = 0.9 * np.asarray(base.P[0])
    P[:, :, 0] += 0.1
    return base.replace(P=P)


def chain_mdp(P, r, mu=None):
    """A one-action MDP whose chain is P (S, S) with rewards r (S,)."""
    P = np.asarray(P, dtype=float)
    S = P.shape[0]
    mu = np.full(S, 1.0 / S) if mu is None else mu
    return FiniteMDP(P[:, None, :], np.asarray(r, dtype=float)[:, None], mu, horizon=3)


def all_stationary_deterministic(mdp):
    choices = [np.flatnonzero(row) for row in np.asarray(mdp.allowed[0])]
    for actions in itertools.product(*choices):
        yield np.array(actions, dtype=np.int64)


def eigen_stationary_law(P_pi):
    """The left eigenvector of P_pi for the eigenvalue closest to 1, normalized to sum 1."""
    values, vectors = np.linalg.eig(P_pi.T)
    v = np.real(vectors[:, np.argmin(np.abs(values - 1))])
    return v / v.sum()


def cesaro_average(P_pi, n):
    """(1/n) sum_{t<n} P_pi^t, by repeated products."""
    total, power = np.zeros_like(P_pi), np.eye(P_pi.shape[0])
    for _ in range(n):
        total += power
        power = power @ P_pi
    return total / n


# ----------------------------------------------------------------------------- chain structure

# two absorbing-type classes: {1} and the 2-cycle {2, 3}; 0 and 4 are transient
MULTICHAIN = np.array([[0.1, 0.3, 0.2, 0.0, 0.4],
                       [0.0, 1.0, 0.0, 0.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0, 0.0],
                       [0.0, 0.0, 1.0, 0.0, 0.0],
                       [0.5, 0.0, 0.0, 0.5, 0.0]])
MULTICHAIN_REWARD = np.array([7.0, 2.0, 1.0, -3.0, 5.0])


def test_recurrent_classes_of_a_multichain_example():
    mdp = chain_mdp(MULTICHAIN, MULTICHAIN_REWARD)
    policy = np.zeros(5, dtype=int)
    assert [c.tolist() for c in recurrent_classes(mdp, policy)] == [[1], [2, 3]]
    assert not is_unichain(mdp, policy)
    assert is_unichain(chain_mdp([[0.5, 0.5, 0], [0, 0, 1], [0, 1, 0]], [0, 0, 0]), np.zeros(3, dtype=int))


def test_gain_of_a_multichain_policy_by_absorption_probabilities():
    mdp = chain_mdp(MULTICHAIN, MULTICHAIN_REWARD, mu=np.array([0.5, 0, 0, 0, 0.5]))
    policy = np.zeros(5, dtype=int)
    # absorption in {1} from 0 and 4, by hand: a0 = 0.1 a0 + 0.3 + 0.4 a4, a4 = 0.5 a0
    a0 = 0.3 / (1 - 0.1 - 0.4 * 0.5)
    a4 = 0.5 * a0
    g1, g23 = 2.0, (1.0 - 3.0) / 2                      # the class gains
    expected = np.array([a0 * g1 + (1 - a0) * g23, g1, g23, g23, a4 * g1 + (1 - a4) * g23])
    np.testing.assert_allclose(gain_vector(mdp, policy), expected, rtol=1e-12)
    assert average_reward_of(mdp, policy) == pytest.approx(0.5 * (expected[0] + expected[4]), rel=1e-12)
    assert average_reward_of(mdp, policy, state=3) == pytest.approx(g23)
    with pytest.raises(ValueError, match="2 recurrent classes.*\\[1\\]; \\[2, 3\\]"):
        gain_and_bias(mdp, policy)
    with pytest.raises(ValueError, match="multichain"):
        stationary_distribution(mdp, policy)


@pytest.mark.parametrize("case", ["dense", "sparse", "multichain", "periodic"])
def test_limit_matrix_is_the_cesaro_average_of_the_powers(case):
    if case == "multichain":
        mdp, policy = chain_mdp(MULTICHAIN, MULTICHAIN_REWARD), np.zeros(5, dtype=int)
    elif case == "periodic":
        cycle = np.roll(np.eye(4), 1, axis=1)             # 0 -> 1 -> 2 -> 3 -> 0
        mdp, policy = chain_mdp(cycle, np.arange(4)), np.zeros(4, dtype=int)
    else:
        mdp = dense_mdp(1) if case == "dense" else sparse_mdp(2)
        policy = random_policy(np.random.default_rng(3), mdp, deterministic=case == "sparse")[0]
    P_pi = induced_chain(mdp, policy)[0]
    limit = limit_matrix(mdp, policy)
    # the Cesaro average differs from P* by (I - P^n) D / n, D the (bounded) deviation matrix
    n = 4000
    np.testing.assert_allclose(cesaro_average(P_pi, n), limit, atol=20 / n)
    np.testing.assert_allclose(limit.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(limit @ P_pi, limit, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_stationary_distribution_is_the_left_eigenvector(seed):
    mdp = dense_mdp(seed) if seed < 3 else sparse_mdp(seed)
    policy = random_policy(np.random.default_rng(seed), mdp, deterministic=seed % 2 == 0)[0]
    assert is_unichain(mdp, policy)
    P_pi, _ = induced_chain(mdp, policy)
    law = stationary_distribution(mdp, policy)
    np.testing.assert_allclose(law, eigen_stationary_law(P_pi), atol=1e-12)
    assert law.min() >= 0 and law.sum() == pytest.approx(1.0)


def test_stationary_distribution_vanishes_on_transient_states():
    P = [[0.2, 0.8, 0.0], [0.0, 0.3, 0.7], [0.0, 0.6, 0.4]]   # 0 is transient, {1, 2} recurrent
    law = stationary_distribution(chain_mdp(P, [0, 0, 0]), np.zeros(3, dtype=int))
    np.testing.assert_allclose(law, [0.0, 6 / 13, 7 / 13], atol=1e-15)


# ----------------------------------------------------------------------------- gain and bias

@pytest.mark.parametrize("seed", range(5))
def test_gain_is_the_stationary_law_times_the_reward(seed):
    mdp = dense_mdp(seed)
    policy = random_policy(np.random.default_rng(10 + seed), mdp, deterministic=seed % 2 == 1)[0]
    P_pi, r_pi = induced_chain(mdp, policy)
    g, _ = gain_and_bias(mdp, policy)
    assert g == pytest.approx(eigen_stationary_law(P_pi) @ r_pi, abs=1e-12)
    np.testing.assert_allclose(gain_vector(mdp, policy), g, atol=1e-12)
    assert average_reward_of(mdp, policy) == pytest.approx(g, abs=1e-12)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("reference_state", [None, 0, 3])
def test_poisson_equation_holds_with_the_chosen_normalization(seed, reference_state):
    mdp = dense_mdp(seed) if seed < 3 else sparse_mdp(seed)
    policy = random_policy(np.random.default_rng(seed), mdp, deterministic=True)[0]
    assert is_unichain(mdp, policy)
    P_pi, r_pi = induced_chain(mdp, policy)
    g, h = gain_and_bias(mdp, policy, reference_state=reference_state)
    np.testing.assert_allclose(h + g, r_pi + P_pi @ h, atol=1e-12)
    if reference_state is None:
        assert stationary_distribution(mdp, policy) @ h == pytest.approx(0.0, abs=1e-12)
    else:
        assert h[reference_state] == 0.0 or abs(h[reference_state]) < 1e-13
    # the solutions differ by constants
    g0, h0 = gain_and_bias(mdp, policy)
    assert g == pytest.approx(g0, abs=1e-12)
    np.testing.assert_allclose(np.ptp(h - h0), 0.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_bias_is_the_vanishing_discount_limit(seed):
    # Laurent expansion: V_gamma = g / (1 - gamma) + h + O(1 - gamma), h normalized by lambda @ h = 0
    mdp = dense_mdp(seed)
    policy = random_policy(np.random.default_rng(seed), mdp)[0]
    g, h = gain_and_bias(mdp, policy)
    errors = []
    for eps in (1e-2, 1e-3, 1e-4):
        V = policy_evaluation(mdp, policy, 1 - eps)
        errors.append(np.abs(V - g / eps - h).max())
    assert errors[-1] < 1e-3 * max(1.0, np.abs(h).max())
    assert errors[1] < 0.2 * errors[0] and errors[2] < 0.2 * errors[1]   # linear in 1 - gamma


@pytest.mark.parametrize("case", ["dense", "multichain"])
def test_gain_is_the_limit_of_the_finite_horizon_value_over_H(case):
    if case == "dense":
        mdp = dense_mdp(4)
        policy = random_policy(np.random.default_rng(4), mdp)[0]
    else:
        mdp, policy = chain_mdp(MULTICHAIN, MULTICHAIN_REWARD), np.zeros(5, dtype=int)
    H = 2000
    V = evaluate(mdp.replace(horizon=H), policy)        # V[H - n] is the n-step value
    g = gain_vector(mdp, policy)
    for n in (500, 1000, 2000):
        np.testing.assert_allclose(V[H - n] / n, g, atol=20 / n)


# ----------------------------------------------------------------------------- relative value iteration

@pytest.mark.parametrize("seed", range(5))
def test_relative_value_iteration_finds_the_best_stationary_policy(seed):
    mdp = dense_mdp(seed, S=4, A=3)
    gains = np.array([average_reward_of(mdp, p) for p in all_stationary_deterministic(mdp)])
    rvi = relative_value_iteration(mdp, epsilon=1e-10)
    assert rvi.converged
    lower, upper = rvi.gain_bounds
    assert lower - 1e-12 <= gains.max() <= upper + 1e-12 and upper - lower < 1e-10
    assert rvi.gain == pytest.approx(gains.max(), abs=1e-10)
    assert average_reward_of(mdp, rvi.policy) == pytest.approx(gains.max(), abs=1e-10)
    # the bias solves the optimality equation h + g = max_a r + P h, with h(s0) = 0
    P, r = np.asarray(mdp.P[0]), np.asarray(mdp.expected_reward[0])
    np.testing.assert_allclose(rvi.bias + rvi.gain, (r + P @ rvi.bias).max(1), atol=1e-9)
    assert rvi.bias[0] == 0.0


def test_relative_value_iteration_respects_the_admissible_actions():
    mdp = dense_mdp(8, S=4, A=3)
    allowed = np.ones((4, 3), dtype=bool)
    allowed[:, 0] = False
    allowed[2] = [True, False, False]
    masked = mdp.replace(allowed=allowed)
    rvi = relative_value_iteration(masked, epsilon=1e-10)
    assert allowed[np.arange(4), rvi.policy].all()
    best = max(average_reward_of(masked, p) for p in all_stationary_deterministic(masked))
    assert rvi.gain == pytest.approx(best, abs=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_finite_horizon_value_over_H_approaches_the_optimal_gain_at_rate_one_over_H(seed):
    mdp = dense_mdp(20 + seed, S=5, A=3)
    rvi = relative_value_iteration(mdp, epsilon=1e-13)
    g, h = rvi.gain, rvi.bias
    H = 400
    V = backward_induction(mdp.replace(horizon=H)).V     # V[H - n] is the optimal n-step value
    ns = np.array([25, 50, 100, 200, 400])
    errors = np.array([mdp.mu @ V[H - n] / n - g for n in ns])
    # T^n h = h + n g and T is monotone and commutes with constants: V_n - n g lies in
    # [h - max h, h - min h], hence |V_n / n - g| <= span(h) / n for every n
    assert np.all(np.abs(errors) <= (np.ptp(h) + 1e-9) / ns)
    # the rate is exactly 1/n: n * error converges (to mu @ h plus a constant), fitted slope -1
    slope = np.polyfit(np.log(ns), np.log(np.abs(errors)), 1)[0]
    assert slope == pytest.approx(-1.0, abs=0.02)
    scaled = ns * errors
    assert abs(scaled[-1] - scaled[-2]) < 1e-6 * max(1.0, abs(scaled[-1]))


def test_aperiodicity_transform_is_needed_on_a_periodic_chain():
    # two states swapped at every step, reward 1 in state 0 only: the gain is 1/2
    mdp = chain_mdp([[0, 1], [1, 0]], [1.0, 0.0])
    plain = relative_value_iteration(mdp, aperiodicity=0.0, max_iter=500)
    assert not plain.converged and plain.iterations == 500
    assert plain.gain_bounds[0] <= 0.5 <= plain.gain_bounds[1]
    assert plain.gain_bounds[1] - plain.gain_bounds[0] == pytest.approx(1.0)
    for tau in (0.5, 0.1, 0.9):
        rvi = relative_value_iteration(mdp, aperiodicity=tau)
        assert rvi.converged and rvi.gain == pytest.approx(0.5, abs=1e-8)
        # the bias is given back in the units of the original chain: h(1) - h(0) = -1/2
        np.testing.assert_allclose(rvi.bias, [0.0, -0.5], atol=1e-7)
    assert gain_and_bias(mdp, np.zeros(2, dtype=int), reference_state=0).bias[1] == pytest.approx(-0.5)


# ----------------------------------------------------------------------------- machine replacement

@pytest.mark.parametrize("price", [2.0, 5.0, 10.0])
def test_average_cost_machine_replacement_replaces_beyond_a_wear_threshold(price):
    mdp = machine_replacement(H=5, replacement_price=price, cell_width=0.25, max_wear=15.0)
    points = 0.25 * np.arange(mdp.n_states)
    rvi = relative_value_iteration(mdp, epsilon=1e-10)
    assert rvi.converged
    assert np.all(np.diff(rvi.policy) >= 0) and rvi.policy[0] != REPLACE and rvi.policy[-1] == REPLACE
    rules = [threshold_policy(points, theta, 1)[0] for theta in np.append(points, np.inf)]
    costs = np.array([average_reward_of(mdp, rule) for rule in rules])
    assert costs.max() == pytest.approx(rvi.gain, abs=1e-9)
    np.testing.assert_array_equal(rules[int(costs.argmax())], rvi.policy)


# ----------------------------------------------------------------------------- errors

def test_bad_arguments_are_rejected():
    mdp = dense_mdp(0)
    with pytest.raises(ValueError, match="aperiodicity"):
        relative_value_iteration(mdp, aperiodicity=1.0)
    with pytest.raises(ValueError, match="aperiodicity"):
        relative_value_iteration(mdp, aperiodicity=-0.1)
    with pytest.raises(ValueError, match="reference_state"):
        relative_value_iteration(mdp, reference_state=5)
    with pytest.raises(ValueError, match="reference_state"):
        gain_and_bias(mdp, np.zeros(5, dtype=int), reference_state=-1)
    with pytest.raises(ValueError, match="epsilon"):
        relative_value_iteration(mdp, epsilon=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        relative_value_iteration(mdp, max_iter=0)
    with pytest.raises(ValueError, match="state"):
        average_reward_of(mdp, np.zeros(5, dtype=int), state=9)
    with pytest.raises(ValueError, match="stationary policy"):
        gain_and_bias(mdp, np.zeros((4, 5), dtype=int))
    time_dependent = random_mdp(np.random.default_rng(0), 3, 2, 4, stationary=False)
    for call in (relative_value_iteration, lambda m: average_reward_of(m, np.zeros(3, dtype=int)),
                 lambda m: gain_and_bias(m, np.zeros(3, dtype=int))):
        with pytest.raises(ValueError, match="stationary MDP.*time-dependent"):
            call(time_dependent)
