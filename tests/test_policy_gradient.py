"""Tests of course.policy_gradient against finite differences, enumeration and Monte Carlo error."""

from __future__ import annotations

import numpy as np
import pytest

from bruteforce import random_mdp, trajectories
from course.dp import backward_induction, evaluate
from course.laws import return_distribution
from course.mdp import FiniteMDP
from course.policy_gradient import (AscentResult, AscentRuns, GradientEstimate, cvar_gradient,
                                    exact_cvar_gradient, exact_gradient, expected_utility_gradient, gradient_ascent,
                                    gradient_ascent_runs, policy_cvar, reinforce_gradient, softmax_policy)


def mean_return(mdp, theta):
    """J(theta) computed directly by dynamic programming (the truth for finite differences)."""
    return float(mdp.mu @ evaluate(mdp, softmax_policy(theta, mdp.allowed))[0])


def exact_cvar(mdp, theta, alpha):
    return float(return_distribution(mdp, softmax_policy(theta, mdp.allowed)).cvar(alpha))


def central_differences(f, theta, h):
    grad = np.zeros_like(theta)
    for idx in np.ndindex(theta.shape):
        e = np.zeros_like(theta)
        e[idx] = h
        grad[idx] = (f(theta + e) - f(theta - e)) / (2 * h)
    return grad


def brute_utility_gradient(mdp, theta, utility):
    """sum over trajectories of p(omega) u(W(omega)) grad log p(omega), by enumeration."""
    pi = softmax_policy(theta, mdp.allowed)
    grad = np.zeros_like(pi)
    for tr in trajectories(mdp, pi):
        score = np.zeros_like(pi)
        for t, (s, a) in enumerate(zip(tr.states[:-1], tr.actions)):
            score[t, s] -= pi[t, s]
            score[t, s, a] += 1.0
        grad += tr.probability * utility(tr.ret) * score
    return grad


def assert_within_mc_error(estimate: GradientEstimate, truth, z=5.0):
    """|estimate - truth| <= z standard errors, coordinate by coordinate (exact where stderr is 0)."""
    gap = np.abs(estimate.gradient - truth)
    assert np.all(gap <= z * estimate.stderr + 1e-12), float(np.max(gap / (estimate.stderr + 1e-300)))


@pytest.fixture
def small_mdp():
    """S=3, A=2, H=3 with a mask and rewards depending on the next state."""
    return random_mdp(np.random.default_rng(3), 3, 2, 3, masked=True)


def theta_for(mdp, seed=0):
    return np.random.default_rng(seed).normal(size=(mdp.horizon, mdp.n_states, mdp.n_actions))


# ------------------------------------------------------------------------------ the policy

def test_softmax_policy_is_the_normalized_exponential():
    rng = np.random.default_rng(1)
    theta = rng.normal(size=(2, 3, 4))
    allowed = rng.random((3, 4)) < 0.6
    allowed[:, 0] = True
    pi = softmax_policy(theta, allowed)
    direct = np.exp(theta) * allowed
    np.testing.assert_allclose(pi, direct / direct.sum(-1, keepdims=True), rtol=1e-13)
    assert np.all(pi[:, ~allowed] == 0.0)
    # adding a constant to a row does not change the policy, and huge parameters do not overflow
    np.testing.assert_allclose(softmax_policy(theta + 800.0, allowed), pi, rtol=1e-12)
    np.testing.assert_allclose(softmax_policy(np.zeros((1, 2, 2))), 0.5)


# ------------------------------------------------------------------------------ exact gradients

def test_exact_gradient_matches_finite_differences(tiny_mdp):
    theta = theta_for(tiny_mdp)
    grad = exact_gradient(tiny_mdp, theta)
    fd = central_differences(lambda th: mean_return(tiny_mdp, th), theta, 1e-5)
    np.testing.assert_allclose(grad, fd, atol=1e-8)
    assert np.all(grad[~np.asarray(tiny_mdp.allowed)] == 0.0)


def test_exact_gradient_matches_enumeration(tiny_mdp):
    theta = theta_for(tiny_mdp, 1)
    np.testing.assert_allclose(exact_gradient(tiny_mdp, theta),
                               brute_utility_gradient(tiny_mdp, theta, lambda w: w), atol=1e-12)


