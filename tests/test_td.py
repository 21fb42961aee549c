"""Tests of course.td (Chapter 10): sample-based learning against exact answers computed here.

The exact answers are independent of the code under test: backward induction, value
iteration and linear solves written as plain loops in this file, closed-form return laws,
and :mod:`course.dp` / :mod:`course.laws` (themselves tested against the enumeration of
trajectories).

Tolerances of the mean-value tests.  After n updates of an entry with step sizes 1/k, the
estimate is an average of n targets, and a Monte Carlo average of n returns has a standard
error at most ``sigma / sqrt(n)``, where ``sigma`` bounds the standard deviation of the return
by Popoviciu's inequality (half the width of its range).  With a slower step ``alpha_n`` the
estimate forgets old targets and fluctuates like ``sigma * sqrt(alpha_n / 2)``, so the yardstick
is ``sigma * sqrt(max(1/n, alpha_n))``.  The estimates also bootstrap on earlier, noisier
estimates, so we allow ``Z_TOL = 4`` yardsticks per entry and per run, computed from the actual
visit counts; over other seeds the largest observed ratio stays near 2.  A missing or misplaced
bootstrap term moves an estimate by a constant, which this tolerance detects once entries have
a few hundred visits.
"""

from __future__ import annotations

from statistics import NormalDist

import numpy as np
import pytest

from bruteforce import random_policy
from course.dp import evaluate, state_marginals
from course.examples import riverswim
from course.laws import return_distribution
from course.mdp import FiniteMDP
from course.policies import uniform_policy
from course.td import (ConstantSchedule, LearningCurve, PolynomialSchedule, _epsilon_greedy, q_learning,
                       quantile_levels, quantile_td, sarsa, td0)

#: Allowed number of Monte Carlo standard errors (see the module docstring).
Z_TOL = 4.0


def dense_mdp(seed, S=3, A=2, H=3, stationary=False, allowed=None, mu=None):
    """A small MDP whose kernel rows are all positive (every state reachable at every t >= 1)."""
    rng = np.random.default_rng(seed)
    lead = () if stationary else (H,)
    P = rng.dirichlet(2.0 * np.ones(S), size=lead + (S, A))
    r = rng.random(lead + (S, A, S))
    mu = np.full(S, 1.0 / S) if mu is None else mu
    return FiniteMDP(P, r, mu, allowed=allowed, horizon=H)


def assert_within_standard_errors(estimate, exact, visits, sigma, step=None, min_visits=30,
                                  min_fraction=0.5):
    """Check each run and the average of the runs against the yardstick of the module docstring.

    Each run: ``|estimate - exact| <= Z_TOL * sigma * sqrt(max(1/n, step(n)))`` on the entries
    with n >= min_visits updates (``step`` is the schedule used, None for 1/n).  The average of the
    R independent runs: the same with the yardstick divided by sqrt(R), on the entries every run
    visited enough.  At least ``min_fraction`` of the entries must be checked.
    """
    estimate, visits = np.asarray(estimate), np.asarray(visits)
    exact = np.broadcast_to(exact, estimate.shape)
    sigma = np.broadcast_to(sigma, estimate.shape)
    ok = visits >= min_visits
    assert ok.mean() >= min_fraction, "too few entries were visited for the test to mean anything"
    n = np.maximum(visits, 1).astype(float)
    rate = 1.0 / n if step is None else np.maximum(1.0 / n, step(n))
    yardstick = sigma * np.sqrt(rate)
    z = np.abs(estimate - exact)[ok] / yardstick[ok]
    assert z.max() <= Z_TOL, f"largest error of a run is {z.max():.2f} yardsticks"
    R, all_ok = estimate.shape[0], ok.all(axis=0)
    z_mean = np.abs(estimate.mean(axis=0) - exact[0])[all_ok] / (yardstick.mean(axis=0)[all_ok] / np.sqrt(R))
    assert z_mean.max() <= Z_TOL, f"largest error of the average of the runs is {z_mean.max():.2f} yardsticks"


