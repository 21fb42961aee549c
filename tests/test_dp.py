"""Tests of course.dp against the enumeration of trajectories (Theorem 1.14) and invariants."""

from __future__ import annotations

import numpy as np
import pytest

from bruteforce import (all_deterministic_markov, expectation, random_mdp, random_policy, tail_problem,
                        trajectories)
from course.dp import (TIE_RTOL, Solution, backward_induction, bellman_backup, evaluate,
                       occupation_measures, state_marginals)
from course.mdp import FiniteMDP
from course.policies import count_deterministic_markov


def brute_value(mdp, policy, state=None):
    return expectation(trajectories(mdp, policy, state=state), lambda tr: tr.ret)


def brute_values_all_times(mdp, policy):
    """V[t, s] = E_{t,s}[W_{t:H}] by enumerating the tail problems (Proposition 1.15)."""
    H, S = mdp.horizon, mdp.n_states
    V = np.zeros((H + 1, S))
    for t in range(H):
        sub, pol = tail_problem(mdp, policy, t)
        V[t] = [brute_value(sub, pol, state=s) for s in range(S)]
    return V


# ------------------------------------------------------------------------------ evaluate

@pytest.mark.parametrize("deterministic", [False, True])
def test_evaluate_matches_enumeration(tiny_mdp, deterministic):
    policy = random_policy(np.random.default_rng(7), tiny_mdp, deterministic=deterministic)
    V = evaluate(tiny_mdp, policy)
    assert V.shape == (tiny_mdp.horizon + 1, tiny_mdp.n_states)
    np.testing.assert_allclose(V, brute_values_all_times(tiny_mdp, policy), rtol=1e-12, atol=1e-12)
    assert tiny_mdp.mu @ V[0] == pytest.approx(brute_value(tiny_mdp, policy), rel=1e-12, abs=1e-12)


def test_evaluate_stationary_policy_forms(rng):
    mdp = random_mdp(rng, 3, 2, 4, stationary=True)
    det = np.array([1, 0, 1])
    np.testing.assert_allclose(evaluate(mdp, det), evaluate(mdp, np.tile(det, (4, 1))))
    probs = np.array([[0.3, 0.7], [1.0, 0.0], [0.5, 0.5]])
    np.testing.assert_allclose(evaluate(mdp, probs), evaluate(mdp, np.tile(probs, (4, 1, 1))))


# -------------------------------------------------------------------- backward induction

def test_backward_induction_is_best_deterministic_markov_policy(tiny_mdp):
    """V*_0(s) is the best brute-force value over all A^(SH) deterministic Markov policies."""
    sol = backward_induction(tiny_mdp)
    S = tiny_mdp.n_states
    best = np.full(S, -np.inf)
    count = 0
    for policy in all_deterministic_markov(tiny_mdp):
        count += 1
        values = [brute_value(tiny_mdp, policy, state=s) for s in range(S)]
        best = np.maximum(best, values)
    assert count == count_deterministic_markov(tiny_mdp)
    np.testing.assert_allclose(sol.V[0], best, rtol=1e-12, atol=1e-12)
    assert sol.value == pytest.approx(tiny_mdp.mu @ best, rel=1e-12, abs=1e-12)
    # the greedy policy attains the optimum at every time, and is admissible
    np.testing.assert_allclose(evaluate(tiny_mdp, sol.policy), sol.V, rtol=1e-12, atol=1e-12)
    chosen = np.take_along_axis(np.asarray(tiny_mdp.allowed), sol.policy[..., None], axis=2)
    assert chosen.all()