@pytest.mark.parametrize("name", ["identity", "square", "shortfall"])
def test_expected_utility_gradient_matches_enumeration(tiny_mdp, name):
    utility = {"identity": lambda w: w, "square": lambda w: w * w,
               "shortfall": lambda w: np.minimum(w - 0.5, 0.0)}[name]
    theta = theta_for(tiny_mdp, 2)
    np.testing.assert_allclose(expected_utility_gradient(tiny_mdp, theta, utility),
                               brute_utility_gradient(tiny_mdp, theta, utility), atol=1e-12)


def test_expected_utility_gradient_of_identity_is_exact_gradient():
    mdp = random_mdp(5, 4, 3, 5, integer_rewards=True)
    theta = theta_for(mdp, 3)
    np.testing.assert_allclose(expected_utility_gradient(mdp, theta, lambda w: w),
                               exact_gradient(mdp, theta), atol=1e-12)


# ------------------------------------------------------------------------------ REINFORCE

@pytest.mark.parametrize("baseline,reward_to_go", [("none", True), ("value", True), ("mean", True),
                                                   ("none", False), ("value", False)])
def test_reinforce_is_unbiased(small_mdp, baseline, reward_to_go):
    theta = theta_for(small_mdp, 4)
    est = reinforce_gradient(small_mdp, theta, 100_000, np.random.default_rng(11), baseline=baseline,
                             reward_to_go=reward_to_go)
    assert est.gradient.shape == theta.shape and est.n == 100_000
    assert_within_mc_error(est, exact_gradient(small_mdp, theta))
    # the objective is the mean return of the batch: within 5 standard errors of J, the standard
    # deviation of the return being at most half its range (Popoviciu), H times the reward range
    V = evaluate(small_mdp, softmax_policy(theta, small_mdp.allowed))
    sigma = small_mdp.horizon * np.ptp(np.asarray(small_mdp.r)) / 2
    assert abs(est.objective - small_mdp.mu @ V[0]) < 5 * sigma / np.sqrt(100_000)


def test_baselines_reduce_variance():
    """Shifting every reward by +5 inflates the variance without a baseline, not with one."""
    base = random_mdp(np.random.default_rng(6), 3, 2, 4, reward_on_next=False)
    mdp = FiniteMDP(base.P, np.asarray(base.r[..., 0]) + 5.0, base.mu)
    theta = theta_for(mdp, 5)
    total = {b: float(np.sum(reinforce_gradient(mdp, theta, 20_000, 7, baseline=b).stderr ** 2))
             for b in ("none", "value", "mean")}
    assert total["value"] < 0.1 * total["none"]
    assert total["mean"] < 0.5 * total["none"]


def test_baseline_array_is_the_value_baseline(small_mdp):
    theta = theta_for(small_mdp, 6)
    V = evaluate(small_mdp, softmax_policy(theta, small_mdp.allowed))
    a = reinforce_gradient(small_mdp, theta, 500, 3, baseline="value")
    b = reinforce_gradient(small_mdp, theta, 500, 3, baseline=V)
    np.testing.assert_allclose(a.gradient, b.gradient, atol=1e-13)


def test_one_trajectory_has_no_stderr(small_mdp):
    est = reinforce_gradient(small_mdp, theta_for(small_mdp), 1, 0, baseline="none")
    assert np.all(np.isnan(est.stderr)) and np.all(np.isfinite(est.gradient))


# ------------------------------------------------------------------------------ ascent

def test_gradient_ascent_increases_to_the_optimum(small_mdp):
    opt = backward_induction(small_mdp).value
    res = gradient_ascent(small_mdp, 1000, 3.0)
    assert isinstance(res, AscentResult) and res.values.shape == (1001,)
    assert np.all(np.diff(res.values) >= -1e-12)         # a small enough step never decreases J
    assert np.all(res.values <= opt + 1e-12)             # no Markov policy beats backward induction
    assert opt - res.values[-1] < 2e-3 < opt - res.values[0]
    assert res.values[-1] == pytest.approx(mean_return(small_mdp, res.theta), abs=1e-12)


def test_reinforce_ascent_improves(small_mdp):
    opt = backward_induction(small_mdp).value
    res = gradient_ascent(small_mdp, 100, 3.0, estimator="reinforce", n=2000, rng=1)
    assert opt - res.values[-1] < 0.1 * (opt - res.values[0])