def backward_induction_loop(mdp):
    """Optimal Q (H, S, A) by a plain loop, -inf on forbidden actions."""
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    Q = np.full((H, S, A), -np.inf)
    V = np.zeros(S)
    for t in range(H - 1, -1, -1):
        for s in range(S):
            for a in range(A):
                if mdp.allowed[t, s, a]:
                    Q[t, s, a] = sum(mdp.P[t, s, a, k] * (mdp.r[t, s, a, k] + V[k]) for k in range(S))
        V = Q[t].max(axis=1)
    return Q


def value_iteration_loop(mdp, gamma, sweeps=2000):
    """Optimal discounted Q (S, A) of a stationary MDP by value iteration (error gamma**sweeps)."""
    S, A = mdp.n_states, mdp.n_actions
    Q = np.zeros((S, A))
    for _ in range(sweeps):
        V = Q.max(axis=1)
        Q = np.array([[sum(mdp.P[0, s, a, k] * (mdp.r[0, s, a, k] + gamma * V[k]) for k in range(S))
                       for a in range(A)] for s in range(S)])
    return Q


def popoviciu_sigma(mdp):
    """(H,) half-widths of the range of the reward-to-go from each time (bounds its std)."""
    width = float(mdp.r.max() - mdp.r.min())
    return (mdp.horizon - np.arange(mdp.horizon)) * width / 2.0


# ------------------------------------------------------------------------------- schedules

def test_schedules_give_the_stated_rates():
    n = np.array([1, 2, 10, 1000])
    np.testing.assert_allclose(PolynomialSchedule(0.7)(n), n ** -0.7)
    np.testing.assert_allclose(PolynomialSchedule(1.0, scale=5.0, offset=4.0)(n), 5.0 / (n + 4.0))
    np.testing.assert_array_equal(ConstantSchedule(0.25)(n), np.full(4, 0.25))
    with pytest.raises(ValueError, match="exceeds 1"):
        PolynomialSchedule(1.0, scale=2.0)
    with pytest.raises(ValueError, match="omega must be nonnegative"):
        PolynomialSchedule(-0.5)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        ConstantSchedule(1.5)


def test_epsilon_greedy_has_the_stated_law():
    # 3 actions, action 2 forbidden, action 1 greedy: P(1) = 1 - eps + eps/2, P(0) = eps/2
    rng = np.random.default_rng(11)
    n, eps = 200_000, 0.3
    q = np.tile([0.0, 1.0, 5.0], (n, 1))
    allowed = np.tile([True, True, False], (n, 1))
    a = _epsilon_greedy(q, allowed, np.full(n, eps), rng)
    bound = 5 * np.sqrt(0.25 / n)
    assert not (a == 2).any()
    assert abs(np.mean(a == 0) - eps / 2) < bound
    # ties are broken uniformly among the greedy actions
    a = _epsilon_greedy(np.zeros((n, 3)), np.ones((n, 3), dtype=bool), np.zeros(n), rng)
    np.testing.assert_allclose(np.bincount(a, minlength=3) / n, np.full(3, 1 / 3), atol=bound)
    # without a mask (every action admissible), eps = 1 is uniform exploration
    a = _epsilon_greedy(q, None, np.ones(n), rng)
    np.testing.assert_allclose(np.bincount(a, minlength=3) / n, np.full(3, 1 / 3), atol=bound)


# ----------------------------------------------------------------------------------- TD(0)

def test_td0_finite_horizon_converges_to_evaluate():
    mdp = dense_mdp(1)
    policy = np.random.default_rng(5).dirichlet(np.ones(2), size=(3, 3))
    res = td0(mdp, policy, 2000, rng=2, runs=16, step_size=PolynomialSchedule(1.0))
    exact = evaluate(mdp, policy)
    np.testing.assert_allclose(res.exact, exact)
    assert res.V.shape == (16, 4, 3) and res.visits.shape == (16, 3, 3)
    np.testing.assert_array_equal(res.V[:, 3], 0.0)
    assert_within_standard_errors(res.V[:, :3], exact[:3], res.visits, popoviciu_sigma(mdp)[:, None])
    # every episode updates one entry per time: the counts add up
    np.testing.assert_array_equal(res.visits.sum(axis=2), 2000)


