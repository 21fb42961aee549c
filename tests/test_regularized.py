"""Tests of course.regularized: Gibbs variational identity, enumeration, limits in the temperature."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bruteforce import random_mdp, random_policy, trajectories
from course.dp import backward_induction, evaluate
from course.examples import riverswim
from course.policies import uniform_policy
from course.regularized import (gibbs_policy, policy_kl, regularized_value, soft_backward_induction,
                                soft_bellman_backup, soft_value)


def simplex_grid(k):
    """All points (i, j, k - i - j) / k of the 3-simplex grid with step 1/k, shape (n, 3)."""
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    keep = i + j <= k
    pts = np.stack([i[keep], j[keep], k - i[keep] - j[keep]], axis=1)
    return pts / k


def plain_kl(p, rho):
    """KL(p || rho) written out term by term (0 log 0 = 0)."""
    total = 0.0
    for pa, ra in zip(p, rho):
        if pa > 0:
            if ra == 0:
                return math.inf
            total += pa * math.log(pa / ra)
    return total


def brute_regularized_objective(mdp, policy, tau, reference):
    """E[W - tau sum_t KL(pi_t(.|S_t) || rho_t(.|S_t))] by enumerating trajectories."""
    total = 0.0
    for tr in trajectories(mdp, policy):
        penalty = sum(plain_kl(policy[t, s], reference[t, s]) for t, s in enumerate(tr.states[:-1]))
        total += tr.probability * (tr.ret - tau * penalty)
    return total


def random_reference(rng, mdp, full_support=True):
    w = rng.random((mdp.horizon, mdp.n_states, mdp.n_actions)) + 0.05
    if not full_support:
        w[rng.random(w.shape) < 0.3] = 0.0
    w = w * mdp.allowed
    none = w.sum(-1) == 0
    w[none] = mdp.allowed[none]
    return w / w.sum(-1, keepdims=True)


# ------------------------------------------------------------------------------ one step

@pytest.mark.parametrize("tau", [0.05, 0.3, 1.0, 4.0])
def test_gibbs_variational_identity_on_a_fine_grid(tau, rng):
    grid = simplex_grid(400)                                   # 80 601 laws on 3 actions
    for _ in range(5):
        q = rng.normal(size=3) * 2
        rho = rng.dirichlet(np.ones(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            kl = np.where(grid > 0, grid * np.log(grid / rho), 0.0).sum(1)
        objective = grid @ q - tau * kl
        v = float(soft_value(q, tau, rho))
        p = gibbs_policy(q, tau, rho)
        assert objective.max() <= v + 1e-12                   # every law is below the soft value
        # and the grid gets close: a grid law within h = 1/400 of p per coordinate loses at most
        # (tau / 2) sum_a h^2 / xi_a by Taylor's formula (the Hessian of KL is diag(1 / p))
        h = 1 / 400
        slack = 0.5 * tau * 3 * h ** 2 / max(p.min() - h, h) + 1e-12
        assert objective.max() >= v - slack
        assert p @ q - tau * plain_kl(p, rho) == pytest.approx(v, abs=1e-12)


def test_soft_value_closed_form_and_stability():
    rho = np.array([0.2, 0.3, 0.5])
    q = np.array([1.0, 2.0, -1.0])
    tau = 0.7
    expected = tau * math.log(sum(r * math.exp(x / tau) for r, x in zip(rho, q)))
    assert soft_value(q, tau, rho) == pytest.approx(expected, rel=1e-14)
    # huge scores and a tiny temperature: exp would overflow without factoring out the maximum
    big = q * 1e5
    v = soft_value(big, 1e-3, rho)
    assert np.isfinite(v) and v == pytest.approx(2e5 + 1e-3 * math.log(0.3), rel=1e-15)
    p = gibbs_policy(big, 1e-3, rho)
    assert np.allclose(p, [0, 1, 0])
    # actions outside the support are ignored, even with a -inf score
    rho2 = np.array([0.0, 0.4, 0.6])
    q2 = np.array([-np.inf, 1.0, 0.0])
    assert soft_value(q2, 1.0, rho2) == pytest.approx(math.log(0.4 * math.e + 0.6))
    assert gibbs_policy(q2, 1.0, rho2)[0] == 0.0


def test_soft_value_limits_in_tau():
    rho = np.array([[0.25, 0.25, 0.5], [0.5, 0.0, 0.5]])
    q = np.array([[1.0, 3.0, 3.0], [0.0, 5.0, 2.0]])
    assert np.allclose(soft_value(q, 0.0, rho), [3.0, 2.0])    # max over the support only
    assert np.allclose(gibbs_policy(q, 0.0, rho), [[0, 1 / 3, 2 / 3], [0, 0, 1]])
    assert np.allclose(soft_value(q, np.inf, rho), [2.5, 1.0])
    assert np.allclose(gibbs_policy(q, np.inf, rho), rho)
    assert np.allclose(soft_value(q, 1e-9, rho), [3.0, 2.0], atol=1e-8)
    assert np.allclose(soft_value(q, 1e9, rho), [2.5, 1.0], atol=1e-8)


def test_soft_value_is_nonincreasing_in_tau(rng):
    q = rng.normal(size=(20, 4))
    rho = rng.dirichlet(np.ones(4), size=20)
    taus = [0.0, 0.01, 0.1, 0.5, 1.0, 3.0, 10.0, np.inf]
    values = np.array([soft_value(q, t, rho) for t in taus])
    assert np.all(np.diff(values, axis=0) <= 1e-12)


# ------------------------------------------------------------------------------ whole horizon

@pytest.mark.parametrize("tau", [0.2, 1.0])
def test_returned_policy_objective_equals_soft_value(tiny_mdp, tau, rng):
    ref = random_reference(rng, tiny_mdp)
    sol = soft_backward_induction(tiny_mdp, tau, ref)
    brute = brute_regularized_objective(tiny_mdp, sol.policy, tau, ref)
    assert brute == pytest.approx(sol.value, abs=1e-10)
    assert np.allclose(regularized_value(tiny_mdp, sol.policy, tau, ref), sol.V, atol=1e-12)


def test_no_policy_beats_the_soft_optimum(tiny_mdp, rng):
    tau = 0.5
    ref = random_reference(rng, tiny_mdp)
    sol = soft_backward_induction(tiny_mdp, tau, ref)
    for k in range(30):
        if k % 3 == 0:
            pi = random_policy(rng, tiny_mdp)
        else:  # a small perturbation of the optimum, toward a random admissible policy
            eps = 0.3 / k
            pi = (1 - eps) * sol.policy + eps * random_policy(rng, tiny_mdp)
        objective = tiny_mdp.mu @ regularized_value(tiny_mdp, pi, tau, ref)[0]
        assert objective <= sol.value + 1e-12
        assert brute_regularized_objective(tiny_mdp, pi, tau, ref) == pytest.approx(objective, abs=1e-10)


def test_zero_temperature_is_backward_induction(tiny_mdp):
    sol = soft_backward_induction(tiny_mdp, 0.0)
    assert np.allclose(sol.V, backward_induction(tiny_mdp).V, atol=1e-12)
    # the policy is greedy: it only plays actions achieving the maximum
    best = sol.Q.max(-1, keepdims=True)
    assert np.all((sol.policy == 0) | np.isclose(sol.Q, best))
    assert np.allclose(evaluate(tiny_mdp, sol.policy), sol.V, atol=1e-12)


def test_zero_temperature_maximizes_over_the_reference_support(rng):
    mdp = random_mdp(7, 3, 3, 3)
    ref = random_reference(rng, mdp, full_support=False)
    restricted = mdp.replace(allowed=ref > 0)
    assert np.allclose(soft_backward_induction(mdp, 0.0, ref).V, backward_induction(restricted).V)


def test_temperature_limits_with_explicit_bounds(tiny_mdp, rng):
    ref = random_reference(rng, tiny_mdp)
    H = tiny_mdp.horizon
    v_star = backward_induction(tiny_mdp).V
    v_ref = evaluate(tiny_mdp, ref)
    rmax = float(np.abs(tiny_mdp.r).max())
    log_min = -math.log(ref[ref > 0].min())
    for tau in [1e-3, 1e-2, 0.1]:
        v = soft_backward_induction(tiny_mdp, tau, ref).V
        # each step loses at most tau log(1/rho(a*)) against the maximum
        assert np.all(v <= v_star + 1e-12) and np.all(v >= v_star - H * tau * log_min - 1e-12)
    for tau in [10.0, 100.0, 1e4]:
        v = soft_backward_induction(tiny_mdp, tau, ref).V
        # Hoeffding's lemma: each step gains at most range(Q)^2 / (8 tau) over the reference's mean
        assert np.all(v >= v_ref - 1e-12) and np.all(v <= v_ref + H * (2 * H * rmax) ** 2 / (8 * tau) + 1e-12)
    assert np.allclose(soft_backward_induction(tiny_mdp, np.inf, ref).V, v_ref, atol=1e-12)
    assert np.allclose(soft_backward_induction(tiny_mdp, np.inf, ref).policy, ref)


def test_optimal_value_nonincreasing_and_policy_moves_from_reference_to_greedy():
    mdp = riverswim(5, 0.3, 0.6, 12)
    taus = [0.0, 0.01, 0.1, 0.3, 1.0, 3.0, 30.0, np.inf]
    sols = [soft_backward_induction(mdp, t) for t in taus]
    values = [s.value for s in sols]
    assert all(a >= b - 1e-12 for a, b in zip(values, values[1:]))
    # distance to the reference (uniform) shrinks as tau grows
    ref = uniform_policy(mdp)
    gaps = [np.abs(s.policy - ref).max() for s in sols]
    assert gaps[0] == pytest.approx(0.5) and gaps[-1] == 0.0
    assert all(a >= b - 1e-12 for a, b in zip(gaps[2:], gaps[3:]))


def test_soft_bellman_backup_matches_the_recursion(tiny_mdp, rng):
    ref = random_reference(rng, tiny_mdp)
    sol = soft_backward_induction(tiny_mdp, 0.7, ref)
    for t in range(tiny_mdp.horizon):
        assert np.allclose(soft_bellman_backup(tiny_mdp, t, sol.V[t + 1], 0.7, ref), sol.V[t], atol=1e-14)


def test_masked_actions_get_no_mass_and_minus_infinity_q():
    mdp = random_mdp(11, 3, 3, 3, masked=True)
    assert not mdp.allowed.all()                              # some action is really forbidden
    sol = soft_backward_induction(mdp, 0.4)
    assert np.all(sol.policy[~mdp.allowed] == 0)
    assert np.all(sol.Q[~mdp.allowed] == -np.inf)
    assert np.allclose(sol.policy.sum(-1), 1)


def test_policy_kl_and_infinite_penalty():
    assert policy_kl([0.5, 0.5], [0.5, 0.5]) == 0.0
    assert policy_kl([0.5, 0.5], [1.0, 0.0]) == np.inf
    assert policy_kl([1.0, 0.0], [0.25, 0.75]) == pytest.approx(math.log(4))
    mdp = random_mdp(5, 2, 2, 2)
    ref = np.zeros((2, 2, 2))
    ref[..., 0] = 1.0                                         # the reference only plays action 0
    uniform = uniform_policy(mdp)
    assert np.all(regularized_value(mdp, uniform, 1.0, ref)[0] == -np.inf)
    assert np.allclose(regularized_value(mdp, ref, np.inf, ref), evaluate(mdp, ref))
    assert np.all(regularized_value(mdp, uniform, np.inf, ref)[0] == -np.inf)


def test_bad_inputs_raise():
    mdp = random_mdp(3, 2, 2, 2, masked=True)
    with pytest.raises(ValueError, match="tau"):
        soft_backward_induction(mdp, -1.0)
    with pytest.raises(ValueError, match="tau"):
        soft_backward_induction(mdp, float("nan"))
    with pytest.raises(ValueError, match="reference"):
        soft_backward_induction(mdp, 1.0, np.full((2, 2, 2), 0.4))
    with pytest.raises(ValueError, match="same shape"):
        soft_value([1.0, 2.0], 1.0, [1.0])
    with pytest.raises(ValueError, match="-inf"):
        soft_value([-np.inf, 2.0], 1.0, [0.5, 0.5])
    with pytest.raises(ValueError, match="sum to 1"):
        gibbs_policy([1.0, 2.0], 1.0, [0.5, 0.6])
    with pytest.raises(ValueError, match="shape"):
        soft_bellman_backup(mdp, 0, np.zeros(5), 1.0)
