"""Tests of course.policy_gradient against finite differences, enumeration and Monte Carlo error."""

from __future__ import annotations

import numpy as np
import pytest

from bruteforce import random_mdp, trajectories
from course.dp import backward_induction, evaluate
from course.laws import return_distribution
from course.mdp import FiniteMDP
from course.policy_gradient import (AscentResult, GradientEstimate, cvar_gradient, exact_cvar_gradient,
                                    exact_gradient, expected_utility_gradient, gradient_ascent, policy_cvar,
                                    reinforce_gradient, softmax_policy)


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