def test_td0_and_q_learning_on_the_tiny_variants(tiny_mdp):
    # time-dependent or stationary kernels, rewards with or without the next state, masks
    policy = random_policy(np.random.default_rng(8), tiny_mdp)
    H = tiny_mdp.horizon
    sigma = popoviciu_sigma(tiny_mdp)
    ev = td0(tiny_mdp, policy, 1500, rng=40, runs=4, step_size=PolynomialSchedule(1.0))
    assert_within_standard_errors(ev.V[:, :H], evaluate(tiny_mdp, policy)[:H], ev.visits, sigma[:, None],
                                  min_fraction=0.3)
    ctl = q_learning(tiny_mdp, 1500, rng=41, runs=4, epsilon=1.0, step_size=PolynomialSchedule(1.0))
    Q_star = backward_induction_loop(tiny_mdp)
    allowed = np.asarray(tiny_mdp.allowed)
    assert (np.isneginf(ctl.Q) == ~allowed).all()
    ok = np.broadcast_to(allowed, ctl.Q.shape)
    assert_within_standard_errors(np.where(ok, ctl.Q, 0.0), np.where(allowed, Q_star, 0.0),
                                  np.where(ok, ctl.visits, 0), sigma[:, None, None], min_fraction=0.3)


def test_td0_on_riverswim_converges_to_evaluate():
    mdp = riverswim(3, 0.4, 0.5, 6)
    always_right = np.ones((6, 4), dtype=np.int64)
    step = PolynomialSchedule(0.7)
    res = td0(mdp, always_right, 3000, rng=3, runs=8, step_size=step)
    assert_within_standard_errors(res.V[:, :6], evaluate(mdp, always_right)[:6], res.visits,
                                  popoviciu_sigma(mdp)[:, None], step)
    errors = res.curve.errors
    assert errors[:, -1].max() < errors[:, 0].min() / 10


def test_td0_with_step_one_on_a_deterministic_chain_propagates_one_step_per_episode():
    # states 0 -> 1 -> 2 -> 2 for sure, rewards 1, 2, 3: with alpha = 1 each episode copies the
    # targets r + V[t+1] seen, so after k episodes the last k times are exact and V[0] = sum of k rewards
    H = 3
    P = np.zeros((3, 1, 3))
    P[0, 0, 1] = P[1, 0, 2] = P[2, 0, 2] = 1.0
    r = np.array([[1.0], [2.0], [3.0]])
    mdp = FiniteMDP(P, r, np.array([1.0, 0.0, 0.0]), horizon=H)
    policy = np.zeros((H, 3), dtype=np.int64)
    path = [0, 1, 2]
    for k, v0 in [(1, 1.0), (2, 1.0 + 2.0), (3, 6.0)]:
        res = td0(mdp, policy, k, rng=0, step_size=1.0)
        assert res.V[0, 0, 0] == v0
    np.testing.assert_array_equal(res.V[0, np.arange(H), path], [6.0, 5.0, 3.0])


def test_td0_discounted_converges_to_the_linear_solve():
    gamma = 0.8
    mdp = dense_mdp(2, stationary=True)
    policy = np.random.default_rng(6).dirichlet(np.ones(2), size=3)  # stationary (S, A)
    step = PolynomialSchedule(0.7)
    res = td0(mdp, policy, 2000, rng=4, runs=16, gamma=gamma, step_size=step)
    P_pi = np.einsum("sa,sak->sk", policy, mdp.P[0])
    r_pi = np.einsum("sa,sak,sak->s", policy, mdp.P[0], mdp.r[0])
    exact = np.linalg.solve(np.eye(3) - gamma * P_pi, r_pi)
    np.testing.assert_allclose(res.exact, exact, rtol=1e-12)
    assert res.V.shape == (16, 3)
    sigma = float(mdp.r.max() - mdp.r.min()) / (2 * (1 - gamma))
    assert_within_standard_errors(res.V, exact, res.visits, sigma, step)
    assert res.visits.sum(axis=1).tolist() == [2000 * 3] * 16  # one stream of episodes * H steps


