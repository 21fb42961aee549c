"""Exploration in riverswim (Chapter 13, Example 1.5): planning in many models, PSRL, optimism, dithering.

The planners are checked against :mod:`course.dp` model by model and, for the optimistic step,
against a brute-force search over a grid of the simplex.  The learning agents are checked on
riverswim with fixed seeds; Monte Carlo tolerances use standard errors over the runs (Z = 4) or
the exact binomial law of the first episode.
"""

import itertools

import numpy as np
import pytest

from bruteforce import random_mdp
from course.dp import backward_induction, evaluate, state_marginals
from course.examples.riverswim import riverswim
from course.exploration import (backward_induction_batch, epsilon_greedy_q_learning, evaluate_batch,
                                l1_radius, optimistic_backward_induction, optimistic_exploration, psrl)
from course.mdp import FiniteMDP

Z = 4.0
RIVER = dict(N=5, p=0.35, q=0.6, H=20)
EPISODES, RUNS = 100, 50


@pytest.fixture(scope="module")
def river():
    return riverswim(**RIVER)


@pytest.fixture(scope="module")
def psrl_run(river):
    return psrl(river, EPISODES, RUNS, 1)


@pytest.fixture(scope="module")
def dithering_run(river):
    return epsilon_greedy_q_learning(river, EPISODES, RUNS, 1, epsilon=0.1)


def random_kernels(rng, R, S, A):
    k = rng.random((R, S, A, S)) ** 2
    return k / k.sum(axis=-1, keepdims=True)


# --------------------------------------------------------------------------- planners