def test_bellman_optimality_equation(tiny_mdp):
    sol = backward_induction(tiny_mdp)
    assert isinstance(sol, Solution)
    H, S, A = tiny_mdp.horizon, tiny_mdp.n_states, tiny_mdp.n_actions
    assert sol.V.shape == (H + 1, S) and sol.Q.shape == (H, S, A) and sol.policy.shape == (H, S)
    np.testing.assert_array_equal(sol.V[H], 0.0)
    P, r, allowed = np.asarray(tiny_mdp.P), np.asarray(tiny_mdp.r), np.asarray(tiny_mdp.allowed)
    for t in range(H):
        # Q_t(s, a) = sum_s2 P_t(s2|s, a) (r_t(s, a, s2) + V_{t+1}(s2)), written out independently
        q = np.einsum("ijk,ijk->ij", P[t], r[t] + sol.V[t + 1][None, None, :])
        np.testing.assert_allclose(sol.Q[t][allowed[t]], q[allowed[t]], rtol=1e-12, atol=1e-12)
        assert np.all(sol.Q[t][~allowed[t]] == -np.inf)
        np.testing.assert_allclose(sol.V[t], np.where(allowed[t], q, -np.inf).max(1), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(sol.Q[t][np.arange(S), sol.policy[t]], sol.V[t], rtol=1e-12, atol=1e-12)
    assert sol.value == pytest.approx(float(tiny_mdp.mu @ sol.V[0]))


def test_solution_is_frozen(tiny_mdp):
    sol = backward_induction(tiny_mdp)
    with pytest.raises(AttributeError):
        sol.value = 0.0
    with pytest.raises(ValueError):
        sol.V[0, 0] = 1.0


def _one_step_mdp(rewards, horizon=1):
    """One state, len(rewards) actions, sure self-loop: Q_0(0, a) = rewards[a] (times H)."""
    A = len(rewards)
    P = np.ones((1, A, 1))
    return FiniteMDP(P, np.array(rewards, dtype=float)[None, :], [1.0], horizon=horizon)


def test_exact_ties_go_to_the_lowest_index():
    sol = backward_induction(_one_step_mdp([0.5, 2.0, 2.0, 2.0], horizon=3))
    np.testing.assert_array_equal(sol.policy, 1)
    sol = backward_induction(_one_step_mdp([0.0, 0.0]))
    np.testing.assert_array_equal(sol.policy, 0)


def test_rounding_ties_go_to_the_lowest_index():
    """0.1 + 0.2 and 0.3 + 0 are tied although the float sums differ (by 5.6e-17)."""
    # state 0: action 0 earns 0.3 and goes to the dead state 2; action 1 earns 0.1 and goes to
    # state 1, where every action earns 0.2.  Both give 0.3 in exact arithmetic.
    P = np.zeros((3, 2, 3))
    P[0, 0, 2] = P[0, 1, 1] = 1.0
    P[1, :, 2] = P[2, :, 2] = 1.0
    r = np.zeros((2, 3, 2))
    r[0, 0, 0], r[0, 0, 1] = 0.3, 0.1
    r[1, 1, :] = 0.2
    mdp = FiniteMDP(np.stack([P, P]), r, [1.0, 0.0, 0.0])
    sol = backward_induction(mdp)
    assert sol.Q[0, 0, 1] > sol.Q[0, 0, 0]  # the float sums are not equal ...
    assert sol.policy[0, 0] == 0             # ... but the tie goes to the lowest index
    assert sol.V[0, 0] == sol.Q[0, 0, 1]     # V holds the exact maximum


def test_tie_tolerance_is_relative_and_small():
    scale = 1e6
    below = _one_step_mdp([scale, scale * (1 + 0.5 * TIE_RTOL)])
    assert backward_induction(below).policy[0, 0] == 0
    above = _one_step_mdp([scale, scale * (1 + 10 * TIE_RTOL)])
    assert backward_induction(above).policy[0, 0] == 1
    tiny = _one_step_mdp([1e-12, 2e-12])  # no absolute tolerance: small rewards still count
    assert backward_induction(tiny).policy[0, 0] == 1


def test_many_actions_tie_breaking():
    """More than 8 actions takes the other code path of the greedy step."""
    rewards = np.zeros(12)
    rewards[[4, 7, 9]] = 1.0
    sol = backward_induction(_one_step_mdp(rewards, horizon=2))
    np.testing.assert_array_equal(sol.policy, 4)
    np.testing.assert_allclose(sol.V[:, 0], [2.0, 1.0, 0.0])


def test_forbidden_actions_are_skipped():
    """The forbidden action has the largest reward; it must be ignored."""
    P = np.ones((2, 3, 2)) / 2
    r = np.array([[1.0, 5.0, 2.0], [0.0, 9.0, -1.0]])
    allowed = np.array([[True, False, True], [True, False, True]])
    mdp = FiniteMDP(P, r, [0.5, 0.5], allowed=allowed, horizon=2)
    sol = backward_induction(mdp)
    np.testing.assert_array_equal(sol.policy, [[2, 0], [2, 0]])
    np.testing.assert_allclose(sol.V[:, 0], [2 + 1.0, 2.0, 0.0])  # 2 now, then 0.5 * 2 + 0.5 * 0
    assert np.all(sol.Q[:, :, 1] == -np.inf)
    q = bellman_backup(mdp, 0, sol.V[1])
    assert np.all(q[:, 1] == -np.inf)
    np.testing.assert_allclose(q[:, [0, 2]], sol.Q[0][:, [0, 2]])


def test_time_dependent_mask(rng):
    mdp = random_mdp(rng, 3, 2, 3, masked=True)
    assert not np.asarray(mdp.allowed).all()
    sol = backward_induction(mdp)
    chosen = np.take_along_axis(np.asarray(mdp.allowed), sol.policy[..., None], axis=2)
    assert chosen.all()


def test_bellman_backup_formula(tiny_mdp):
    V_next = np.linspace(-1.0, 2.0, tiny_mdp.n_states)
    P, r, allowed = np.asarray(tiny_mdp.P), np.asarray(tiny_mdp.r), np.asarray(tiny_mdp.allowed)
    for t in range(tiny_mdp.horizon):
        q = bellman_backup(tiny_mdp, t, V_next)
        assert q.shape == (tiny_mdp.n_states, tiny_mdp.n_actions)
        expected = (P[t] * (r[t] + V_next)).sum(-1)
        np.testing.assert_allclose(q[allowed[t]], expected[allowed[t]], rtol=1e-12, atol=1e-12)
        assert np.all(q[~allowed[t]] == -np.inf)


def test_bellman_backup_errors(tiny_mdp):
    S = tiny_mdp.n_states
    with pytest.raises(ValueError, match="V_next must have shape"):
        bellman_backup(tiny_mdp, 0, np.zeros(S + 1))
    with pytest.raises(ValueError, match="t must be an integer"):
        bellman_backup(tiny_mdp, tiny_mdp.horizon, np.zeros(S))
    with pytest.raises(ValueError, match="t must be an integer"):
        bellman_backup(tiny_mdp, -1, np.zeros(S))


# ------------------------------------------------------ marginals and occupation measures

def test_state_marginals_and_occupation_measures(tiny_mdp):
    policy = random_policy(np.random.default_rng(3), tiny_mdp)
    H, S, A = tiny_mdp.horizon, tiny_mdp.n_states, tiny_mdp.n_actions
    marg = np.zeros((H + 1, S))
    occ = np.zeros((H, S, A))
    for tr in trajectories(tiny_mdp, policy):
        marg[np.arange(H + 1), tr.states] += tr.probability
        occ[np.arange(H), tr.states[:-1], tr.actions] += tr.probability
    m = state_marginals(tiny_mdp, policy)
    d = occupation_measures(tiny_mdp, policy)
    assert m.shape == (H + 1, S) and d.shape == (H, S, A)
    np.testing.assert_allclose(m, marg, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(d, occ, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(m[0], tiny_mdp.mu)
    np.testing.assert_allclose(d.sum(-1), m[:-1], atol=1e-14)


def test_value_is_linear_in_occupation_measures(tiny_mdp):
    """Exercise 1.4: V(mu) = sum_t sum_{s,a} d_t(s, a) r_t(s, a)."""
    for deterministic in (False, True):
        policy = random_policy(np.random.default_rng(11), tiny_mdp, deterministic=deterministic)
        d = occupation_measures(tiny_mdp, policy)
        value = float(np.sum(d * np.asarray(tiny_mdp.expected_reward)))
        assert value == pytest.approx(brute_value(tiny_mdp, policy), rel=1e-12, abs=1e-12)
        assert value == pytest.approx(float(tiny_mdp.mu @ evaluate(tiny_mdp, policy)[0]), rel=1e-12, abs=1e-12)


def test_marginals_of_a_larger_chain_sum_to_one(rng):
    mdp = random_mdp(rng, 30, 3, 20, stationary=True)
    policy = random_policy(rng, mdp)
    m = state_marginals(mdp, policy)
    np.testing.assert_allclose(m.sum(1), 1.0, atol=1e-12)
    assert np.all(m >= 0)


# --------------------------------------------------------------------------------- errors

@pytest.mark.parametrize("method", [evaluate, state_marginals, occupation_measures])
def test_callable_policy_is_rejected(tiny_mdp, method):
    with pytest.raises(ValueError, match="Markov policy"):
        method(tiny_mdp, lambda t, history: 0)


@pytest.mark.parametrize("method", [evaluate, state_marginals, occupation_measures])
def test_bad_policy_shape_is_rejected(tiny_mdp, method):
    H, S = tiny_mdp.horizon, tiny_mdp.n_states
    with pytest.raises(ValueError, match="shape"):
        method(tiny_mdp, np.zeros((H + 1, S), dtype=int))
    with pytest.raises(ValueError, match="sum to"):
        method(tiny_mdp, np.full((H, S, tiny_mdp.n_actions), 0.9))
