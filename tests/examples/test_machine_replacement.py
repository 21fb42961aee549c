"""Machine replacement (Example 1.8): the discretized kernel, the threshold structure, and the
discretization error against a Monte Carlo simulation of the continuous-wear model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from course.average_reward import gain_and_bias, relative_value_iteration
from course.dp import backward_induction, evaluate
from course.examples.machine_replacement import (KEEP, REPLACE, MachineParameters, discretize_machine,
                                                 effective_threshold, machine_replacement,
                                                 optimal_average_threshold, replacement_thresholds,
                                                 simulate_machine, threshold_average_cost,
                                                 threshold_policy, threshold_rule, wear_grid)


def _exp_mass(lo, hi, mean):
    """P(lo <= X < hi) for X exponential with this mean (lo may be negative, hi may be inf)."""
    lo = max(lo, 0.0)
    return math.exp(-lo / mean) - (0.0 if hi == math.inf else math.exp(-hi / mean))


def test_kernel_holds_the_exact_exponential_cell_masses():
    params = MachineParameters(horizon=3, replacement_price=2.0, wear_mean=1.5)
    delta, cap = 0.5, 4.0
    mdp = discretize_machine(params, delta, cap)
    points = wear_grid(params, delta, cap)
    np.testing.assert_allclose(points, delta * np.arange(9))
    K = points.size - 1
    P = np.asarray(mdp.P[0])
    for k in range(K + 1):
        for j in range(K + 1):
            hi = math.inf if j == K else points[j] + delta / 2
            keep = _exp_mass(points[j] - delta / 2 - points[k], hi - points[k], 1.5) if j >= k else 0.0
            new = _exp_mass(points[j] - delta / 2, hi, 1.5)
            assert P[k, KEEP, j] == pytest.approx(keep, abs=1e-15)
            assert P[k, REPLACE, j] == pytest.approx(new, abs=1e-15)
    np.testing.assert_allclose(P.sum(-1), 1.0, atol=1e-12)
    assert P[K, KEEP, K] == 1.0                       # the cap is never left by keeping


def test_rewards_and_one_year_by_hand():
    # One year: keep costs c(s_1) = a + b s_1, replace costs C + c(0); the value is minus the smaller.
    for s1 in (0.0, 1.0, 2.5, 6.0):
        mdp = machine_replacement(H=1, replacement_price=3.0, cost_intercept=0.5, cost_slope=1.0,
                                  initial_wear=s1, cell_width=0.5, max_wear=10.0)
        assert backward_induction(mdp).value == pytest.approx(-min(0.5 + s1, 3.5))
    mdp = machine_replacement(H=2, replacement_price=3.0, cost_intercept=0.5, cell_width=0.5, max_wear=10.0)
    np.testing.assert_allclose(mdp.expected_reward[0, :, KEEP], -(0.5 + 0.5 * np.arange(21)))
    np.testing.assert_allclose(mdp.expected_reward[0, :, REPLACE], -3.5)
    assert mdp.action_names == ("keep", "replace") and mdp.mu[0] == 1.0


def test_initial_wear_goes_to_the_cell_of_the_nearest_grid_point():
    # cells [s_k - delta/2, s_k + delta/2) with delta = 0.5: 0.2 -> 0, 0.3 -> 0.5, 1.26 -> 1.5, 99 -> cap
    for wear, point in [(0.2, 0.0), (0.3, 0.5), (0.74, 0.5), (1.26, 1.5), (99.0, 4.0)]:
        mdp = machine_replacement(H=2, initial_wear=wear, cell_width=0.5, max_wear=4.0)
        points = 0.5 * np.arange(9)
        assert points[int(np.argmax(mdp.mu))] == point and mdp.mu.max() == 1.0


COSTS = [dict(cost_slope=1.0), dict(cost_slope=0.3, cost_intercept=2.0),
         dict(maintenance_cost=lambda s: 0.5 * s ** 2), dict(maintenance_cost=lambda s: np.floor(s))]


@pytest.mark.parametrize("cost", COSTS)
@pytest.mark.parametrize("price,mean", [(4.0, 1.0), (10.0, 0.5), (1.0, 2.0)])
def test_optimal_policy_is_a_wear_threshold_at_every_time(cost, price, mean):
    params = MachineParameters(horizon=8, replacement_price=price, wear_mean=mean, **cost)
    mdp = discretize_machine(params, 0.25, 20.0)
    sol = backward_induction(mdp)
    # keep below a threshold, replace from it on: each row of the policy is nondecreasing in wear
    assert np.all(np.diff(sol.policy, axis=1) >= 0)
    # and the value is nonincreasing in wear (more wear never helps)
    assert np.all(np.diff(sol.V[:-1], axis=1) <= 1e-9)
    points = wear_grid(params, 0.25, 20.0)
    theta = replacement_thresholds(sol.policy, points)
    np.testing.assert_array_equal(threshold_policy(points, theta, 8), sol.policy)
    # in the last year one replaces exactly when c(s) > C + c(0)
    expected_last = params.cost(points) > price + params.cost(0.0) + 1e-9
    np.testing.assert_array_equal(sol.policy[-1] == REPLACE, expected_last)


def test_constant_cost_never_replaces_and_free_replacement_always_does():
    never = backward_induction(machine_replacement(H=6, replacement_price=1.0, cost_slope=0.0, cell_width=0.5))
    assert np.all(never.policy == KEEP)
    free = machine_replacement(H=6, replacement_price=0.0, cost_slope=1.0, cell_width=0.5)
    sol = backward_induction(free)
    assert np.all(sol.policy[:, 1:] == REPLACE) and np.all(sol.policy[:, 0] == KEEP)


def test_discretization_error_shrinks_against_the_continuous_simulator():
    params = MachineParameters(horizon=5, replacement_price=4.0, wear_mean=1.0, cost_slope=1.0)
    theta = 2.0
    n = 400_000
    mc = simulate_machine(params, threshold_rule(theta), n, np.random.default_rng(7)).returns
    mc_mean, se = mc.mean(), mc.std() / math.sqrt(n)

    def discrete_value(delta):
        mdp = discretize_machine(params, delta, 15.0)
        policy = threshold_policy(wear_grid(params, delta, 15.0), theta, params.horizon)
        return float(mdp.mu @ evaluate(mdp, policy)[0])

    coarse = discrete_value(1.0)
    values = [discrete_value(d) for d in (0.1, 0.05, 0.025)]
    steps = np.abs(np.diff(values))
    # the coarse grid is visibly wrong, the successive refinements move less and less ...
    assert abs(coarse - mc_mean) > 20 * se
    assert steps[1] < steps[0]
    # ... and the finest value agrees with Monte Carlo up to 4 standard errors plus its remaining
    # first-order bias, estimated by the last refinement step (error ~ const * delta).
    assert abs(values[-1] - mc_mean) < 4 * se + steps[-1]


def test_simulator_on_a_fixed_rule_by_hand(rng):
    # "Always replace": every year costs C + c(0) exactly; "never replace" over 2 years costs
    # c(0) + E[c(X)] = a + (a + b mean) in expectation.
    params = MachineParameters(horizon=2, replacement_price=3.0, wear_mean=2.0, cost_intercept=1.0, cost_slope=0.5)
    always = simulate_machine(params, lambda t, s: np.ones_like(s, dtype=bool), 1000, rng)
    np.testing.assert_allclose(always.returns, -2 * 4.0)
    n = 200_000
    never = simulate_machine(params, lambda t, s: np.zeros(s.shape, dtype=int), n, rng)
    assert never.wear.shape == (n, 3) and np.all(np.diff(never.wear, axis=1) >= 0)
    se = never.returns.std() / math.sqrt(n)
    assert abs(never.returns.mean() + (1.0 + 1.0 + 0.5 * 2.0)) < 4 * se


# ----------------------------------------------------------------------------- renewal-reward closed form

RENEWAL_CASES = [  # (C, a, b, wear_mean, theta)
    (5.0, 0.0, 1.0, 1.0, 3.0),
    (3.0, 1.5, 0.5, 2.0, 2.5),
    (2.0, -0.5, 2.0, 0.5, 0.7),
]


@pytest.mark.parametrize("C,a,b,mean,theta", RENEWAL_CASES)
def test_threshold_average_cost_against_a_long_simulation_of_the_continuous_model(C, a, b, mean, theta):
    # n machines run for BURN + T years under "replace iff wear >= theta"; each machine's cost per
    # year over the last T years estimates g(theta).  The burn-in removes the start: the wear chain
    # renews at every replacement (a cycle lasts 1 + Poisson(theta / mean) years) and forgets its
    # start geometrically fast, so after BURN years its law is stationary up to a negligible term.
    # The n per-machine averages are i.i.d.: the standard error is their std / sqrt(n), and the
    # tolerance is 5 standard errors (a correct formula fails with probability below 1e-6).
    n, burn, T = 2000, 100, 1000
    params = MachineParameters(horizon=burn + T, replacement_price=C, wear_mean=mean,
                               cost_intercept=a, cost_slope=b)
    run = simulate_machine(params, threshold_rule(theta), n, np.random.default_rng(806))
    per_year = -run.rewards[:, burn:].mean(axis=1)
    estimate, se = per_year.mean(), per_year.std(ddof=1) / math.sqrt(n)
    exact = threshold_average_cost(params, theta)
    assert abs(estimate - exact) < 5 * se
    # the test has power: the two natural slips of the derivation are rejected by far
    m = mean
    no_replacement_year = a + (C + b * theta ** 2 / (2 * m)) / (theta / m)       # cycle of N years
    replacement_costs_C_only = (C + a * theta / m + b * theta ** 2 / (2 * m)) / (1 + theta / m)
    assert abs(estimate - no_replacement_year) > 20 * se
    if a != 0:
        assert abs(estimate - replacement_costs_C_only) > 20 * se


def test_threshold_average_cost_edge_cases_and_shapes():
    params = MachineParameters(replacement_price=4.0, cost_intercept=1.0, cost_slope=1.0, wear_mean=2.0)
    assert threshold_average_cost(params, 0.0) == pytest.approx(5.0)      # replace every year: C + c(0)
    assert threshold_average_cost(params, 2.0) == pytest.approx(3.5)      # 1 + (4 + 4/4) / (1 + 1)
    thetas = np.array([[0.0, 1.0], [2.0, 8.0]])
    np.testing.assert_allclose(threshold_average_cost(params, thetas),
                               [[threshold_average_cost(params, t) for t in row] for row in thetas])
    free_wear = MachineParameters(replacement_price=3.0, cost_slope=0.0)   # b = 0: replacing only costs
    assert np.all(np.diff(threshold_average_cost(free_wear, np.linspace(0, 10, 11))) < 0)
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError):
            threshold_average_cost(params, bad)
    with pytest.raises(ValueError):
        threshold_average_cost(MachineParameters(maintenance_cost=lambda s: s ** 2), 1.0)
    with pytest.raises(ValueError):
        optimal_average_threshold(free_wear)


@pytest.mark.parametrize("C,a,b,mean", [(5.0, 0.0, 1.0, 1.0), (3.0, 0.0, 2.0, 1.0), (10.0, 1.5, 0.5, 2.0),
                                        (0.7, -1.0, 3.0, 0.4), (0.0, 2.0, 1.0, 1.0)])
def test_optimal_threshold_minimizes_the_average_cost_and_costs_c_of_theta(C, a, b, mean):
    params = MachineParameters(replacement_price=C, cost_intercept=a, cost_slope=b, wear_mean=mean)
    theta, g = optimal_average_threshold(params)
    assert g == pytest.approx(threshold_average_cost(params, theta), rel=1e-12)
    assert g == pytest.approx(a + b * theta, rel=1e-12)                # g* = c(theta*)
    grid = np.linspace(0.0, 4 * theta + 4 * mean, 40001)
    costs = threshold_average_cost(params, grid)
    assert g <= costs.min() + 1e-12
    assert abs(grid[np.argmin(costs)] - theta) <= grid[1] - grid[0]


def test_effective_threshold_is_where_the_grid_rule_switches():
    for theta, delta in [(3.0, 0.2), (3.05, 0.2), (0.0, 0.5), (0.3, 0.5), (2.3166, 0.1)]:
        points = 0.0 + delta * np.arange(60)
        first = points[np.argmax(points >= theta)]
        assert effective_threshold(theta, delta) == pytest.approx(max(first - delta / 2, 0.0))
    assert effective_threshold(3.0, 0.2) == pytest.approx(2.9)


@pytest.mark.parametrize("theta", [3.0, 3.05, 1.23])
def test_grid_average_cost_converges_to_the_closed_form(theta):
    # The grid's gain of "replace from theta" tends to g(theta) as the cell width shrinks: the error
    # is O(delta), from the threshold the grid rule really applies (effective_threshold), and only
    # O(delta^2) once that threshold is used.
    params = MachineParameters(replacement_price=5.0, cost_slope=1.0)
    cap = 19.6
    errors, shifted = [], []
    deltas = (0.2, 0.1, 0.05, 0.025)
    for delta in deltas:
        mdp = discretize_machine(params, delta, cap)
        rule = threshold_policy(wear_grid(params, delta, cap), theta, 1)[0]
        grid_cost = -gain_and_bias(mdp, rule).gain
        errors.append(abs(grid_cost - threshold_average_cost(params, theta)))
        shifted.append(abs(grid_cost - threshold_average_cost(params, effective_threshold(theta, delta))))
    slope = 1.0 + theta                                   # |g'(theta)| <= 1 + theta here (C = 5, b = m = 1)
    for delta, e, s in zip(deltas, errors, shifted):
        assert s <= 0.5 * delta ** 2
        assert e <= slope * delta / 2 + 0.5 * delta ** 2
    # second order indeed: halving delta divides the shifted error by about 4
    assert shifted[-1] / deltas[-1] ** 2 == pytest.approx(shifted[-2] / deltas[-2] ** 2, rel=0.1)
    assert errors[-1] < 0.005 and shifted[-1] < 3e-4
    # the optimum: the grid's optimal gain is within O(delta^2) of g* = c(theta*)
    _, g_star = optimal_average_threshold(params)
    for delta in (0.2, 0.1):
        rvi = relative_value_iteration(discretize_machine(params, delta, cap))
        assert abs(-rvi.gain - g_star) <= 0.2 * delta ** 2


@pytest.mark.parametrize("make", [
    lambda: MachineParameters(horizon=0),
    lambda: MachineParameters(wear_mean=0.0),
    lambda: MachineParameters(cost_slope=-1.0),
    lambda: discretize_machine(MachineParameters(), cell_width=0.0),
    lambda: discretize_machine(MachineParameters(), cell_width=1.0, max_wear=0.5),
    lambda: discretize_machine(MachineParameters(maintenance_cost=lambda s: -s)),
    lambda: discretize_machine(MachineParameters(), cell_width=0.003),   # a dense kernel of 2 GiB
    lambda: simulate_machine(MachineParameters(), lambda t, s: 2 * np.ones_like(s), 10, 0),
])
def test_bad_input_is_rejected(make):
    with pytest.raises(ValueError):
        make()
