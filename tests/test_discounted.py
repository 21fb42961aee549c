"""Tests of course.discounted (Chapter 7) against independent truths: the Neumann series of a
policy's value, brute force over all stationary deterministic policies, the contraction bounds of
value iteration, and the threshold structure of machine replacement (Example 1.8)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from bruteforce import random_mdp, random_policy
from course.discounted import (bellman_optimality, induced_chain, policy_evaluation, policy_iteration,
                               stationary_model, value_iteration)
from course.examples.machine_replacement import REPLACE, machine_replacement, threshold_policy
from course.examples.riverswim import riverswim
from course.mdp import FiniteMDP


def stationary_random_mdp(seed, S=4, A=3, masked=False, sparsity=0.3):
    return random_mdp(np.random.default_rng(seed), S, A, 5, stationary=True, masked=masked,
                      sparsity=sparsity)


def stationary_random_policy(seed, mdp, deterministic):
    """A random admissible stationary policy, (S,) ints or (S, A) probabilities."""
    return random_policy(np.random.default_rng(seed), mdp, deterministic=deterministic)[0]


def all_stationary_deterministic(mdp):
    """Every admissible (S,) action vector."""
    allowed = np.asarray(mdp.allowed[0])
    choices = [np.flatnonzero(row) for row in allowed]
    for actions in itertools.product(*choices):
        yield np.array(actions, dtype=np.int64)


def neumann_value(mdp, policy, gamma, tol=1e-13):
    """sum_k gamma^k (P_pi)^k r_pi, truncated once gamma^K max|r| / (1 - gamma) < tol."""
    P, r = np.asarray(mdp.P[0]), np.asarray(mdp.expected_reward[0])
    probs = np.asarray(policy, dtype=float)
    if probs.ndim == 1:
        probs = np.eye(mdp.n_actions)[np.asarray(policy)]
    P_pi = np.einsum("sa,sat->st", probs, P)
    r_pi = (probs * r).sum(axis=1)
    scale = np.abs(r_pi).max() / (1 - gamma)
    K = 1 if gamma == 0 else int(np.ceil(np.log(tol / max(scale, 1e-300)) / np.log(gamma))) + 1
    total, term = np.zeros_like(r_pi), r_pi.copy()
    for k in range(K):
        total += gamma ** k * term
        term = P_pi @ term
    return total


# ----------------------------------------------------------------------------- evaluation

@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("deterministic", [True, False])
@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 0.97])
def test_policy_evaluation_matches_the_neumann_series(seed, deterministic, gamma):
    mdp = stationary_random_mdp(seed, masked=seed % 2 == 1)
    policy = stationary_random_policy(100 + seed, mdp, deterministic)
    V = policy_evaluation(mdp, policy, gamma)
    assert V.shape == (mdp.n_states,)
    np.testing.assert_allclose(V, neumann_value(mdp, policy, gamma), rtol=1e-10, atol=1e-10)


def test_induced_chain_is_a_stochastic_matrix_mixing_the_actions():
    mdp = stationary_random_mdp(3)
    probs = stationary_random_policy(4, mdp, deterministic=False)
    P_pi, r_pi = induced_chain(mdp, probs)
    np.testing.assert_allclose(P_pi.sum(1), 1.0, atol=1e-12)
    s = 2
    np.testing.assert_allclose(P_pi[s], sum(probs[s, a] * mdp.P[0][s, a] for a in range(mdp.n_actions)))
    assert r_pi[s] == pytest.approx(probs[s] @ mdp.expected_reward[0][s])


def test_reward_depending_on_the_next_state_is_averaged():
    # r(s, a, s2) = 1{s2 = 0}: the value is the discounted expected number of visits to 0 after a move
    P = np.array([[[0.5, 0.5]], [[0.2, 0.8]]])
    r = np.zeros((2, 1, 2))
    r[:, :, 0] = 1.0
    mdp = FiniteMDP(P, r, [1.0, 0.0], horizon=3)
    gamma = 0.6
    # V = r_pi + gamma P V with r_pi = P[:, 0, 0] solved by hand (2x2 system)
    M = np.eye(2) - gamma * P[:, 0, :]
    np.testing.assert_allclose(policy_evaluation(mdp, np.zeros(2, dtype=int), gamma),
                               np.linalg.solve(M, P[:, 0, 0]), rtol=1e-13)


# ----------------------------------------------------------------------------- planning

@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
def test_value_iteration_and_policy_iteration_agree(seed, gamma):
    mdp = stationary_random_mdp(seed, S=6, A=3, masked=seed % 3 == 2)
    vi = value_iteration(mdp, gamma, epsilon=1e-9)
    pi = policy_iteration(mdp, gamma)
    assert vi.converged
    np.testing.assert_array_equal(vi.policy, pi.policy)
    assert np.abs(vi.V - pi.V).max() <= vi.value_error_bound + 1e-12
    np.testing.assert_allclose(pi.V, policy_evaluation(mdp, pi.policy, gamma), rtol=0, atol=1e-12)
    assert vi.value == pytest.approx(mdp.mu @ vi.V) and pi.value == pytest.approx(mdp.mu @ pi.V)
    assert np.asarray(mdp.allowed[0])[np.arange(mdp.n_states), pi.policy].all()


@pytest.mark.parametrize("seed", range(4))
def test_policy_iteration_beats_every_stationary_deterministic_policy(seed):
    mdp = stationary_random_mdp(seed, S=4, A=3, masked=seed % 2 == 1)
    gamma = 0.8
    best = np.max([policy_evaluation(mdp, p, gamma) for p in all_stationary_deterministic(mdp)], axis=0)
    pi = policy_iteration(mdp, gamma)
    np.testing.assert_allclose(pi.V, best, rtol=0, atol=1e-12)
    # Q* is r + gamma P V*, -inf where forbidden, and V* its row maximum (the Bellman equation)
    Q = np.where(mdp.allowed[0], mdp.expected_reward[0] + gamma * mdp.P[0] @ best, -np.inf)
    np.testing.assert_allclose(pi.Q, Q, atol=1e-12)
    np.testing.assert_allclose(pi.Q.max(1), pi.V, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("epsilon,max_iter", [(1.0, None), (0.1, None), (1e-3, None), (10.0, 2), (1.0, 5)])
def test_value_iteration_error_bounds_hold(seed, epsilon, max_iter):
    mdp = stationary_random_mdp(seed, S=6, A=3)
    gamma = 0.95
    vi = value_iteration(mdp, gamma, epsilon=epsilon, max_iter=max_iter)
    V_star = policy_iteration(mdp, gamma).V
    loss = np.abs(V_star - policy_evaluation(mdp, vi.policy, gamma)).max()
    assert loss <= vi.error_bound + 1e-12
    assert np.abs(V_star - vi.V).max() <= vi.value_error_bound + 1e-12
    assert vi.error_bound == pytest.approx(2 * vi.value_error_bound)
    if vi.converged:
        assert vi.error_bound < epsilon
    else:
        assert vi.iterations == max_iter


def test_error_bound_covers_the_suboptimal_greedy_policies_of_early_iterates():
    # riverswim (Example 1.5): from V0 = 0 the far reward is seen late, so early greedy policies
    # swim left in some states although swimming right everywhere is optimal here
    mdp = riverswim(5, 0.3, 0.6, 10, left_reward=0.05)
    gamma = 0.95
    best = policy_iteration(mdp, gamma)
    np.testing.assert_array_equal(best.policy, np.ones(6, dtype=int))
    losses = []
    for k in range(1, 40):
        vi = value_iteration(mdp, gamma, max_iter=k)
        loss = np.abs(best.V - policy_evaluation(mdp, vi.policy, gamma)).max()
        assert loss <= vi.error_bound + 1e-12
        losses.append(loss)
    assert max(losses) > 1.0 and losses[-1] == 0.0


@pytest.mark.parametrize("gamma", [0.3, 0.9, 0.99])
def test_value_iteration_stops_at_the_first_iterate_meeting_the_rule(gamma):
    mdp = stationary_random_mdp(11, S=5, A=2)
    epsilon = 1e-6
    threshold = epsilon * (1 - gamma) / (2 * gamma)
    V, k = np.zeros(mdp.n_states), 0
    while True:                      # the rule, replayed with the one-step operator
        V_next = bellman_optimality(mdp, V, gamma).V
        k += 1
        done = np.abs(V_next - V).max() < threshold
        V = V_next
        if done:
            break
    vi = value_iteration(mdp, gamma, epsilon=epsilon)
    assert vi.iterations == k and vi.converged
    np.testing.assert_allclose(vi.V, V, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(vi.policy, bellman_optimality(mdp, V, gamma).policy)


def test_discount_zero_is_the_myopic_policy():
    mdp = stationary_random_mdp(5, S=5, A=3, masked=True)
    r = np.where(mdp.allowed[0], mdp.expected_reward[0], -np.inf)
    vi = value_iteration(mdp, 0.0)
    assert vi.iterations == 1 and vi.error_bound == 0.0 and vi.converged
    np.testing.assert_array_equal(vi.policy, r.argmax(1))
    np.testing.assert_allclose(vi.V, r.max(1))
    np.testing.assert_array_equal(policy_iteration(mdp, 0.0).policy, r.argmax(1))


def test_bellman_optimality_masks_and_breaks_ties_toward_the_lowest_index():
    # actions 0 and 2 are copies (tied everywhere); action 1 is worse except in state 1
    P = np.array([[[1, 0], [0, 1], [1, 0]], [[0, 1], [1, 0], [0, 1]]], dtype=float)
    r = np.array([[1.0, 0.0, 1.0], [0.0, 2.0, 0.0]])
    gamma = 0.5
    mdp = FiniteMDP(P, r, [0.5, 0.5], horizon=2)
    V = np.array([1.0, -1.0])
    Q, TV, greedy = bellman_optimality(mdp, V, gamma)
    np.testing.assert_allclose(Q, r + gamma * P @ V)
    np.testing.assert_allclose(TV, Q.max(1))
    np.testing.assert_array_equal(greedy, [0, 1])
    masked = FiniteMDP(P, r, [0.5, 0.5], allowed=[[False, True, True], [True, False, True]], horizon=2)
    Q, _, greedy = bellman_optimality(masked, V, gamma)
    assert Q[0, 0] == -np.inf and Q[1, 1] == -np.inf
    np.testing.assert_array_equal(greedy, [2, 0])
    # policy iteration ends on the lowest-index optimal policy whatever the start
    for start in ([2, 2], [2, 0], [1, 2], [1, 0]):
        np.testing.assert_array_equal(policy_iteration(masked, 0.9, policy0=np.array(start)).policy, [2, 0])
    best = policy_iteration(mdp, 0.9)
    assert policy_iteration(mdp, 0.9, policy0=best.policy).improvements == 0


def test_constant_four_dimensional_kernel_is_accepted():
    mdp = stationary_random_mdp(7)
    H = 3
    P4 = np.broadcast_to(mdp.P[0], (H,) + mdp.P[0].shape).copy()
    copy = FiniteMDP(P4, np.asarray(mdp.expected_reward[0]), mdp.mu)
    assert not copy.stationary
    np.testing.assert_array_equal(stationary_model(copy).P, mdp.P[0])
    np.testing.assert_allclose(policy_iteration(copy, 0.9).V, policy_iteration(mdp, 0.9).V)


# ----------------------------------------------------------------------------- machine replacement

@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.97])
@pytest.mark.parametrize("price", [2.0, 5.0])
def test_discounted_machine_replacement_replaces_beyond_a_wear_threshold(gamma, price):
    mdp = machine_replacement(H=5, replacement_price=price, cell_width=0.25, max_wear=15.0)
    S = mdp.n_states
    points = 0.25 * np.arange(S)
    pi = policy_iteration(mdp, gamma)
    vi = value_iteration(mdp, gamma)
    np.testing.assert_array_equal(vi.policy, pi.policy)
    # keep below a wear level, replace from it on, and both actions are used
    assert np.all(np.diff(pi.policy) >= 0) and pi.policy[0] != REPLACE and pi.policy[-1] == REPLACE
    # the best of the S + 1 threshold rules, evaluated exactly, is the optimum and is this rule
    rules = [threshold_policy(points, theta, 1)[0] for theta in np.append(points, np.inf)]
    values = np.array([mdp.mu @ policy_evaluation(mdp, rule, gamma) for rule in rules])
    assert values.max() == pytest.approx(pi.value, abs=1e-10)
    np.testing.assert_array_equal(rules[int(values.argmax())], pi.policy)


def test_machine_threshold_rises_as_the_future_matters_less():
    mdp = machine_replacement(H=5, replacement_price=5.0, cell_width=0.25, max_wear=15.0)
    first = [int(np.argmax(policy_iteration(mdp, g).policy)) for g in (0.3, 0.6, 0.9, 0.99)]
    assert first == sorted(first, reverse=True) and first[0] > first[-1]


# ----------------------------------------------------------------------------- errors

@pytest.mark.parametrize("gamma", [1.0, -0.1, 1.5, float("nan"), "0.5x"])
def test_gamma_outside_the_unit_interval_is_rejected(gamma):
    mdp = stationary_random_mdp(0)
    policy = np.zeros(mdp.n_states, dtype=int)
    for call in (lambda: policy_evaluation(mdp, policy, gamma), lambda: value_iteration(mdp, gamma),
                 lambda: policy_iteration(mdp, gamma), lambda: bellman_optimality(mdp, np.zeros(4), gamma)):
        with pytest.raises(ValueError, match="gamma"):
            call()


def test_time_dependent_models_are_rejected():
    rng = np.random.default_rng(3)
    time_kernel = random_mdp(rng, 3, 2, 4, stationary=False)
    with pytest.raises(ValueError, match="stationary MDP.*kernel P is time-dependent"):
        value_iteration(time_kernel, 0.9)
    with pytest.raises(ValueError, match="time-dependent"):
        policy_evaluation(time_kernel, np.zeros(3, dtype=int), 0.9)
    P = np.asarray(random_mdp(rng, 3, 2, 4, stationary=True).P[0])
    time_reward = FiniteMDP(P, rng.random((4, 3, 2)), np.ones(3) / 3, horizon=4)
    with pytest.raises(ValueError, match="expected reward is time-dependent"):
        policy_iteration(time_reward, 0.9)
    mask = np.ones((4, 3, 2), dtype=bool)
    mask[2, 1, 0] = False
    time_mask = FiniteMDP(P, np.zeros((3, 2)), np.ones(3) / 3, allowed=mask, horizon=4)
    with pytest.raises(ValueError, match="admissible-action mask is time-dependent"):
        bellman_optimality(time_mask, np.zeros(3), 0.9)


def test_bad_policies_and_arguments_are_rejected():
    mdp = stationary_random_mdp(1, S=4, A=3)
    with pytest.raises(ValueError, match="stationary policy"):
        policy_evaluation(mdp, np.zeros((mdp.horizon, 4), dtype=int), 0.9)
    with pytest.raises(ValueError, match="outside"):
        policy_evaluation(mdp, np.array([0, 1, 2, 3]), 0.9)
    with pytest.raises(ValueError, match="sum to"):
        policy_evaluation(mdp, np.full((4, 3), 0.5), 0.9)
    with pytest.raises(ValueError, match="epsilon"):
        value_iteration(mdp, 0.9, epsilon=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        value_iteration(mdp, 0.9, max_iter=0)
    with pytest.raises(ValueError, match="V0"):
        value_iteration(mdp, 0.9, V0=np.zeros(3))
    with pytest.raises(ValueError, match="policy0"):
        policy_iteration(mdp, 0.9, policy0=np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match="max_iter"):
        policy_iteration(mdp, 0.9, max_iter=-1)
    # max_iter=0 allows no improvement: a start that is not optimal cannot be returned
    best = policy_iteration(mdp, 0.9).policy
    assert policy_iteration(mdp, 0.9, policy0=best, max_iter=0).improvements == 0
    worst = np.argmin(mdp.expected_reward[0], axis=1)         # the myopically worst actions
    assert not np.array_equal(worst, best)
    with pytest.raises(RuntimeError, match="max_iter=0"):
        policy_iteration(mdp, 0.9, policy0=worst, max_iter=0)
    with pytest.raises(ValueError, match="FiniteMDP"):
        value_iteration("not an mdp", 0.9)
    allowed = np.ones((4, 3), dtype=bool)
    allowed[0, 1] = False
    masked = mdp.replace(allowed=allowed)
    with pytest.raises(ValueError, match="forbidden"):
        policy_iteration(masked, 0.9, policy0=np.array([1, 0, 0, 0]))
