"""Safe or risky (Example 1.19, Exercise 1.5): return laws against enumeration of the coin flips."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from course.distribution import Distribution
from course.dp import backward_induction, evaluate
from course.examples.safe_or_risky import (ACTIONS, STATES, adaptive_policy, open_loop_policy,
                                           safe_or_risky)
from course.laws import return_distribution


def _law_by_coins(H, choose):
    """Law of the return when ``choose(t, last_reward)`` picks 'a' or 'b'.

    Each round has its own fair coin (reward 0 or 2 if b is played, ignored if a is played); the
    2^H coin patterns are equally likely.
    """
    values = []
    for coins in itertools.product((0, 2), repeat=H):
        total, last = 0, None
        for t in range(H):
            last = 1 if choose(t, last) == "a" else coins[t]
            total += last
        values.append(total)
    return Distribution.uniform(values)


def test_example_1_19_laws():
    mdp = safe_or_risky(1)
    law_a = return_distribution(mdp, open_loop_policy(mdp, "a"))
    law_b = return_distribution(mdp, open_loop_policy(mdp, "b"))
    assert law_a.allclose(Distribution.point(1.0))
    assert law_b.allclose(Distribution([0.0, 2.0], [0.5, 0.5]))
    assert law_a.mean() == law_b.mean() == 1.0
    assert law_a.var() == 0.0 and law_b.var() == pytest.approx(1.0)
    assert law_b.quantile(0.5) == 0.0           # the lower median of b
    assert law_b.cdf(0.0) == 0.5                # a zero return half of the time
    # the two actions are tied for the mean
    sol = backward_induction(mdp)
    assert sol.Q[0, 0, 0] == pytest.approx(sol.Q[0, 0, 1])


def test_model_records_the_reward_in_the_next_state():
    mdp = safe_or_risky(3)
    assert mdp.state_names == STATES and mdp.action_names == ACTIONS
    np.testing.assert_allclose(mdp.P[0].sum(-1), 1.0)
    for s in range(4):
        np.testing.assert_allclose(mdp.P[0, s, 0], [0, 0, 1, 0])
        np.testing.assert_allclose(mdp.P[0, s, 1], [0, 0.5, 0, 0.5])
        for a in range(2):
            np.testing.assert_array_equal(mdp.r[0, s, a], [0, 0, 1, 2])
    np.testing.assert_allclose(mdp.expected_reward[0], 1.0)
    assert mdp.mu[STATES.index("start")] == 1.0


@pytest.mark.parametrize("H", [1, 2, 3, 5])
def test_open_loop_laws_against_coin_enumeration(H):
    mdp = safe_or_risky(H)
    for plan in itertools.product("ab", repeat=H):
        plan = "".join(plan)
        truth = _law_by_coins(H, lambda t, last: plan[t])
        law = return_distribution(mdp, open_loop_policy(mdp, plan))
        assert law.allclose(truth, atol=1e-12)
        # b played k times: 2 * Binomial(k, 1/2) plus the sure rewards
        k = plan.count("b")
        assert law.allclose(Distribution.binomial(k, 0.5).scale(2.0).shift(H - k), atol=1e-12)
        assert evaluate(mdp, open_loop_policy(mdp, plan))[0, 0] == pytest.approx(H)


def test_exercise_1_5_thresholds():
    mdp = safe_or_risky(2)
    laws = {plan: return_distribution(mdp, open_loop_policy(mdp, plan)) for plan in ("aa", "ab", "ba", "bb")}
    adaptive = return_distribution(mdp, adaptive_policy(mdp))
    truth = _law_by_coins(2, lambda t, last: "b" if t == 0 or last == 0 else "a")
    assert adaptive.allclose(truth, atol=1e-12)
    assert adaptive.allclose(Distribution([0, 2, 3], [0.25, 0.25, 0.5]))
    assert laws["aa"].allclose(Distribution.point(2.0))
    assert laws["ab"].allclose(laws["ba"]) and laws["ab"].allclose(Distribution([1, 3], [0.5, 0.5]))
    assert laws["bb"].allclose(Distribution([0, 2, 4], [0.25, 0.5, 0.25]))

    def best(u):
        values = {plan: law.prob_at_least(u) for plan, law in laws.items()}
        top = max(values.values())
        return {plan for plan, v in values.items() if v == pytest.approx(top)}, top

    assert best(1) == ({"aa", "ab", "ba"}, 1.0)
    assert best(2) == ({"aa"}, 1.0)
    assert best(3) == ({"ab", "ba"}, 0.5)
    # for each threshold some open-loop policy does at least as well as the adaptive one ...
    for u in (1, 2, 3):
        assert best(u)[1] >= adaptive.prob_at_least(u)
    # ... but only the adaptive one reaches P(W >= 2) = 3/4 and P(W >= 3) = 1/2 together
    assert (adaptive.prob_at_least(2), adaptive.prob_at_least(3)) == (0.75, 0.5)
    for law in laws.values():
        assert not (law.prob_at_least(2) >= 0.75 and law.prob_at_least(3) >= 0.5)


def test_bad_arguments():
    with pytest.raises(ValueError, match="horizon"):
        safe_or_risky(0)
    with pytest.raises(ValueError, match="plan"):
        open_loop_policy(safe_or_risky(2), "abc")
    with pytest.raises(ValueError, match="plan"):
        open_loop_policy(safe_or_risky(2), "ac")