def test_ascent_with_a_callable_estimator(small_mdp):
    res = gradient_ascent(small_mdp, 5, 0.5, estimator=lambda th, rng: exact_gradient(small_mdp, th))
    np.testing.assert_allclose(res.values, gradient_ascent(small_mdp, 5, 0.5).values)


# ------------------------------------------------------------------------------ CVaR

@pytest.fixture
def cvar_case():
    """An MDP with integer rewards and a level alpha halfway between two values of the CDF of W."""
    mdp = random_mdp(np.random.default_rng(5), 3, 2, 3, integer_rewards=True)
    theta = theta_for(mdp)
    law = return_distribution(mdp, softmax_policy(theta, mdp.allowed))
    levels = np.cumsum(law.probs)
    i = int(np.argmax(levels > 0.25))
    alpha = float((levels[i] + levels[i - 1]) / 2)
    assert min(levels[i] - alpha, alpha - levels[i - 1]) > 0.05  # the CVaR is smooth around theta
    return mdp, theta, alpha


def test_exact_cvar_gradient_matches_finite_differences(cvar_case):
    mdp, theta, alpha = cvar_case
    fd = central_differences(lambda th: exact_cvar(mdp, th, alpha), theta, 1e-6)
    grad = exact_cvar_gradient(mdp, theta, alpha)
    np.testing.assert_allclose(grad, fd, atol=1e-8)
    assert np.abs(grad).max() > 0.01
    assert policy_cvar(mdp, theta, alpha) == pytest.approx(exact_cvar(mdp, theta, alpha), abs=1e-14)


def test_sampled_cvar_gradient_matches_finite_differences(cvar_case):
    mdp, theta, alpha = cvar_case
    fd = central_differences(lambda th: exact_cvar(mdp, th, alpha), theta, 1e-6)
    est = cvar_gradient(mdp, theta, alpha, 200_000, np.random.default_rng(8))
    assert_within_mc_error(est, fd)
    assert est.objective == pytest.approx(exact_cvar(mdp, theta, alpha), abs=0.05)


def test_cvar_at_level_one_is_the_mean(small_mdp):
    theta = theta_for(small_mdp, 9)
    np.testing.assert_allclose(exact_cvar_gradient(small_mdp, theta, 1.0), exact_gradient(small_mdp, theta),
                               atol=1e-12)
    assert_within_mc_error(cvar_gradient(small_mdp, theta, 1.0, 50_000, 2), exact_gradient(small_mdp, theta))


def test_cvar_ascent_increases_the_cvar(cvar_case):
    mdp, _, alpha = cvar_case
    exact = gradient_ascent(mdp, 60, 2.0, estimator="cvar_exact", alpha=alpha)
    sampled = gradient_ascent(mdp, 60, 2.0, estimator="cvar", alpha=alpha, n=2000, rng=4)
    for res in (exact, sampled):
        assert res.cvars[-1] > res.cvars[0] + 0.5
        assert res.cvars[-1] == pytest.approx(exact_cvar(mdp, res.theta, alpha), abs=1e-12)


# ------------------------------------------------------------------------------ errors

def test_bad_inputs_raise(small_mdp):
    theta = theta_for(small_mdp)
    with pytest.raises(ValueError, match="theta must have shape"):
        exact_gradient(small_mdp, theta[:, :, :1])
    with pytest.raises(ValueError, match="finite"):
        exact_gradient(small_mdp, np.full_like(theta, np.nan))
    with pytest.raises(ValueError, match="allowed must have shape"):
        softmax_policy(theta, np.ones((4, 2), dtype=bool))
    with pytest.raises(ValueError, match="no admissible action"):
        softmax_policy(theta, np.zeros((3, 2), dtype=bool))
    with pytest.raises(ValueError, match="alpha must be a level"):
        exact_cvar_gradient(small_mdp, theta, 0.0)
    with pytest.raises(ValueError, match="alpha must be a level"):
        cvar_gradient(small_mdp, theta, 1.5, 10, 0)
    with pytest.raises(ValueError, match="baseline must be one of"):
        reinforce_gradient(small_mdp, theta, 10, 0, baseline="median")
    with pytest.raises(ValueError, match="baseline array must be finite"):
        reinforce_gradient(small_mdp, theta, 10, 0, baseline=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="needs n >= 2"):
        reinforce_gradient(small_mdp, theta, 1, 0, baseline="mean")
    with pytest.raises(ValueError, match="n must be an integer"):
        reinforce_gradient(small_mdp, theta, 0, 0)
    with pytest.raises(ValueError, match="rng must be"):
        reinforce_gradient(small_mdp, theta, 10, None)
    with pytest.raises(ValueError, match="utility must map"):
        expected_utility_gradient(small_mdp, theta, lambda w: np.zeros(2))
    with pytest.raises(ValueError, match="estimator must be one of"):
        gradient_ascent(small_mdp, 3, 0.1, estimator="newton")
    with pytest.raises(ValueError, match="needs alpha"):
        gradient_ascent(small_mdp, 3, 0.1, estimator="cvar_exact")
    with pytest.raises(ValueError, match="rng must be"):
        gradient_ascent(small_mdp, 3, 0.1, estimator="reinforce")
    with pytest.raises(ValueError, match="step_size must be"):
        gradient_ascent(small_mdp, 3, 0.0)
    with pytest.raises(ValueError, match="must return finite values"):
        gradient_ascent(small_mdp, 1, 0.1, estimator=lambda th, rng: np.zeros(3))