def test_learning_curve_is_the_weighted_root_mean_square_error():
    mdp = dense_mdp(3)
    policy = np.zeros((3, 3), dtype=np.int64)
    res = td0(mdp, policy, 50, rng=1, runs=3, checkpoints=[10, 20], initial_value=2.0)
    np.testing.assert_array_equal(res.curve.checkpoints, [0, 10, 20, 50])
    m = state_marginals(mdp, policy)[:3] / 3  # a decision time drawn uniformly
    exact = evaluate(mdp, policy)[:3]
    by_hand = np.sqrt(((res.V[:, :3] - exact) ** 2 * m).sum(axis=(1, 2)))
    np.testing.assert_allclose(res.curve.errors[:, -1], by_hand, rtol=1e-12)
    np.testing.assert_allclose(res.curve.errors[:, 0], np.sqrt((((2.0 - exact) ** 2) * m).sum()), rtol=1e-12)


def test_band_is_a_normal_interval_over_runs():
    errors = np.array([[1.0, 2.0], [3.0, 2.0], [2.0, 2.0], [2.0, 6.0]])
    mean, low, high = LearningCurve(np.array([0, 1]), errors, "x").band(0.95)
    np.testing.assert_allclose(mean, [2.0, 3.0])
    half = NormalDist().inv_cdf(0.975) * errors.std(axis=0, ddof=1) / 2.0  # 4 runs: sqrt(4) = 2
    np.testing.assert_allclose(high - mean, half)
    np.testing.assert_allclose(mean - low, half)


# ---------------------------------------------------------------------- SARSA and Q-learning

def test_q_learning_converges_to_backward_induction():
    mdp = dense_mdp(1, mu=[0.6, 0.3, 0.1])
    res = q_learning(mdp, 2000, rng=10, runs=16, epsilon=1.0, step_size=PolynomialSchedule(1.0))
    Q_star = backward_induction_loop(mdp)
    np.testing.assert_allclose(res.exact_Q, Q_star, rtol=1e-12)
    assert res.Q.shape == (16, 3, 3, 2)
    assert_within_standard_errors(res.Q, Q_star, res.visits, popoviciu_sigma(mdp)[:, None, None])
    # the greedy policies are scored by their exact value
    V_greedy = np.array([mdp.mu @ evaluate(mdp, pol)[0] for pol in res.policy])
    np.testing.assert_allclose(res.greedy_curve.errors[:, -1], res.optimal_value - V_greedy, atol=1e-12)
    assert res.greedy_curve.errors[:, -1].mean() < 0.01


def test_q_learning_maximizes_over_admissible_actions_only():
    allowed = np.ones((3, 3, 2), dtype=bool)
    allowed[:, 1, 1] = False
    mdp = dense_mdp(4, allowed=allowed)
    # optimistic start at 2 (above the values with one or two steps to go): the updates (step 1/n)
    # wash it out of every admissible entry, while a forbidden entry would keep its 2 and inflate
    # the Q of the steps before it if it were counted in a max
    res = q_learning(mdp, 2000, rng=12, runs=8, epsilon=1.0, step_size=PolynomialSchedule(1.0),
                     initial_q=2.0)
    Q_star = backward_induction_loop(mdp)
    assert np.isneginf(res.Q[:, :, 1, 1]).all() and np.isneginf(Q_star[:, 1, 1]).all()
    assert (res.policy[:, :, 1] == 0).all()
    assert (res.visits[:, :, 1, 1] == 0).all()  # exploration never tries a forbidden action
    ok = np.broadcast_to(allowed, res.Q.shape)
    assert_within_standard_errors(np.where(ok, res.Q, 0.0), np.where(allowed, Q_star, 0.0),
                                  np.where(ok, res.visits, 0), popoviciu_sigma(mdp)[:, None, None])


def test_q_learning_discounted_converges_to_value_iteration():
    gamma = 0.7
    mdp = dense_mdp(5, stationary=True)
    step = PolynomialSchedule(0.7)
    res = q_learning(mdp, 3000, rng=13, runs=8, epsilon=1.0, gamma=gamma, step_size=step)
    Q_star = value_iteration_loop(mdp, gamma)
    np.testing.assert_allclose(res.exact_Q, Q_star, rtol=1e-10)
    assert res.Q.shape == (8, 3, 2) and res.policy.shape == (8, 3)
    sigma = float(mdp.r.max() - mdp.r.min()) / (2 * (1 - gamma))
    assert_within_standard_errors(res.Q, Q_star, res.visits, sigma, step)


