"""The bakery (Example 1.1, Proposition 1.2, Exercise 1.1) and learning the demand from sales.

Independent truths: the expected profit summed atom by atom and maximized over the integers; the
Poisson probabilities from ``math``; the CVaR of the profit law (``Distribution.cvar``) for the
closed form of ``cvar_profit`` and by brute force over the integers for ``cvar_optimal_quantity``;
``Distribution.from_samples(...).quantile`` for the plug-in quantity; for Kaplan-Meier, a
delta-method standard error computed from the true demand and stock laws, and the exact law of the
censored sales for the naive estimate (also the limits reached by ``bake_and_learn``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from course.distribution import Distribution
from course.examples.bakery import (bake_and_learn, cvar_optimal_quantity, cvar_profit, daily_profit,
                                    expected_profit, kaplan_meier, naive_demand_estimate, optimal_quantity,
                                    plug_in_quantity, profit_law, salvage_parameters, simulate_sales)


def _profit_by_atoms(demand, a, g, l):
    """E[g (a ^ D) - l (a - D)_+], summed over the atoms of the demand."""
    return math.fsum(p * (g * min(a, d) - l * max(a - d, 0.0)) for d, p in zip(demand.atoms, demand.probs))


def _integer_maximizers(demand, g, l, rtol=1e-12):
    grid = range(0, int(demand.max()) + 2)
    values = {a: _profit_by_atoms(demand, a, g, l) for a in grid}
    top = max(values.values())
    return [a for a, v in values.items() if v >= top - rtol * (1 + abs(top))], top


DEMANDS = {
    "poisson5": Distribution.poisson(5.0),
    "uniform0-3": Distribution.uniform([0, 1, 2, 3]),
    "two-point": Distribution([2.0, 7.0], [0.3, 0.7]),
    "binomial10": Distribution.binomial(10, 0.35),
}
MARGINS = [(1.0, 1.0), (3.0, 1.0), (1.0, 3.0), (2.0, 0.5), (0.3, 0.7)]


@pytest.mark.parametrize("name", list(DEMANDS))
@pytest.mark.parametrize("g,l", MARGINS)
def test_quantile_is_the_smallest_integer_argmax(name, g, l):
    demand = DEMANDS[name]
    a_star = optimal_quantity(demand, g, l)
    maximizers, top = _integer_maximizers(demand, g, l)
    assert a_star == min(maximizers)
    assert expected_profit(demand, a_star, g, l) == pytest.approx(top, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("name,g,l,interval", [
    ("uniform0-3", 1.0, 1.0, [1, 2]),       # F(1) = 1/2 = g/(g+l): every a in [1, 2] is optimal
    ("two-point", 3.0, 7.0, [2, 7]),        # F(2) = 0.3 = g/(g+l)
])
def test_ties_when_the_quantile_is_not_unique(name, g, l, interval):
    demand = DEMANDS[name]
    maximizers, top = _integer_maximizers(demand, g, l)
    assert maximizers == list(range(interval[0], interval[1] + 1))
    assert optimal_quantity(demand, g, l) == interval[0]
    # the expected profit is flat between the two ends (the real maximizers form an interval)
    grid = np.linspace(*interval, 11)
    np.testing.assert_allclose(expected_profit(demand, grid, g, l), top, rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(pmf=st.lists(st.integers(0, 20), min_size=1, max_size=12).filter(lambda w: sum(w) > 0),
       g=st.floats(0.05, 20.0), l=st.floats(0.05, 20.0))
def test_quantile_maximizes_the_expected_profit(pmf, g, l):
    weights = np.array(pmf, dtype=float)
    demand = Distribution(np.arange(weights.size), weights / weights.sum())
    a_star = optimal_quantity(demand, g, l)
    _, top = _integer_maximizers(demand, g, l)
    assert _profit_by_atoms(demand, a_star, g, l) >= top - 1e-9 * (1 + abs(top))


def test_expected_profit_is_vectorized_and_concave():
    demand = DEMANDS["poisson5"]
    a = np.linspace(0.0, 15.0, 301)
    phi = expected_profit(demand, a, 2.0, 1.0)
    assert phi.shape == a.shape
    np.testing.assert_allclose(phi, [_profit_by_atoms(demand, x, 2.0, 1.0) for x in a], rtol=1e-12, atol=1e-12)
    assert np.all(np.diff(phi, 2) <= 1e-12)  # concave (Proposition 1.2)
    assert expected_profit(demand, a[:21].reshape(3, 7), 2.0, 1.0).shape == (3, 7)


@pytest.mark.parametrize("name", list(DEMANDS))
@pytest.mark.parametrize("a", [0.0, 1.0, 2.5, 4.0, 9.0])
def test_profit_law_mean_is_the_expected_profit(name, a):
    demand = DEMANDS[name]
    law = profit_law(demand, a, 2.0, 0.5)
    assert law.mean() == pytest.approx(expected_profit(demand, a, 2.0, 0.5), rel=1e-12, abs=1e-12)
    assert law.max() <= 2.0 * a + 1e-12
    # the top atom g a has the probability P(D >= a) that everything is sold
    if a > 0:
        assert law.prob_at_least(2.0 * a) == pytest.approx(demand.prob_at_least(a))


def test_daily_profit_broadcasts_and_matches_the_formula():
    a = np.array([0.0, 1.5, 4.0, 10.0])[:, None]
    d = np.array([0.0, 2.0, 4.0, 7.25, 12.0])
    r = daily_profit(a, d, 2.0, 0.75)
    assert r.shape == (4, 5)
    expected = [[2.0 * min(x, y) - 0.75 * max(x - y, 0.0) for y in d] for x in a[:, 0]]
    np.testing.assert_allclose(r, expected, rtol=0, atol=1e-12)
    assert daily_profit(3.0, 5.0, 2.0, 1.0) == 6.0 and isinstance(daily_profit(3.0, 5.0, 2.0, 1.0), float)
    assert daily_profit(5.0, 3.0, 2.0, 1.0) == 4.0
    with pytest.raises(ValueError, match="demands"):
        daily_profit(1.0, -2.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="quantities"):
        daily_profit(-1.0, 2.0, 1.0, 1.0)


@pytest.mark.parametrize("name", list(DEMANDS))
@pytest.mark.parametrize("alpha", [0.02, 0.1, 0.3, 0.5, 0.9, 1.0])
def test_cvar_profit_is_the_cvar_of_the_profit_law(name, alpha):
    demand = DEMANDS[name]
    a = np.array([0.0, 0.5, 1.0, 2.0, 3.25, 5.0, 7.0, 9.5, 14.0])
    values = cvar_profit(demand, a, 2.0, 0.5, alpha)
    assert values.shape == a.shape
    truth = [profit_law(demand, x, 2.0, 0.5).cvar(alpha) for x in a]
    np.testing.assert_allclose(values, truth, rtol=1e-10, atol=1e-10)
    if alpha == 1.0:
        np.testing.assert_allclose(values, expected_profit(demand, a, 2.0, 0.5), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", list(DEMANDS))
@pytest.mark.parametrize("g,l", MARGINS)
@pytest.mark.parametrize("alpha", [0.05, 0.2, 0.5, 1.0])
def test_cvar_optimal_quantity_is_the_smallest_integer_argmax(name, g, l, alpha):
    demand = DEMANDS[name]
    grid = range(0, int(demand.max()) + 2)
    values = np.array([profit_law(demand, a, g, l).cvar(alpha) for a in grid])   # brute force
    top = values.max()
    best = min(a for a, v in zip(grid, values) if v >= top - 1e-12 * (1 + abs(top)))
    a_alpha = cvar_optimal_quantity(demand, g, l, alpha)
    assert a_alpha == best
    assert a_alpha <= optimal_quantity(demand, g, l)          # the risk-averse baker bakes less
    if alpha == 1.0:
        assert a_alpha == optimal_quantity(demand, g, l)
    with pytest.raises(ValueError, match="alpha"):
        cvar_optimal_quantity(demand, g, l, 0.0)


def test_exercise_1_1_salvage_value():
    price, cost, salvage, lam = 3.0, 1.0, 0.5, 20.0
    margin, loss = salvage_parameters(price, cost, salvage)
    assert (margin, loss) == (2.0, 0.5) and margin / (margin + loss) == pytest.approx(0.8)
    demand = Distribution.poisson(lam)
    a_star = optimal_quantity(demand, margin, loss)
    # independent: the 0.8-quantile of Poisson(20) from the probabilities computed with math
    pmf = [math.exp(-lam + k * math.log(lam) - math.lgamma(k + 1)) for k in range(80)]
    cdf = np.cumsum(pmf)
    assert a_star == int(np.argmax(cdf >= 0.8)) == 24
    # independent: brute-force argmax of the profit written with p, c, v directly
    def salvage_profit(a):
        return math.fsum(pk * (price * min(a, k) - cost * a + salvage * max(a - k, 0)) for k, pk in enumerate(pmf))
    profits = [salvage_profit(a) for a in range(60)]
    assert int(np.argmax(profits)) == a_star
    assert expected_profit(demand, a_star, margin, loss) == pytest.approx(profits[int(a_star)], rel=1e-10)


def test_salvage_parameters_checks():
    with pytest.raises(ValueError, match="price must exceed the cost"):
        salvage_parameters(1.0, 1.0, 0.5)
    with pytest.raises(ValueError, match="salvage price must be below the cost"):
        salvage_parameters(3.0, 1.0, 1.0)


def test_bad_newsvendor_arguments():
    with pytest.raises(ValueError, match="margin"):
        optimal_quantity(DEMANDS["poisson5"], 0.0, 1.0)
    with pytest.raises(ValueError, match="loss"):
        expected_profit(DEMANDS["poisson5"], 3.0, 1.0, -1.0)
    with pytest.raises(ValueError, match="nonnegative"):
        optimal_quantity(Distribution([-1.0, 2.0], [0.5, 0.5]), 1.0, 1.0)
    with pytest.raises(ValueError, match="Distribution"):
        optimal_quantity([1, 2, 3], 1.0, 1.0)
    with pytest.raises(ValueError, match="quantities"):
        profit_law(DEMANDS["poisson5"], -1.0, 1.0, 1.0)


# ------------------------------------------------------------------ learning from sales

@settings(max_examples=80, deadline=None)
@given(x=st.lists(st.integers(0, 9), min_size=1, max_size=40), g=st.sampled_from([0.25, 1.0, 2.0, 3.0, 7.0, 0.01]),
       l=st.sampled_from([0.25, 1.0, 0.5, 3.0, 100.0]))
def test_plug_in_quantity_is_the_quantile_of_the_empirical_law(x, g, l):
    x = np.array(x, dtype=float) * 0.5
    truth = Distribution.from_samples(x).quantile(g / (g + l))
    assert plug_in_quantity(x, g, l) == truth
    # one row per history
    rows = np.stack([x, x[::-1] + 1.0, np.sort(x) * 2.0])
    np.testing.assert_array_equal(plug_in_quantity(rows, g, l), [truth, truth + 1.0, 2.0 * truth])


def test_plug_in_quantity_by_hand():
    # n tau = 10 * 0.3 is 3 up to round-off: the third order statistic, not the fourth
    x = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 9.0, 8.0, 7.0, 6.0, 10.0])
    assert plug_in_quantity(x, 3.0, 7.0) == 3.0
    assert plug_in_quantity(x, 1.0, 1e-9) == 10.0 and plug_in_quantity(x, 1e-9, 1.0) == 1.0
    with pytest.raises(ValueError, match="nonempty"):
        plug_in_quantity(np.zeros((3, 0)), 1.0, 1.0)


def test_simulated_sales_are_censored_by_the_stock(rng):
    demand = Distribution.poisson(6.0)
    stock = rng.integers(0, 12, size=5000)
    sales, censored = simulate_sales(demand, stock, 5000, rng)
    assert np.all(sales <= stock)
    np.testing.assert_array_equal(censored, sales == stock)
    constant = simulate_sales(demand, 4, 1000, rng)
    assert constant.sales.max() <= 4 and constant.censored.mean() == pytest.approx(demand.prob_at_least(4), abs=0.06)
    with pytest.raises(ValueError, match="stock"):
        simulate_sales(demand, [1, 2], 3, rng)
    with pytest.raises(ValueError, match="n_days"):
        simulate_sales(demand, 3, 0, rng)
    with pytest.raises(ValueError, match="rng"):
        simulate_sales(demand, 3, 10, None)


def test_kaplan_meier_recovers_the_demand_while_the_naive_estimate_is_biased():
    demand = Distribution.poisson(8.0)
    stocks = np.arange(4, 15)                         # stock uniform on 4..14, independent of D
    n = 20_000
    rng = np.random.default_rng(2024)
    stock = rng.choice(stocks, size=n)
    sales, censored = simulate_sales(demand, stock, n, rng)
    km = kaplan_meier(sales, censored)
    naive = naive_demand_estimate(sales)

    xs = np.arange(0, 14)                             # below the largest stock, where D is identifiable
    F = demand.cdf(xs)
    p_stock_above = np.array([(stocks > x).mean() for x in xs])
    # delta-method standard error of the product-limit estimate, from the true laws:
    # Var log(1 - F_n(x)) ~ sum_{k <= x} h_k / ((1 - h_k) E[at risk at k]), at risk ~ n P(D >= k) P(stock > k)
    survive = demand.prob_at_least(xs)
    hazard = (survive - demand.prob_at_least(xs + 1)) / survive
    terms = hazard / ((1 - hazard) * n * survive * p_stock_above)
    se = (1 - F) * np.sqrt(np.cumsum(terms))
    assert np.all(np.abs(km(xs) - F) <= 5 * se + 1e-12)

    # the naive estimate estimates P(min(D, stock) <= x) = 1 - P(D > x) P(stock > x), not F(x)
    biased = 1 - demand.prob_at_least(xs + 1) * p_stock_above
    binomial_se = np.sqrt(biased * (1 - biased) / n)
    assert np.all(np.abs(naive.cdf(xs) - biased) <= 5 * binomial_se + 1e-12)
    assert np.max(naive.cdf(xs) - F) > 20 * np.max(se)  # visibly biased upward (demand underestimated)
    assert naive.mean() < demand.mean() - 0.3
    law = km.to_distribution()
    assert abs(law.mean() - demand.mean()) < 0.1


def test_kaplan_meier_small_example_by_hand():
    # sales 2 (exact), 3 (censored), 3 (exact), 5 (censored), 1 (exact), 3 (censored)
    sales = np.array([2, 3, 3, 5, 1, 3], dtype=float)
    censored = np.array([False, True, False, True, False, True])
    km = kaplan_meier(sales, censored)
    np.testing.assert_array_equal(km.support, [1, 2, 3])
    np.testing.assert_array_equal(km.events, [1, 1, 1])
    # at risk: at 1 all six; at 2 five (not the 1); at 3 the exact 3 and the censored 5 (censored 3s know D >= 3 only)
    np.testing.assert_array_equal(km.at_risk, [6, 5, 2])
    np.testing.assert_allclose(km.cdf, [1 / 6, 1 - (5 / 6) * (4 / 5), 1 - (5 / 6) * (4 / 5) * (1 / 2)])
    assert km(0.5) == 0.0 and km(2.5) == pytest.approx(1 / 3) and km(100) == pytest.approx(2 / 3)
    assert km.residual_mass == pytest.approx(1 / 3)
    law = km.to_distribution()
    assert law.allclose(Distribution([1, 2, 3, 5], [1 / 6, 1 / 6, 1 / 3, 1 / 3]))
    assert km.to_distribution(tail_value=9.0).max() == 9.0
    with pytest.raises(ValueError, match="tail_value"):
        km.to_distribution(tail_value=2.0)


def test_kaplan_meier_without_censoring_is_the_empirical_cdf(rng):
    x = rng.poisson(4.0, size=500).astype(float)
    km = kaplan_meier(x, np.zeros(500, dtype=bool))
    emp = Distribution.from_samples(x)
    np.testing.assert_allclose(km(np.arange(15)), emp.cdf(np.arange(15)), atol=1e-12)
    assert km.residual_mass == pytest.approx(0.0, abs=1e-12)


def test_kaplan_meier_with_a_constant_stock_equals_the_naive_estimate(rng):
    sales, censored = simulate_sales(Distribution.poisson(5.0), 6, 2000, rng)
    km = kaplan_meier(sales, censored)
    assert km.to_distribution().allclose(naive_demand_estimate(sales), atol=1e-12)


def test_kaplan_meier_checks():
    with pytest.raises(ValueError, match="censored"):
        kaplan_meier([1.0, 2.0], [0, 1])
    with pytest.raises(ValueError, match="nonempty"):
        kaplan_meier([], np.array([], dtype=bool))
    with pytest.raises(ValueError, match="nonnegative"):
        kaplan_meier([-1.0, 2.0], np.array([False, True]))


# ------------------------------------------------------------------ deciding and learning in turn

@pytest.mark.parametrize("estimator", ["naive", "kaplan-meier"])
@pytest.mark.parametrize("first", [0, 10, 17])
def test_without_exploration_a_low_stock_is_never_corrected(estimator, first):
    # below the 0.8-quantile 24 of Poisson(20), F < 0.8 on [0, s), and the estimate jumps to 1 at s
    demand = Distribution.poisson(20.0)
    stocks = bake_and_learn(demand, 2.0, 0.5, first, 6, 40, np.random.default_rng(first), estimator)
    assert stocks.shape == (7,)
    np.testing.assert_array_equal(stocks, first)


def test_with_exploration_kaplan_meier_finds_the_quantile_and_the_naive_baker_does_not():
    # one long round with stocks uniform on 6..34 (20 +/- 14): the naive estimate converges to the
    # law of the sales, P(min(D, S) <= x) = 1 - P(D > x) P(S > x), whose 0.8-quantile is computed
    # exactly; Kaplan-Meier converges to F (identifiable below 34), whose 0.8-quantile is 24.
    demand = Distribution.poisson(20.0)
    n = 100_000
    x = np.arange(0, 30)
    p_stock_above = np.clip((34 - x) / 29, 0, 1)
    sales_cdf = 1 - demand.prob_at_least(x + 1) * p_stock_above
    naive_limit = int(x[np.argmax(sales_cdf >= 0.8)])
    # the limits are decided by the sample: the levels around them are more than 5 standard errors
    # away from 0.8 (binomial for the naive CDF, the delta method for Kaplan-Meier as above)
    binomial_se = np.sqrt(0.8 * 0.2 / n)
    assert min(sales_cdf[naive_limit] - 0.8, 0.8 - sales_cdf[naive_limit - 1]) > 5 * binomial_se
    F, survive = demand.cdf(x), demand.prob_at_least(x)
    hazard = (survive - demand.prob_at_least(x + 1)) / survive
    se = (1 - F) * np.sqrt(np.cumsum(hazard / ((1 - hazard) * n * survive * p_stock_above)))
    assert F[24] - 0.8 > 5 * se[24] and 0.8 - F[23] > 5 * se[23]
    km = bake_and_learn(demand, 2.0, 0.5, 20, 1, n, np.random.default_rng(7), "kaplan-meier", jitter=14)
    naive = bake_and_learn(demand, 2.0, 0.5, 20, 1, n, np.random.default_rng(7), "naive", jitter=14)
    assert km[1] == 24.0
    assert naive[1] == naive_limit < 24


def test_bake_and_learn_checks():
    demand = Distribution.poisson(5.0)
    with pytest.raises(ValueError, match="estimator"):
        bake_and_learn(demand, 1.0, 1.0, 3, 2, 5, 0, "mean")
    with pytest.raises(ValueError, match="jitter"):
        bake_and_learn(demand, 1.0, 1.0, 3, 2, 5, 0, jitter=-1)
    with pytest.raises(ValueError, match="n_rounds"):
        bake_and_learn(demand, 1.0, 1.0, 3, 0, 5, 0)
    with pytest.raises(ValueError, match="rng"):
        bake_and_learn(demand, 1.0, 1.0, 3, 2, 5, None)