# ------------------------------------------------------------------------------ many runs at once

#: Batched and single runs add the same terms, some in another order (products for all the runs
#: at once): their results agree to the rounding of those sums.
SAME = {"rtol": 1e-12, "atol": 1e-12}


def assert_same_runs(runs: AscentRuns, singles: list[AscentResult]):
    """Run r of the batch is the single run r (same draws, so the same trajectories and results)."""
    assert isinstance(runs, AscentRuns) and len(runs) == len(singles)
    for r, one in enumerate(singles):
        np.testing.assert_allclose(runs.values[r], one.values, **SAME)
        np.testing.assert_allclose(runs.theta[r], one.theta, **SAME)
        np.testing.assert_allclose(runs.policy[r], one.policy, **SAME)
        assert (runs.cvars is None) == (one.cvars is None)
        if one.cvars is not None:
            np.testing.assert_allclose(runs.cvars[r], one.cvars, **SAME)
        assert isinstance(runs[r], AscentResult) and np.array_equal(runs[r].theta, runs.theta[r])


def test_runs_are_the_single_exact_runs(small_mdp):
    theta0 = theta_for(small_mdp, 4)
    sizes = [0.5, 1.0, 2.5]
    runs = gradient_ascent_runs(small_mdp, 25, sizes, theta0=theta0, alpha=0.3)
    assert_same_runs(runs, [gradient_ascent(small_mdp, 25, eta, theta0=theta0, alpha=0.3) for eta in sizes])
    starts = np.stack([theta_for(small_mdp, k) for k in range(3)])          # one start per run
    runs = gradient_ascent_runs(small_mdp, 10, 1.0, theta0=starts)
    assert_same_runs(runs, [gradient_ascent(small_mdp, 10, 1.0, theta0=th) for th in starts])


def test_runs_are_the_single_reinforce_runs(small_mdp):
    """Each run draws from its own generator as gradient_ascent does: the same trajectories."""
    ns, seeds, baselines = [3, 8, 8, 20, 2], [1, 2, 3, 4, np.random.default_rng(5)], ["none", "value", "mean", "value", "mean"]
    runs = gradient_ascent_runs(small_mdp, 15, 0.7, estimator="reinforce", n=ns, rng=seeds, baseline=baselines)
    seeds[-1] = np.random.default_rng(5)
    singles = [gradient_ascent(small_mdp, 15, 0.7, estimator="reinforce", n=n, rng=seed, baseline=b)
               for n, seed, b in zip(ns, seeds, baselines)]
    assert_same_runs(runs, singles)
    assert not np.allclose(runs.values[1], runs.values[3])          # different seeds, different runs


def test_runs_are_the_single_cvar_runs(cvar_case):
    mdp, _, alpha = cvar_case
    levels = [alpha, 0.5, 0.9, 1.0]
    runs = gradient_ascent_runs(mdp, 30, 2.0, estimator="cvar_exact", alpha=levels)
    assert_same_runs(runs, [gradient_ascent(mdp, 30, 2.0, estimator="cvar_exact", alpha=a) for a in levels])
    runs = gradient_ascent_runs(mdp, 10, 2.0, estimator="cvar", n=[300, 50], rng=[6, 7], alpha=[alpha, 0.6])
    assert_same_runs(runs, [gradient_ascent(mdp, 10, 2.0, estimator="cvar", n=n, rng=seed, alpha=a)
                            for n, seed, a in ((300, 6, alpha), (50, 7, 0.6))])