def epsilon_greedy_q_loop(mdp, eps):
    """Q of the policy that is eps-greedy in its own Q (finite horizon, computed backward)."""
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    Q = np.zeros((H, S, A))
    V = np.zeros(S)
    for t in range(H - 1, -1, -1):
        for s in range(S):
            for a in range(A):
                Q[t, s, a] = sum(mdp.P[t, s, a, k] * (mdp.r[t, s, a, k] + V[k]) for k in range(S))
        V = (1 - eps) * Q[t].max(axis=1) + eps * Q[t].mean(axis=1)
    return Q


def test_sarsa_with_constant_epsilon_learns_its_own_policy_and_q_learning_does_not():
    mdp = dense_mdp(1)
    r = np.array(mdp.r)
    r[:, :, 1] -= 2.0  # action 1 costs 2 more: exploring it is expensive, so Q_eps and Q* differ
    mdp = mdp.replace(r=r)
    eps = 0.5
    Q_eps, Q_star = epsilon_greedy_q_loop(mdp, eps), backward_induction_loop(mdp)
    sigma = popoviciu_sigma(mdp)[:, None, None]
    on = sarsa(mdp, 2000, rng=20, runs=8, epsilon=eps, step_size=PolynomialSchedule(1.0))
    off = q_learning(mdp, 2000, rng=21, runs=8, epsilon=eps, step_size=PolynomialSchedule(1.0))
    assert_within_standard_errors(on.Q, Q_eps, on.visits, sigma)
    assert_within_standard_errors(off.Q, Q_star, off.visits, sigma)
    # before the last step, exploring costs about eps/2 * 2 = 0.5 per remaining step: the two
    # targets differ by several times the errors, so each algorithm is closer to its own target
    gap = np.abs(Q_eps - Q_star)[:2]
    assert gap.min() > 0.4
    assert np.abs(on.Q - Q_eps)[:, :2].max() < gap.min() / 2
    assert np.abs(off.Q - Q_star)[:, :2].max() < gap.min() / 2


@pytest.mark.parametrize("algorithm", [sarsa, q_learning])
@pytest.mark.parametrize("gamma", [1.0, 0.5])
def test_exploration_rate_sees_each_visit_once(algorithm, gamma):
    # one state, two actions: the rate epsilon(n) is asked once per decision, with n the visit
    # count of (t, s) that decision makes.  Finite horizon: E episodes of H decisions visit each
    # (t, s) E times.  Discounted: one stream of E * H transitions, whose decisions count 1, 2, ...
    # (SARSA also picks the action after the last transition, one more decision.)
    H, E, R = 3, 4, 2
    mdp = FiniteMDP(np.ones((1, 2, 1)), np.zeros((1, 2, 1)), np.array([1.0]), horizon=H)
    seen = []

    def epsilon(counts):
        seen.extend(np.asarray(counts).tolist())
        return np.full(np.shape(counts), 0.5)

    algorithm(mdp, E, rng=0, runs=R, epsilon=epsilon, gamma=gamma)
    if gamma == 1.0:
        expected = list(range(1, E + 1)) * H * R
    else:
        expected = list(range(1, E * H + 1 + (algorithm is sarsa))) * R
    assert sorted(seen) == sorted(expected)


def test_sarsa_with_decaying_epsilon_approaches_optimal():
    mdp = dense_mdp(1)
    res = sarsa(mdp, 4000, rng=22, runs=16)  # epsilon = 1/sqrt(visits of the state)
    Q_star = backward_induction_loop(mdp)
    gaps = res.greedy_curve.errors
    assert gaps[:, -1].mean() < 0.01 and gaps[:, -1].mean() < gaps[:, 0].mean() / 20
    # the greedy actions' values approach the optimal values (the others are tried less and less)
    assert np.abs(res.Q.max(axis=3) - Q_star.max(axis=2)).max() < 0.15
    assert res.curve.errors[:, -1].max() < res.curve.errors[:, 0].min() / 5


# ------------------------------------------------------------------------------- quantile TD

def dyadic_chain(H=3):
    """Two states, next state uniform; the reward 2**(H-1-t) is paid when the next state is 1.

    The reward-to-go from (t, s) is uniform on {0, ..., 2**(H-t) - 1} (binary digits), whose
    CDF jumps at multiples of 2**-(H-t): with n = 2**H levels (2i-1)/(2n), every level sits at
    least 1/(2n) away from a jump, and the quantile at level tau is floor(tau * 2**(H-t)).
    """
    P = np.full((2, 1, 2), 0.5)
    r = np.zeros((H, 2, 1, 2))
    for t in range(H):
        r[t, :, :, 1] = 2.0 ** (H - 1 - t)
    return FiniteMDP(P, r, np.array([1.0, 0.0]), horizon=H)


