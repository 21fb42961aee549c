"""Tests of course.approximation against backward induction, least squares and error bounds."""

from __future__ import annotations

import numpy as np
import pytest

from bruteforce import random_mdp, random_policy
from course.approximation import (FittedSolution, fit_linear, fitted_backward_induction, one_hot_features,
                                  polynomial_features, radial_basis_features)
from course.dp import backward_induction, evaluate
from course.examples import machine_replacement


@pytest.fixture(scope="module")
def machine():
    """Example 1.8 on a wear grid of step 0.25 (141 states) and the wear of each state."""
    mdp = machine_replacement(H=10, cell_width=0.25)
    wear = np.array([float(name.split()[1].rstrip("+")) for name in mdp.state_names])
    return mdp, wear


# ------------------------------------------------------------------------------ features

def test_feature_builders():
    np.testing.assert_array_equal(one_hot_features(3), np.eye(3))
    x = np.array([2.0, 5.0, 3.0, 11.0])
    phi = polynomial_features(x, 3)
    assert phi.shape == (4, 4) and np.all(phi[:, 0] == 1.0) and np.abs(phi).max() == pytest.approx(1.0)
    # the rescaled powers span the raw powers 1, x, x^2, x^3: projecting them loses nothing
    raw = x[:, None] ** np.arange(4)
    np.testing.assert_allclose(phi @ np.linalg.lstsq(phi, raw, rcond=None)[0], raw, rtol=1e-10)
    rbf = radial_basis_features(x, [2.0, 11.0], width=2.0)
    assert rbf.shape == (4, 3) and np.all(rbf[:, 0] == 1.0)
    np.testing.assert_allclose(rbf[:, 1], np.exp(-(x - 2.0) ** 2 / 8.0))
    assert rbf[0, 1] == 1.0 and rbf[3, 2] == 1.0
    grid = np.stack(np.meshgrid([0.0, 1.0], [0.0, 1.0]), -1).reshape(4, 2)
    np.testing.assert_allclose(radial_basis_features(grid, grid, 1.0, intercept=False).diagonal(), 1.0)


# ------------------------------------------------------------------------------ regression

def test_fit_linear_solves_the_weighted_ridge_normal_equations():
    rng = np.random.default_rng(2)
    phi, y = rng.normal(size=(12, 4)), rng.normal(size=12)
    rho = rng.random(12)
    D = np.diag(rho / rho.sum())
    for ridge in (0.0, 0.3):
        w = fit_linear(phi, y, state_weights=rho, ridge=ridge)
        np.testing.assert_allclose(w, np.linalg.solve(phi.T @ D @ phi + ridge * np.eye(4), phi.T @ D @ y),
                                   rtol=1e-10)
    norms = [np.linalg.norm(fit_linear(phi, y, ridge=lam)) for lam in (0.0, 0.1, 1.0, 10.0)]
    assert all(a > b for a, b in zip(norms, norms[1:]))       # the penalty shrinks the weights
    # a state of weight zero has no influence on the fit
    rho[3] = 0.0
    y2 = y.copy()
    y2[3] += 100.0
    np.testing.assert_allclose(fit_linear(phi, y, rho), fit_linear(phi, y2, rho), atol=1e-10)
    # several columns of targets are fitted independently
    Y = rng.normal(size=(12, 2))
    np.testing.assert_allclose(fit_linear(phi, Y)[:, 1], fit_linear(phi, Y[:, 1]), atol=1e-12)


# ------------------------------------------------------------------------------ fitted induction

def test_one_hot_features_give_backward_induction(tiny_mdp):
    sol = backward_induction(tiny_mdp)
    fit = fitted_backward_induction(tiny_mdp, one_hot_features(tiny_mdp.n_states))
    assert isinstance(fit, FittedSolution)
    np.testing.assert_allclose(fit.V, sol.V, atol=1e-12)
    np.testing.assert_allclose(fit.projection_error, 0.0, atol=1e-12)
    assert fit.value == pytest.approx(sol.value, abs=1e-12)
    # the greedy policy is optimal (ties may be broken differently, values may not differ)
    np.testing.assert_allclose(evaluate(tiny_mdp, fit.policy), sol.V, atol=1e-10)
    allowed = np.asarray(tiny_mdp.allowed)
    np.testing.assert_allclose(fit.Q[allowed], sol.Q[allowed], atol=1e-12)
    assert np.all(fit.Q[~allowed] == -np.inf)


def test_full_rank_features_give_backward_induction():
    mdp = random_mdp(4, 5, 2, 4, masked=True)
    sol = backward_induction(mdp)
    x = np.array([0.0, 1.0, 2.5, 3.0, 7.0])
    for phi in (polynomial_features(x, 4), radial_basis_features(x, x, 0.8, intercept=False)):
        np.testing.assert_allclose(fitted_backward_induction(mdp, phi).V, sol.V, atol=1e-8)


def test_one_hot_policy_evaluation_is_evaluate(tiny_mdp):
    policy = random_policy(np.random.default_rng(3), tiny_mdp)
    fit = fitted_backward_induction(tiny_mdp, one_hot_features(tiny_mdp.n_states), policy=policy)
    np.testing.assert_allclose(fit.V, evaluate(tiny_mdp, policy), atol=1e-12)