def test_runs_on_a_sparse_mdp(small_mdp):
    sparse = small_mdp.to_sparse()
    for options in ({}, {"estimator": "reinforce", "n": 6, "rng": 3}, {"estimator": "cvar_exact", "alpha": 0.4}):
        runs = gradient_ascent_runs(sparse, 8, [0.5, 1.5], **options)
        assert_same_runs(runs, [gradient_ascent(sparse, 8, eta, **options) for eta in (0.5, 1.5)])
        assert_same_runs(runs, [gradient_ascent(small_mdp, 8, eta, **options) for eta in (0.5, 1.5)])


def generous_gamble():
    """The game of the policy-gradient session (H09): safe or risky three times, the gamble won pays 3."""
    from course.examples.safe_or_risky import STATES, safe_or_risky

    book = safe_or_risky(3)
    rewards = np.array(book.r[0])
    rewards[:, :, STATES.index("got 2")] = 3.0
    return book.replace(r=rewards)


def test_the_session_panels_show_the_single_runs():
    """The policy-gradient session's panels batch their runs: the curves are those of the single runs."""
    game = generous_gamble()
    sizes = list(np.round(np.arange(0.25, 3.001, 0.25), 4))
    assert_same_runs(gradient_ascent_runs(game, 50, sizes), [gradient_ascent(game, 50, eta) for eta in sizes])
    seeds, baselines = [*range(6)] * 2, ["none"] * 6 + ["value"] * 6
    for eta, n in ((1.5, 10), (3.0, 100)):              # the start, and the far corner of the grid
        runs = gradient_ascent_runs(game, 50, eta, estimator="reinforce", n=n, rng=seeds, baseline=baselines)
        assert_same_runs(runs, [gradient_ascent(game, 50, eta, estimator="reinforce", n=n, rng=seed, baseline=b)
                                for seed, b in zip(seeds, baselines)])
    levels = [0.1, 0.25, 0.95]
    runs = gradient_ascent_runs(game, 100, 2.0, estimator="cvar_exact", alpha=levels)
    assert_same_runs(runs, [gradient_ascent(game, 100, 2.0, estimator="cvar_exact", alpha=a) for a in levels])


def test_runs_reject_bad_arguments(small_mdp):
    with pytest.raises(ValueError, match="same length"):
        gradient_ascent_runs(small_mdp, 3, [1.0, 2.0], estimator="reinforce", rng=[1, 2, 3])
    shared = np.random.default_rng(0)
    with pytest.raises(ValueError, match="its own generator"):
        gradient_ascent_runs(small_mdp, 3, [1.0, 2.0], estimator="reinforce", rng=shared)
    with pytest.raises(ValueError, match="a callable needs gradient_ascent"):
        gradient_ascent_runs(small_mdp, 3, 1.0, estimator=lambda th, g: th)
    with pytest.raises(ValueError, match="needs alpha"):
        gradient_ascent_runs(small_mdp, 3, 1.0, estimator="cvar_exact")
    with pytest.raises(ValueError, match="every run or for none"):
        gradient_ascent_runs(small_mdp, 3, 1.0, alpha=[0.5, None])
    with pytest.raises(ValueError, match="baseline must be one of"):
        gradient_ascent_runs(small_mdp, 3, 1.0, estimator="reinforce", rng=0, baseline="median")
    with pytest.raises(ValueError, match="needs n >= 2"):
        gradient_ascent_runs(small_mdp, 3, 1.0, estimator="reinforce", rng=0, n=1, baseline="mean")
    with pytest.raises(ValueError, match="step_size must be a positive"):
        gradient_ascent_runs(small_mdp, 3, [1.0, 0.0])
    with pytest.raises(ValueError, match="empty sequence"):
        gradient_ascent_runs(small_mdp, 3, [])
    with pytest.raises(ValueError, match="theta must have shape"):
        gradient_ascent_runs(small_mdp, 3, 1.0, theta0=np.zeros((1, 1, 1)))
