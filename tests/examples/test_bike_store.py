"""The bike store (Example 1.3): kernel form against the dynamical system s' = f(s, a, D).

Independent truths: the kernel and rewards obtained by pushing the demand law through ``step``
(Proposition 1.12 (ii)), a plain recursion over (s, a, d) for the optimal value, the exact return
law against simulated seasons (Dvoretzky-Kiefer-Wolfowitz band), and order-up-to structure checked
by evaluating the (s, S) policy read off the optimum.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from course.distribution import Distribution
from course.dp import backward_induction, evaluate
from course.examples.bike_store import (BikeStore, bike_store, bike_store_dynamics, order_up_to,
                                        order_up_to_policies, pushforward_kernel, read_order_up_to,
                                        simulate_store, with_salvage)
from course.laws import return_distribution

# (M, storage_cost, fixed_cost, unit_cost, price, demand, H): the instances tested
INSTANCES = {
    "poisson3-no-fixed-cost": (10, 0.5, 0.0, 1.0, 3.0, Distribution.poisson(3.0), 8),
    "poisson3-fixed-cost": (10, 0.5, 4.0, 1.0, 3.0, Distribution.poisson(3.0), 8),
    "uniform0-5-fixed-cost": (10, 0.5, 4.0, 1.0, 3.0, Distribution.uniform(np.arange(6)), 8),
    "binomial8-large-fixed-cost": (12, 0.2, 10.0, 1.0, 4.0, Distribution.binomial(8, 0.4), 6),
}


def _pushforward(store: BikeStore):
    """Kernel and expected reward by summing the demand law through ``step``, loop by loop."""
    S = store.M + 1
    P = np.zeros((S, S, S))
    R = np.zeros((S, S))
    for s in range(S):
        for a in range(S - s):
            for d, p in zip(store.demand.atoms, store.demand.probs):
                s2, reward = store.step(s, a, int(d))
                P[s, a, int(s2)] += p
                R[s, a] += p * float(reward)
    return P, R


def _brute_force_values(store: BikeStore, salvage_price: float = 0.0):
    """V_t(s) = max_a sum_d P(D = d) [R(s, a, d) + V_{t+1}((s + a - d)_+)], written from Example 1.3.

    The recursion starts from the terminal value V_{H+1}(s) = salvage_price * s (0 by default).
    """
    M, H = store.M, store.H
    V = [[0.0] * (M + 1) for _ in range(H)] + [[salvage_price * s for s in range(M + 1)]]
    for t in range(H - 1, -1, -1):
        for s in range(M + 1):
            best = -math.inf
            for a in range(M - s + 1):
                q = 0.0
                for d, p in zip(store.demand.atoms, store.demand.probs):
                    sold = min(s + a, d)
                    cost = (store.fixed_cost if a > 0 else 0.0) + store.unit_cost * a + store.storage_cost * s
                    q += p * (-cost + store.price * sold + V[t + 1][int(s + a - sold)])
                best = max(best, q)
            V[t][s] = best
    return np.array(V)


@pytest.mark.parametrize("name", list(INSTANCES))
def test_kernel_is_the_pushforward_of_the_demand(name):
    store = bike_store_dynamics(*INSTANCES[name])
    mdp = store.mdp()
    P, R = _pushforward(store)
    allowed = store.allowed()
    np.testing.assert_allclose(mdp.P[0][allowed], P[allowed], atol=1e-14)
    np.testing.assert_allclose(mdp.expected_reward[0][allowed], R[allowed], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mdp.P[0].sum(-1), 1.0, atol=1e-12)
    # forbidden orders copy the largest allowed one, so their rows are probability vectors too
    for s in range(store.M + 1):
        for a in range(store.M - s + 1, store.M + 1):
            np.testing.assert_array_equal(mdp.P[0, s, a], mdp.P[0, s, store.M - s])
    assert np.array_equal(mdp.allowed[0], allowed)


def test_reward_is_a_function_of_the_transition():
    # even on an empty next stock, where the demand is unknown, the sales (hence the reward) are not
    store = bike_store_dynamics(*INSTANCES["poisson3-fixed-cost"])
    mdp = store.mdp()
    for s in range(store.M + 1):
        for a in range(store.M - s + 1):
            for d in range(0, 25):
                s2, reward = store.step(s, a, d)
                assert mdp.r[0, s, a, int(s2)] == pytest.approx(float(reward), abs=1e-12)


def test_demand_beyond_the_capacity_empties_the_shop():
    demand = Distribution([1.0, 50.0], [0.5, 0.5])
    mdp = bike_store(4, 0.0, 0.0, 1.0, 2.0, demand, H=1, initial_stock=3)
    np.testing.assert_allclose(mdp.P[0, 3, 1], [0.5, 0, 0, 0.5, 0])  # post-order stock 4
    np.testing.assert_allclose(mdp.P[0, 3, 0], [0.5, 0, 0.5, 0, 0])  # post-order stock 3
    assert mdp.mu[3] == 1.0
    # order 1 at stock 3: pay 1, sell 1 or 4 bikes at 2
    assert mdp.expected_reward[0, 3, 1] == pytest.approx(-1 + 2 * (0.5 * 1 + 0.5 * 4))


@pytest.mark.parametrize("name", list(INSTANCES))
def test_backward_induction_equals_brute_force_recursion(name):
    store = bike_store_dynamics(*INSTANCES[name])
    sol = backward_induction(store.mdp())
    np.testing.assert_allclose(sol.V, _brute_force_values(store), rtol=1e-11, atol=1e-9)


def _order_up_to_read_off(mdp, policy):
    """The (s, S) policy read off a policy: level = order from empty stock, reorder = last ordering stock."""
    levels = policy[:, 0]
    reorder = np.array([max((s for s in range(mdp.n_states) if policy[t, s] > 0), default=-1)
                        for t in range(mdp.horizon)])
    return levels, reorder


@pytest.mark.parametrize("name", list(INSTANCES))
def test_optimal_policy_is_order_up_to(name):
    # On these four instances an (s, S) policy (time-dependent levels) is optimal from every
    # stock at every week; without a fixed cost it is a base-stock policy (reorder = level - 1).
    mdp = bike_store(*INSTANCES[name])
    sol = backward_induction(mdp)
    levels, reorder = _order_up_to_read_off(mdp, sol.policy)
    structured = order_up_to(mdp, levels, reorder)
    np.testing.assert_allclose(evaluate(mdp, structured), sol.V, rtol=1e-12, atol=1e-9)
    if INSTANCES[name][2] == 0.0:
        base = order_up_to(mdp, levels)
        np.testing.assert_allclose(evaluate(mdp, base), sol.V, rtol=1e-12, atol=1e-9)
    else:
        assert np.any(reorder < levels - 1)  # the fixed cost makes small orders not worth it


def test_order_up_to_shapes_and_values():
    pol = order_up_to(5, 4, 1)
    np.testing.assert_array_equal(pol, [4, 3, 0, 0, 0, 0])
    np.testing.assert_array_equal(order_up_to(5, 3), [3, 2, 1, 0, 0, 0])
    mdp = bike_store(5, 0.1, 1.0, 1.0, 2.0, Distribution.poisson(2.0), H=3)
    timed = order_up_to(mdp, [5, 4, 0], [2, 1, -1])
    assert timed.shape == (3, 6)
    np.testing.assert_array_equal(timed[2], 0)
    np.testing.assert_array_equal(order_up_to(mdp, 2), np.broadcast_to([2, 1, 0, 0, 0, 0], (3, 6)))
    for bad in (dict(level=6), dict(level=3, reorder_point=3), dict(level=3, reorder_point=-2),
                dict(level=[1, 2])):
        with pytest.raises(ValueError):
            order_up_to(mdp, **bad)


@pytest.mark.parametrize("name", ["poisson3-fixed-cost", "uniform0-5-fixed-cost"])
def test_simulator_agrees_with_the_kernel_model(name):
    store = bike_store_dynamics(*INSTANCES[name], initial_stock=2)
    mdp = store.mdp()
    n = 20_000
    rng = np.random.default_rng(7)
    stock = np.arange(mdp.n_states)
    coin = np.zeros((mdp.horizon, mdp.n_states, mdp.n_actions))  # order nothing or fill up, 1/2 each
    coin[:, stock, 0] += 0.5
    coin[:, stock, store.M - stock] += 0.5
    policies = {"optimal": backward_induction(mdp).policy, "order-up-to 6": order_up_to(mdp, 6, 2),
                "randomized": coin}
    for label, policy in policies.items():
        seasons = simulate_store(store, policy, n, rng)
        assert seasons.states.shape == (n, store.H + 1) and seasons.rewards.shape == (n, store.H)
        assert np.all(seasons.states[:, 0] == 2)
        np.testing.assert_array_equal(seasons.sales, np.minimum(seasons.states[:, :-1] + seasons.actions,
                                                                seasons.demands))
        law = return_distribution(mdp, policy)
        assert law.mean() == pytest.approx(evaluate(mdp, policy)[0, 2], rel=1e-12)
        # mean within 5 standard errors, CDF within the DKW band of level 1e-6
        se = law.std() / math.sqrt(n)
        assert abs(seasons.returns.mean() - law.mean()) <= 5 * se, label
        dkw = math.sqrt(math.log(2 / 1e-6) / (2 * n))
        assert Distribution.from_samples(seasons.returns).ks_distance(law) <= dkw, label


def test_bad_arguments():
    demand = Distribution.poisson(2.0)
    with pytest.raises(ValueError, match="capacity"):
        bike_store(0, 0.1, 1.0, 1.0, 2.0, demand, 3)
    with pytest.raises(ValueError, match="storage_cost"):
        bike_store(5, -0.1, 1.0, 1.0, 2.0, demand, 3)
    with pytest.raises(ValueError, match="initial_stock"):
        bike_store(5, 0.1, 1.0, 1.0, 2.0, demand, 3, initial_stock=6)
    with pytest.raises(ValueError, match="nonnegative integers"):
        bike_store(5, 0.1, 1.0, 1.0, 2.0, Distribution([0.5, 2.0], [0.5, 0.5]), 3)
    with pytest.raises(ValueError, match="nonnegative integers"):
        bike_store(5, 0.1, 1.0, 1.0, 2.0, Distribution([-1.0, 2.0], [0.5, 0.5]), 3)
    with pytest.raises(ValueError, match="horizon"):
        bike_store(5, 0.1, 1.0, 1.0, 2.0, demand, 0)
    store = bike_store_dynamics(5, 0.1, 1.0, 1.0, 2.0, demand, 3)
    with pytest.raises(ValueError, match="orders"):
        store.step(4, 2, 0)
    with pytest.raises(ValueError, match="forbidden"):
        simulate_store(store, np.full((3, 6), 5), 10, 0)
    with pytest.raises(ValueError, match="rng"):
        simulate_store(store, order_up_to(5, 3), 10, None)


@pytest.mark.parametrize("name", list(INSTANCES))
def test_pushforward_kernel_equals_the_loop_and_the_kernel_form(name):
    store = bike_store_dynamics(*INSTANCES[name])
    P, R = pushforward_kernel(store)
    P_loop, R_loop = _pushforward(store)
    allowed = store.allowed()
    np.testing.assert_allclose(P[allowed], P_loop[allowed], atol=1e-14)
    np.testing.assert_allclose(R[allowed], R_loop[allowed], rtol=1e-12, atol=1e-12)
    # forbidden orders act as the largest allowed one, as in the kernel form
    mdp = store.mdp()
    np.testing.assert_allclose(P, mdp.P[0], atol=1e-14)
    np.testing.assert_allclose(R, mdp.expected_reward[0], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="BikeStore"):
        pushforward_kernel(mdp)


def test_read_order_up_to_round_trip_and_non_structured_policies():
    rng = np.random.default_rng(3)
    M, H = 9, 7
    for _ in range(50):
        levels = rng.integers(1, M + 1, size=H)
        reorder = np.array([rng.integers(0, level) for level in levels])
        read = read_order_up_to(order_up_to(M, levels, reorder))
        np.testing.assert_array_equal(read.levels, levels)
        np.testing.assert_array_equal(read.reorder_points, reorder)
        assert read.exact
    never = read_order_up_to(np.zeros((H, M + 1), dtype=int))
    assert never.exact and np.all(never.levels == 0) and np.all(never.reorder_points == -1)
    one_week = read_order_up_to([4, 3, 0, 0, 0, 0])  # (1, 4) on a shop of capacity 5
    assert (int(one_week.levels), int(one_week.reorder_points), one_week.exact) == (4, 1, True)
    # ordering up to two different levels, a gap in the ordering stocks, an order from stock 2 only
    for orders in ([4, 2, 0, 0, 0, 0], [4, 0, 2, 0, 0, 0], [0, 0, 1, 0, 0, 0]):
        assert not read_order_up_to(orders).exact, orders
    assert int(read_order_up_to([4, 0, 2, 0, 0, 0]).reorder_points) == 2
    for bad in ([[1, 2], [0, 0]], [0, 2, 0], [-1, 0, 0], [0.5, 0, 0], [[True, False]], [3]):
        with pytest.raises(ValueError):
            read_order_up_to(np.array(bad))


@pytest.mark.parametrize("name", list(INSTANCES))
def test_read_order_up_to_on_the_optimal_policy(name):
    mdp = bike_store(*INSTANCES[name])
    policy = backward_induction(mdp).policy
    levels, reorder = _order_up_to_read_off(mdp, policy)
    read = read_order_up_to(policy)
    np.testing.assert_array_equal(read.levels, levels)
    np.testing.assert_array_equal(read.reorder_points, reorder)
    assert read.exact == np.array_equal(order_up_to(mdp, levels, reorder), policy)


def test_order_up_to_policies_is_the_whole_stationary_family():
    mdp = bike_store(6, 0.1, 1.0, 1.0, 2.0, Distribution.poisson(2.0), H=4)
    family = order_up_to_policies(mdp)
    assert len(family) == 6 * 7 // 2 + 1 == len(order_up_to_policies(6))
    assert set(family) == {(-1, 0)} | {(s, S) for S in range(1, 7) for s in range(S)}
    seen = set()
    for (s, S), policy in family.items():
        assert policy.shape == (4, 7)
        read = read_order_up_to(policy)
        assert read.exact and np.all(read.reorder_points == s) and np.all(read.levels == (S if s >= 0 else 0))
        seen.add(policy.tobytes())
    assert len(seen) == len(family)  # no policy listed twice
    with pytest.raises(ValueError, match="capacity"):
        order_up_to_policies(0)


@pytest.mark.parametrize("name", list(INSTANCES))
@pytest.mark.parametrize("salvage_price", [0.0, 0.8])
def test_salvage_folded_into_the_last_reward_equals_a_terminal_value(name, salvage_price):
    # Remark 1.11 (iii): folding v s' into r_H is the same as starting the recursion from V_{H+1} = v s
    store = bike_store_dynamics(*INSTANCES[name])
    mdp = store.mdp()
    folded = with_salvage(mdp, salvage_price)
    truth = _brute_force_values(store, salvage_price)
    sol = backward_induction(folded)
    np.testing.assert_allclose(sol.V[:-1], truth[:-1], rtol=1e-11, atol=1e-9)
    np.testing.assert_array_equal(sol.V[-1], 0.0)
    np.testing.assert_array_equal(folded.P, mdp.P)
    np.testing.assert_array_equal(folded.mu, mdp.mu)
    np.testing.assert_array_equal(folded.allowed, mdp.allowed)
    np.testing.assert_array_equal(folded.r[:-1], mdp.r[:-1])
    # a season's return now includes v S_{H+1}: exact law against the simulator's seasons
    policy = sol.policy
    law = return_distribution(folded, policy)
    seasons = simulate_store(store, policy, 20_000, np.random.default_rng(11))
    total = seasons.returns + salvage_price * seasons.states[:, -1]
    assert abs(total.mean() - law.mean()) <= 5 * law.std() / math.sqrt(total.size) + 1e-12


@pytest.mark.parametrize("salvage_price", [0.0, 0.25, 0.6, 0.9])
def test_salvage_last_week_is_a_newsvendor(salvage_price):
    # One week, no fixed cost, an empty shop: order y maximizing h E[y ^ D] - C y + v E[(y - D)_+],
    # the newsvendor of Proposition 1.2 with gain g = h - C and loss l = C - v per unsold bike.
    h, C = 3.0, 1.0
    demand = Distribution.poisson(3.5)
    mdp = with_salvage(bike_store(15, 0.2, 0.0, C, h, demand, H=1), salvage_price)
    level = backward_induction(mdp).policy[0, 0]
    assert level == demand.quantile((h - C) / (h - salvage_price))


def test_with_salvage_rejects_a_bad_price():
    mdp = bike_store(*INSTANCES["poisson3-fixed-cost"])
    for bad in (-0.5, math.nan, math.inf):
        with pytest.raises(ValueError, match="salvage_price"):
            with_salvage(mdp, bad)