@pytest.mark.parametrize("kind", ["poly1", "poly3", "rbf"])
def test_error_is_bounded_by_the_projection_errors(machine, kind):
    mdp, wear = machine
    phi = {"poly1": polynomial_features(wear, 1), "poly3": polynomial_features(wear, 3),
           "rbf": radial_basis_features(wear, np.linspace(0, wear.max(), 6), wear.max() / 6)}[kind]
    sol = backward_induction(mdp)
    fit = fitted_backward_induction(mdp, phi)
    H = mdp.horizon
    err = np.abs(fit.V - sol.V).max(axis=1)                    # (H+1,), err[H] = 0
    eps = fit.projection_error
    np.testing.assert_allclose(eps, np.abs(fit.V[:H] - fit.targets).max(axis=1))
    assert err[0] > 0.1                                         # the features cannot represent V*
    # one step: ||V_t - V*_t|| <= eps_t + ||V_{t+1} - V*_{t+1}||, hence the sum of the eps_u, u >= t
    assert np.all(err[:H] <= eps + err[1:] + 1e-9)
    assert np.all(err[:H] <= np.cumsum(eps[::-1])[::-1] + 1e-9)
    # the greedy policy loses at most 2 sum_{u >= 1} ||V_u - V*_u|| in value
    loss = sol.V[0] - evaluate(mdp, fit.policy)[0]
    assert np.all(loss >= -1e-9) and np.all(loss <= 2 * err[1:].sum() + 1e-9)


def test_sampled_targets_are_within_hoeffding_error():
    """One-hot features with sampled targets: every step adds at most one Hoeffding deviation.

    Each sampled Q(s, a) is an average of n draws of r(s, a, S') + V_{t+1}(S'), of range at most
    span(r_t) + span(V_{t+1}); with a union bound over the H S A averages, all deviations are at
    most range * sqrt(log(2 H S A / delta) / (2 n)) with probability 1 - delta, and the error at
    time t is at most the sum of the deviations from t on.
    """
    mdp = random_mdp(9, 4, 2, 4)
    n, delta = 4000, 1e-6
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    sol = backward_induction(mdp)
    fit = fitted_backward_induction(mdp, one_hot_features(S), n_samples=n, rng=np.random.default_rng(12))
    r = np.asarray(mdp.r)
    ranges = np.ptp(r.reshape(H, -1), axis=1) + np.ptp(fit.V[1:], axis=1)
    bound = np.cumsum((ranges * np.sqrt(np.log(2 * H * S * A / delta) / (2 * n)))[::-1])[::-1]
    err = np.abs(fit.V - sol.V).max(axis=1)
    assert np.all(err[:H] <= bound)
    assert err[0] > 1e-4                                        # the targets are really sampled
    again = fitted_backward_induction(mdp, one_hot_features(S), n_samples=n, rng=12)
    np.testing.assert_array_equal(again.V, fit.V)               # a seed gives the same generator


def test_sampled_q_values_are_unbiased_within_clt_error():
    """At the last step the sampled Q(s, a) is a mean of n rewards r(s, a, S'), S' ~ P(.|s, a)."""
    mdp = random_mdp(10, 4, 3, 2)
    n = 100_000
    fit = fitted_backward_induction(mdp, one_hot_features(4), n_samples=n, rng=np.random.default_rng(5))
    t = mdp.horizon - 1
    P, r = np.asarray(mdp.P[t]), np.asarray(mdp.r[t])
    mean = (P * r).sum(-1)
    std = np.sqrt((P * r ** 2).sum(-1) - mean ** 2)
    gap = np.abs(fit.Q[t] - mean)
    assert np.all(gap <= 5 * std / np.sqrt(n) + 1e-12)
    assert gap.max() > 1e-4                                     # the Q-values are really sampled


# ------------------------------------------------------------------------------ errors

def test_bad_inputs_raise():
    mdp = random_mdp(0, 3, 2, 2)
    with pytest.raises(ValueError, match="one row per state"):
        fitted_backward_induction(mdp, np.ones((4, 2)))
    with pytest.raises(ValueError, match="features must have shape"):
        fitted_backward_induction(mdp, np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        fitted_backward_induction(mdp, np.full((3, 2), np.inf))
    with pytest.raises(ValueError, match="ridge must be"):
        fitted_backward_induction(mdp, np.eye(3), ridge=-1.0)
    with pytest.raises(ValueError, match="state_weights must be nonnegative"):
        fitted_backward_induction(mdp, np.eye(3), state_weights=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="state_weights must have shape"):
        fitted_backward_induction(mdp, np.eye(3), state_weights=[1.0, 1.0])
    with pytest.raises(ValueError, match="need an rng"):
        fitted_backward_induction(mdp, np.eye(3), n_samples=10)
    with pytest.raises(ValueError, match="n_samples must be a positive integer"):
        fitted_backward_induction(mdp, np.eye(3), n_samples=0, rng=0)
    with pytest.raises(ValueError, match="targets must have shape"):
        fit_linear(np.eye(3), np.ones(4))
    with pytest.raises(ValueError, match="degree must be"):
        polynomial_features([0.0, 1.0], -1)
    with pytest.raises(ValueError, match="scalar coordinate"):
        polynomial_features(np.ones((2, 2)), 1)
    with pytest.raises(ValueError, match="width must be"):
        radial_basis_features([0.0, 1.0], [0.5], 0.0)
    with pytest.raises(ValueError, match="centers must have shape"):
        radial_basis_features(np.ones((2, 2)), [0.5], 1.0)
    with pytest.raises(ValueError, match="n_states must be"):
        one_hot_features(0)