@pytest.mark.parametrize("case", ["dyadic", "riverswim"])
def test_quantile_td_approaches_the_quantiles_of_the_exact_return_law(case):
    if case == "dyadic":
        mdp, n, tol = dyadic_chain(3), 8, 0.3
        taus = quantile_levels(n)
        closed_form = np.floor(taus[None, :] * 2.0 ** (3 - np.arange(4))[:, None])  # (H+1, n)
        closed_form = np.repeat(closed_form[:, None, :], 2, axis=1)              # (H+1, S, n)
    else:
        # riverswim with N = 1 and p = q = 1/2, always R: from the left bank a step pays 0 or 1
        # (stay or cross, 1/2 each), from the right bank it pays 1 for sure.  With two steps to
        # go the reward-to-go is 0, 1, 2 with probabilities 1/4, 1/4, 1/2 from the left bank and
        # 2 from the right bank; with one step, 0 or 1 (1/2 each) and 1.  At the levels 1/8, 3/8,
        # 5/8, 7/8 the quantiles are:
        mdp, n, tol = riverswim(1, 0.5, 0.5, 2), 4, 0.2
        taus = quantile_levels(n)
        closed_form = np.array([[[0, 1, 2, 2], [2, 2, 2, 2]],
                                [[0, 0, 1, 1], [1, 1, 1, 1]],
                                [[0, 0, 0, 0], [0, 0, 0, 0]]], dtype=float)
    H, S = mdp.horizon, mdp.n_states
    policy = np.zeros((H, S), dtype=np.int64) if case == "dyadic" else np.ones((H, S), dtype=np.int64)
    res = quantile_td(mdp, policy, 3000, rng=30, n_quantiles=n, runs=8)
    np.testing.assert_allclose(res.taus, (2 * np.arange(1, n + 1) - 1) / (2 * n))
    assert res.theta.shape == (8, H + 1, S, n)
    np.testing.assert_allclose(res.exact, closed_form)
    # the return laws of the tail problems agree with the closed forms too
    for t in range(H):
        tail = dyadic_chain(H - t) if case == "dyadic" else mdp.replace(horizon=H - t)
        for s in range(S):
            law = return_distribution(tail, policy[t:], state=s)
            np.testing.assert_allclose(law.quantile(taus), closed_form[t, s])
    reach = state_marginals(mdp, policy)[:H] > 0
    errors = np.abs(res.theta[:, :H] - res.exact[:H])
    assert errors[:, reach].max() < tol
    assert res.curve.errors[:, -1].max() < res.curve.errors[:, 0].min() / 5


def test_quantile_td_discounted_learns_a_deterministic_return():
    # state 0 pays 1 and moves to 1, state 1 pays 0 and moves to 0: the discounted returns are
    # the constants 1 / (1 - g^2) and g / (1 - g^2), so every quantile converges to them
    gamma = 0.5
    P = np.array([[[0.0, 1.0]], [[1.0, 0.0]]])
    mdp = FiniteMDP(P, np.array([[1.0], [0.0]]), np.array([1.0, 0.0]), horizon=10)
    res = quantile_td(mdp, np.zeros(2, dtype=np.int64), 500, rng=31, n_quantiles=5, runs=4, gamma=gamma,
                      step_size=PolynomialSchedule(0.6))
    assert res.theta.shape == (4, 2, 5) and res.exact is None and res.curve is None
    expected = np.array([1.0, gamma]) / (1 - gamma ** 2)
    np.testing.assert_allclose(res.theta, np.broadcast_to(expected[None, :, None], res.theta.shape), atol=0.05)


# ---------------------------------------------------------------------- runs and bad inputs