@pytest.mark.parametrize("masked", [False, True])
def test_backward_induction_batch_matches_dp_model_by_model(masked):
    rng = np.random.default_rng(0)
    mdp = random_mdp(rng, 4, 3, 5, stationary=True, masked=masked)
    kernels = random_kernels(rng, 6, 4, 3)
    V, policy = backward_induction_batch(kernels, mdp)
    assert V.shape == (6, 6, 4) and policy.shape == (6, 5, 4)
    for i in range(6):
        sol = backward_induction(mdp.replace(P=kernels[i]))
        np.testing.assert_allclose(V[i], sol.V, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(policy[i], sol.policy)


def test_evaluate_batch_matches_dp(river):
    rng = np.random.default_rng(1)
    H, S, A = river.horizon, river.n_states, river.n_actions
    det = rng.integers(0, A, (5, H, S))
    rand = rng.random((5, H, S, A))
    rand /= rand.sum(axis=-1, keepdims=True)
    for policies in (det, rand):
        V = evaluate_batch(river, policies)
        for i in range(5):
            np.testing.assert_allclose(V[i], evaluate(river, policies[i]), rtol=1e-12, atol=1e-12)


def test_optimistic_step_is_the_maximum_over_the_l1_ball():
    # H = 1, so V_0(s) = max_a max{q . r(s, a, .) : q in the simplex, ||q - p_hat||_1 <= radius}
    rng = np.random.default_rng(2)
    S, A, R = 3, 2, 4
    r = rng.random((S, A, S))
    mdp = FiniteMDP(np.full((S, A, S), 1 / S), r, np.full(S, 1 / S), horizon=1)
    p_hat = random_kernels(rng, R, S, A)
    radius = rng.uniform(0, 2.5, (R, S, A))
    V, _ = optimistic_backward_induction(p_hat, radius, mdp)
    m = 200
    grid = np.array([(i, j, m - i - j) for i, j in itertools.product(range(m + 1), repeat=2) if i + j <= m]) / m
    # every law is within slack = 3/m in L1 of a grid point, which then lies in the ball enlarged by
    # slack and is worse by at most slack * max|r| / 2: max(grid in ball) <= V <= max(grid in the
    # enlarged ball) + slack
    slack = 3 / m
    for i in range(R):
        for s in range(S):
            inner, outer = -np.inf, -np.inf
            for a in range(A):
                dist = np.abs(grid - p_hat[i, s, a]).sum(axis=1)
                values = grid @ r[s, a]
                if (dist <= radius[i, s, a]).any():
                    inner = max(inner, values[dist <= radius[i, s, a]].max())
                outer = max(outer, values[dist <= radius[i, s, a] + slack].max())
            assert inner - 1e-12 <= V[i, 0, s] <= outer + slack
            assert outer - inner < 0.05                      # the check is sharp


def test_optimistic_values_dominate_when_the_ball_contains_the_truth(river):
    rng = np.random.default_rng(3)
    P = river.P[0]
    noisy = P + 0.2 * rng.random((4,) + P.shape)
    noisy /= noisy.sum(axis=-1, keepdims=True)
    radius = np.abs(noisy - P).sum(axis=-1)                  # each ball just contains the true row
    V_opt, _ = optimistic_backward_induction(noisy, radius, river)
    V_star = backward_induction(river).V
    assert np.all(V_opt >= V_star - 1e-12)
    # radius 0: the empirical model itself; radius 2: jump to the best next state
    np.testing.assert_allclose(optimistic_backward_induction(noisy, 0 * radius, river)[0],
                               backward_induction_batch(noisy, river)[0], rtol=1e-12, atol=1e-12)
    V_any, _ = optimistic_backward_induction(noisy, 2 + 0 * radius, river)
    H = river.horizon
    np.testing.assert_allclose(V_any[:, 0], np.full((4, river.n_states), H), rtol=1e-12)


def test_l1_radius_formula():
    got = l1_radius([0, 1, 100], n_pairs=12, n_states=6, episode=3, horizon=20, delta=0.05)
    log_term = 6 * np.log(2) + np.log(12 * 3 * 20 / 0.05)
    np.testing.assert_allclose(got, np.sqrt(2 * log_term / np.array([1, 1, 100])))


# --------------------------------------------------------------------------- agents on riverswim

def test_psrl_regret_decreases_and_is_consistent_with_the_returns(psrl_run, river):
    assert psrl_run.optimal_value == pytest.approx(backward_induction(river).value)
    assert np.all(psrl_run.regret >= -1e-9) and np.all(psrl_run.regret <= psrl_run.optimal_value + 1e-9)
    early, late = psrl_run.regret[:, :10].mean(axis=1), psrl_run.regret[:, -10:].mean(axis=1)
    gap = early - late
    assert gap.mean() > Z * gap.std() / np.sqrt(RUNS)
    assert late.mean() < 0.1 * psrl_run.optimal_value
    # E[return of episode k | policy k] = V*(mu) - regret_k: the residuals average to zero
    residual = (psrl_run.returns - (psrl_run.optimal_value - psrl_run.regret)).mean(axis=1)
    assert abs(residual.mean()) <= Z * residual.std() / np.sqrt(RUNS)
    # the transitions seen are those of the true kernel (pooled over the runs)
    counts = psrl_run.transitions.sum(axis=0)
    assert counts.sum() == RUNS * EPISODES * river.horizon
    n = counts.sum(axis=-1)
    for s, a in zip(*np.nonzero(n > 2000)):
        freq = counts[s, a] / n[s, a]
        tol = Z * np.sqrt(river.P[0, s, a] * (1 - river.P[0, s, a]) / n[s, a]) + 1e-12
        assert np.all(np.abs(freq - river.P[0, s, a]) <= tol)


def test_psrl_reaches_the_far_bank_far_more_often_than_dithering(psrl_run, dithering_run):
    psrl_late = psrl_run.fraction_reached(EPISODES - 20)
    dither_late = dithering_run.fraction_reached(EPISODES - 20)
    assert psrl_late >= 0.6
    assert dither_late <= 0.25
    assert psrl_late >= 3 * dither_late
    # the dithering agent's regret hardly moves
    assert dithering_run.mean_regret[-20:].mean() > 0.8 * dithering_run.optimal_value


def test_first_dithering_episode_reaches_the_bank_with_the_random_walk_probability(river):
    # Q starts at 0, every action is greedy, so the first episode follows the uniform policy.
    # P(visit N within H steps) is the mass at N at time H once N is made absorbing.
    S, A, H = river.n_states, river.n_actions, river.horizon
    P = river.P[0].copy()
    P[S - 1] = 0.0
    P[S - 1, :, S - 1] = 1.0
    absorbing = FiniteMDP(P, np.zeros((S, A)), river.mu, horizon=H)
    p_reach = state_marginals(absorbing, np.full((H, S, A), 1 / A))[H, S - 1]
    n = 4000
    run = epsilon_greedy_q_learning(river, 1, n, 4, epsilon=0.1)
    freq = run.reached[:, 0].mean()
    assert abs(freq - p_reach) <= Z * np.sqrt(p_reach * (1 - p_reach) / n)
    assert p_reach < 0.05                                    # "rarely"


def test_optimistic_exploration_learns(river):
    run = optimistic_exploration(river, 60, 20, 5, radius_scale=0.3)
    early, late = run.regret[:, :10].mean(axis=1), run.regret[:, -10:].mean(axis=1)
    gap = early - late
    assert gap.mean() > Z * gap.std() / np.sqrt(20)
    assert run.fraction_reached(40) >= 0.5
    assert np.all(run.regret >= -1e-9)


def test_same_seed_same_learning_curve(river):
    a = psrl(river, 5, 3, 7)
    b = psrl(river, 5, 3, np.random.default_rng(7))
    np.testing.assert_array_equal(a.returns, b.returns)
    np.testing.assert_array_equal(a.regret, b.regret)


# --------------------------------------------------------------------------- errors

def test_errors_name_the_problem(river):
    rng = np.random.default_rng(0)
    timed = random_mdp(rng, 3, 2, 4, stationary=False)
    with pytest.raises(ValueError, match="stationary kernel"):
        psrl(timed, 2, 2, 0)
    with pytest.raises(ValueError, match="prior must be a positive"):
        psrl(river, 2, 2, 0, prior=0.0)
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        psrl(river, 0, 2, 0)
    with pytest.raises(ValueError, match="target_state must be an integer"):
        psrl(river, 2, 2, 0, target_state=9)
    with pytest.raises(ValueError, match="delta must lie in"):
        optimistic_exploration(river, 2, 2, 0, delta=1.5)
    with pytest.raises(ValueError, match="radius_scale must be nonnegative"):
        optimistic_exploration(river, 2, 2, 0, radius_scale=-1)
    with pytest.raises(ValueError, match="epsilon must be a probability"):
        epsilon_greedy_q_learning(river, 2, 2, 0, epsilon=2.0)
    with pytest.raises(ValueError, match="kernels must have shape"):
        backward_induction_batch(np.ones((2, 3, 2, 3)) / 3, river)
    with pytest.raises(ValueError, match="kernels must hold probability rows"):
        backward_induction_batch(np.ones((2, 6, 2, 6)), river)
    with pytest.raises(ValueError, match="radius must be nonnegative"):
        optimistic_backward_induction(np.ones((2, 6, 2, 6)) / 6, np.ones((2, 6)), river)
    with pytest.raises(ValueError, match="policies must have shape"):
        evaluate_batch(river, np.zeros((2, 3, 6), dtype=int))
    with pytest.raises(ValueError, match="no episode between"):
        psrl(river, 2, 2, 0).fraction_reached(5)