def test_runs_are_independent_and_reproducible():
    mdp = dense_mdp(1)
    policy = uniform_policy(mdp)
    a = td0(mdp, policy, 30, rng=7, runs=4)
    b = td0(mdp, policy, 30, rng=np.random.default_rng(7), runs=4)
    c = td0(mdp, policy, 30, rng=8, runs=4)
    np.testing.assert_array_equal(a.V, b.V)
    assert not np.array_equal(a.V, c.V)
    assert len({a.V[i].tobytes() for i in range(4)}) == 4  # different runs differ
    q1 = q_learning(mdp, 20, rng=9, runs=3)
    q2 = q_learning(mdp, 20, rng=9, runs=3)
    np.testing.assert_array_equal(q1.Q, q2.Q)
    assert len({q1.Q[i].tobytes() for i in range(3)}) == 3
    z1 = quantile_td(mdp, policy, 20, rng=9, n_quantiles=3, runs=3)
    z2 = quantile_td(mdp, policy, 20, rng=9, n_quantiles=3, runs=3)
    np.testing.assert_array_equal(z1.theta, z2.theta)
    assert len({z1.theta[i].tobytes() for i in range(3)}) == 3
    # the runs are independent copies: across many runs, the final estimates of two
    # neighbouring runs are uncorrelated (|corr| below 4 / sqrt(number of pairs))
    many = td0(mdp, policy, 5, rng=10, runs=2000).V[:, 0, 0]
    corr = np.corrcoef(many[0::2], many[1::2])[0, 1]
    assert abs(corr) < 4 / np.sqrt(1000)


def test_bad_inputs_raise_value_errors():
    mdp = dense_mdp(1)
    policy = np.zeros((3, 3), dtype=np.int64)
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        td0(mdp, policy, 0, rng=0)
    with pytest.raises(ValueError, match="runs must be a positive integer"):
        td0(mdp, policy, 5, rng=0, runs=0)
    with pytest.raises(ValueError, match="rng must be"):
        td0(mdp, policy, 5, rng=None)
    with pytest.raises(ValueError, match=r"gamma must lie in \[0, 1\]"):
        td0(mdp, policy, 5, rng=0, gamma=1.5)
    with pytest.raises(ValueError, match="needs a stationary MDP"):
        td0(mdp, policy, 5, rng=0, gamma=0.9)
    stationary = dense_mdp(1, stationary=True)
    with pytest.raises(ValueError, match="needs a stationary policy"):
        td0(stationary, np.array([[0, 0, 0], [1, 1, 1], [0, 0, 0]]), 5, rng=0, gamma=0.9)
    with pytest.raises(ValueError, match="step_size must be positive"):
        td0(mdp, policy, 5, rng=0, step_size=0.0)
    with pytest.raises(ValueError, match=r"step_size returned the rate 2.0, outside \(0, 1\]"):
        td0(mdp, policy, 5, rng=0, step_size=lambda n: 2.0 * np.ones(n.shape))
    with pytest.raises(ValueError, match=r"epsilon must lie in \[0, 1\], got -0.1"):
        q_learning(mdp, 5, rng=0, epsilon=-0.1)
    with pytest.raises(ValueError, match=r"step_size must lie in \[0, 1\], got 1.5"):
        sarsa(mdp, 5, rng=0, step_size=1.5)
    with pytest.raises(ValueError, match="epsilon must be a number, a schedule or a callable"):
        sarsa(mdp, 5, rng=0, epsilon="greedy")
    with pytest.raises(ValueError, match="n_quantiles must be a positive integer"):
        quantile_td(mdp, policy, 5, rng=0, n_quantiles=0)
    with pytest.raises(ValueError, match=r"checkpoints must lie in 0..5"):
        td0(mdp, policy, 5, rng=0, checkpoints=[2, 7])
    with pytest.raises(ValueError, match="needs a Markov policy"):
        td0(mdp, lambda t, history: 0, 5, rng=0)
    with pytest.raises(ValueError, match="initial_value must be a finite real number"):
        td0(mdp, policy, 5, rng=0, initial_value=float("nan"))
    with pytest.raises(ValueError, match="mdp must be a FiniteMDP"):
        td0("riverswim", policy, 5, rng=0)
    curve = td0(mdp, policy, 5, rng=0).curve
    with pytest.raises(ValueError, match="at least 2 runs"):
        curve.band()
    with pytest.raises(ValueError, match=r"level must lie in \(0, 1\)"):
        td0(mdp, policy, 5, rng=0, runs=2).curve.band(1.0)
