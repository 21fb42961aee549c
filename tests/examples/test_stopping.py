"""Photo booth (Example 1.6) and secretary (Example 1.7, Exercise 1.7) against closed forms."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest

from course.dp import backward_induction, evaluate, state_marginals
from course.laws import return_distribution
from course.examples.stopping import (CONTINUE, STOP, best_so_far, photo_booth, photo_booth_on_shots,
                                      photo_booth_thresholds, photo_booth_values, secretary,
                                      secretary_best_cutoff, secretary_cutoff_values,
                                      secretary_on_candidates, secretary_threshold_policy,
                                      secretary_threshold_value, stopping_time_law)

# ------------------------------------------------------------------------------ photo booth

VALUES, PROBS = [1.0, 2.0, 4.0], [0.25, 0.5, 0.25]     # no ties between a value and a continuation


def test_photo_booth_three_shots_by_hand():
    # One shot left: E[X] = 1/4 + 1 + 1 = 9/4.  Two: E[max(X, 9/4)] = (3/4)(9/4) + (1/4) 4 = 43/16.
    # Three: E[max(X, 43/16)] = (3/4)(43/16) + (1/4) 4 = 193/64.
    hand = [193 / 64, 43 / 16, 9 / 4]
    np.testing.assert_allclose(photo_booth_values(VALUES, PROBS, 3), hand, rtol=1e-15)
    sol = backward_induction(photo_booth(VALUES, PROBS, 3))
    assert sol.value == pytest.approx(193 / 64, rel=1e-14)
    # keep 4 at once, keep only 4 at the second shot, keep whatever comes last
    np.testing.assert_array_equal(sol.policy[:, :3], [[CONTINUE, CONTINUE, STOP],
                                                      [CONTINUE, CONTINUE, STOP],
                                                      [STOP, STOP, STOP]])


def test_photo_booth_return_law_by_hand():
    # Under the optimal rule the kept value is 4 unless the first two shots are not 4
    # (probability 9/16), and then it is the third shot.
    mdp = photo_booth(VALUES, PROBS, 3)
    law = return_distribution(mdp, backward_induction(mdp).policy)
    np.testing.assert_allclose(law.atoms, [1, 2, 4])
    np.testing.assert_allclose(law.probs, [9 / 64, 18 / 64, 37 / 64], rtol=1e-13)


@pytest.mark.parametrize("seed", range(6))
def test_photo_booth_backward_induction_is_the_recursion(seed):
    rng = np.random.default_rng(seed)
    K, H = int(rng.integers(1, 6)), int(rng.integers(1, 8))
    values = np.sort(rng.choice(np.arange(-5.0, 20.0), size=K, replace=False))
    probs = rng.dirichlet(np.ones(K))
    w = photo_booth_values(values, probs, H)
    sol = backward_induction(photo_booth(values, probs, H))
    assert sol.value == pytest.approx(w[0], rel=1e-12, abs=1e-12)
    # in shot state k at time t: max(v_k, w[t+1]); at the last time the shot must be kept
    expected = np.maximum(values[None, :], np.append(w[1:], -np.inf)[:, None])
    np.testing.assert_allclose(sol.V[:H, :K], expected, rtol=1e-12, atol=1e-12)
    assert np.all(np.diff(w) <= 1e-12)          # more shots left is never worse


def test_photo_booth_many_shots_approach_the_best_value():
    # Keeping only the best value 4 until the last shot gets at least 4 - 3 (3/4)^(H-1).
    H = 40
    assert 4 - 3 * 0.75 ** (H - 1) <= photo_booth_values(VALUES, PROBS, H)[0] <= 4


def test_photo_booth_must_keep_the_last_shot():
    mdp = photo_booth(VALUES, PROBS, 3)
    assert not mdp.allowed[2, :3, CONTINUE].any() and mdp.allowed[:2, :3].all()
    never_keep = np.full((3, 4), CONTINUE)
    with pytest.raises(ValueError):
        evaluate(mdp, never_keep)
    np.testing.assert_allclose(mdp.mu, PROBS + [0.0])
    assert mdp.state_names[-1] == "stopped" and mdp.action_names == ("keep", "continue")


@pytest.mark.parametrize("values,probs,H", [([1, 1, 2], [0.3, 0.3, 0.4], 2), ([1, 2], [0.5, 0.6], 2),
                                            ([1, 2], [0.5, 0.5, 0.0], 2), ([1, 2], [0.5, 0.5], 0)])
def test_photo_booth_bad_laws_are_rejected(values, probs, H):
    with pytest.raises(ValueError):
        photo_booth(values, probs, H)


# ------------------------------------------------------------------------------ secretary

def _formula(H, r):
    """(r/H) sum_{k=r+1}^H 1/(k-1), exactly; the rule with r = 0 hires the first candidate."""
    if r == 0:
        return Fraction(1, H)
    return Fraction(r, H) * sum(Fraction(1, k - 1) for k in range(r + 1, H + 1))


@pytest.mark.parametrize("H", [1, 2, 3, 4, 5, 8, 13, 30])
def test_secretary_value_is_the_best_cutoff_value(H):
    best = max(_formula(H, r) for r in range(H + 1))
    for reward in ("indicator", "conditional"):
        assert backward_induction(secretary(H, reward)).value == pytest.approx(float(best), rel=1e-12)
    for r in range(H + 1):
        assert secretary_threshold_value(H, r) == pytest.approx(float(_formula(H, r)), rel=1e-12)
        policy = secretary_threshold_policy(secretary(H), r)
        assert evaluate(secretary(H), policy)[0, 1] == pytest.approx(float(_formula(H, r)), rel=1e-12, abs=1e-15)


def test_secretary_small_values_by_hand():
    # H = 3: dismiss one, 1/2; H = 4: dismiss one, 11/24; H = 5: dismiss two, 13/30.
    for H, value in [(3, 1 / 2), (4, 11 / 24), (5, 13 / 30)]:
        assert backward_induction(secretary(H)).value == pytest.approx(value, rel=1e-14)


def test_secretary_tends_to_one_over_e():
    # The optimal value stays above 1/e and the gap is of order 1/H (about 0.32/H): here below 1/(2H).
    for H in (10, 20, 50, 100):
        gap = backward_induction(secretary(H)).value - 1 / math.e
        assert 0 < gap < 1 / (2 * H)
    assert backward_induction(secretary(100)).value == pytest.approx(1 / math.e, abs=0.005)


@pytest.mark.parametrize("H", [2, 3, 7, 10, 25, 100])
def test_secretary_optimal_rule_is_a_cutoff_rule(H):
    sol = backward_induction(secretary(H))
    q_best = sol.Q[:, 1]                                    # state I = 1
    hire_ok = q_best[:, STOP] >= q_best[:, CONTINUE] - 1e-12
    r = int(np.argmax(hire_ok))
    assert hire_ok[r:].all() and not hire_ok[:r].any()       # Lemma 3.18: dismiss, then hire the best so far
    assert np.all(sol.Q[:, 0, CONTINUE] >= sol.Q[:, 0, STOP] - 1e-12)   # never hire a candidate with I = 0
    assert secretary_threshold_value(H, r) == pytest.approx(sol.value, rel=1e-12)
    assert secretary_threshold_value(H, secretary_best_cutoff(H)) == pytest.approx(sol.value, rel=1e-12)
    if H >= 10:
        assert abs(r - H / math.e) <= 1
    if H == 100:
        assert r == 37 == secretary_best_cutoff(100)


@pytest.mark.parametrize("H", [1, 4, 9])
def test_secretary_relative_ranks_have_probability_one_over_t(H):
    # Exercise 1.7: dismissing everybody, candidate t+1 (code time t) is the best so far w.p. 1/(t+1).
    mdp = secretary(H)
    marginals = state_marginals(mdp, np.full((H, mdp.n_states), CONTINUE))
    np.testing.assert_allclose(marginals[:H, 1], 1 / np.arange(1, H + 1), rtol=1e-14)
    assert marginals[H, 2] == pytest.approx(1.0)


def test_secretary_return_laws_of_the_two_models():
    H = 10
    indicator, conditional = secretary(H), secretary(H, "conditional")
    sol = backward_induction(indicator)
    law = return_distribution(indicator, sol.policy)
    np.testing.assert_allclose(law.atoms, [0, 1])
    assert law.probs[1] == pytest.approx(sol.value, rel=1e-12)
    policy3 = backward_induction(conditional).policy
    law3 = return_distribution(conditional, policy3)
    assert law3.mean() == pytest.approx(sol.value, rel=1e-12)
    assert np.allclose(law3.atoms * H, np.round(law3.atoms * H))      # values k/H
    assert law3.max() <= 1 and len(law3) > 2


def test_secretary_cutoff_rule_on_random_permutations(rng):
    # Monte Carlo on i.i.d. uniform candidates (the definition of Example 1.7, no relative ranks):
    # the success frequency of the cutoff rule is within 4 standard errors of the MDP's value.
    H, r, n = 12, 4, 200_000
    U = rng.random((n, H))
    best_so_far = U == np.maximum.accumulate(U, axis=1)
    best_so_far[:, :r] = False
    hired = np.argmax(best_so_far, axis=1)
    success = best_so_far.any(axis=1) & (hired == np.argmax(U, axis=1))
    value = evaluate(secretary(H), secretary_threshold_policy(secretary(H), r))[0, 1]
    se = math.sqrt(value * (1 - value) / n)
    assert abs(success.mean() - value) < 4 * se


@pytest.mark.parametrize("H,reward", [(0, "indicator"), (2.5, "indicator"), (3, "expected")])
def test_secretary_bad_parameters_are_rejected(H, reward):
    with pytest.raises(ValueError):
        secretary(H, reward)


# ------------------------------------------------------------------ thresholds, stopping times, simulation

def _law_dict(law):
    return dict(zip(law.atoms.tolist(), law.probs.tolist()))


def test_photo_booth_thresholds_are_the_optimal_policy():
    for seed in range(5):
        rng = np.random.default_rng(seed)
        K, H = int(rng.integers(1, 6)), int(rng.integers(1, 8))
        values = np.sort(rng.choice(np.arange(-5.0, 20.0), size=K, replace=False)) + 0.1
        probs = rng.dirichlet(np.ones(K))
        c = photo_booth_thresholds(values, probs, H)
        policy = backward_induction(photo_booth(values, probs, H)).policy
        keep = values[None, :] >= c[:, None]
        np.testing.assert_array_equal(policy[:, :K] == STOP, keep)
        assert c[-1] == -np.inf and np.all(np.diff(c) <= 0)


def test_photo_booth_stopping_time_by_hand():
    # VALUES, PROBS, H = 3: keep 4 at once (1/4), else keep only 4 at the second shot (3/4 * 1/4),
    # else keep the third shot (9/16).
    mdp = photo_booth(VALUES, PROBS, 3)
    law = stopping_time_law(mdp, backward_induction(mdp).policy)
    np.testing.assert_allclose(law.atoms, [1, 2, 3])
    np.testing.assert_allclose(law.probs, [1 / 4, 3 / 16, 9 / 16], rtol=1e-14)
    # "always continue until forced" stops at the last shot
    late = np.full((3, 4), CONTINUE)
    late[2] = STOP
    assert _law_dict(stopping_time_law(mdp, late)) == {3.0: 1.0}


def test_photo_booth_on_shots_by_hand():
    shots = np.array([[4.0, 1.0, 2.0], [1.0, 4.0, 2.0], [2.0, 1.0, 1.0], [1.0, 2.0, 4.0]])
    tau, kept = photo_booth_on_shots(shots, photo_booth_thresholds(VALUES, PROBS, 3))
    np.testing.assert_array_equal(tau, [1, 2, 3, 3])
    np.testing.assert_array_equal(kept, [4.0, 4.0, 1.0, 4.0])
    with pytest.raises(ValueError):
        photo_booth_on_shots(shots, [1.0, 2.0])


def test_photo_booth_simulated_shots_match_the_exact_laws(rng):
    # i.i.d. shots of Example 1.6, not the MDP: each frequency within 5 standard errors.
    values, probs, H, n = np.array([0.0, 1.0, 3.0, 7.0]), np.array([0.4, 0.3, 0.2, 0.1]), 5, 100_000
    mdp = photo_booth(values, probs, H)
    policy = backward_induction(mdp).policy
    shots = rng.choice(values, size=(n, H), p=probs)
    tau, kept = photo_booth_on_shots(shots, photo_booth_thresholds(values, probs, H))
    for law, sample in ((return_distribution(mdp, policy), kept), (stopping_time_law(mdp, policy), tau)):
        for x, p in zip(law.atoms, law.probs):
            assert abs(np.mean(sample == x) - p) < 5 * math.sqrt(p * (1 - p) / n) + 1e-12
        assert np.isin(sample, law.atoms).all()


def _cutoff_law(H, r):
    """Law of the hiring time of the cutoff rule, exactly: P(tau = k) = r / (k (k - 1)) for k > r."""
    if r == 0:
        return {1: Fraction(1)}
    law = {k: Fraction(r, k * (k - 1)) for k in range(r + 1, H + 1)}
    law[H + 1] = Fraction(r, H)
    return law


def _permutation_frequencies(H, r):
    """Exact law of (tau, success) of the cutoff rule by enumerating the H! orders of Example 1.7."""
    orders = np.array(list(itertools.permutations(range(H))), dtype=float)
    tau, success = secretary_on_candidates(orders, r)
    n = len(orders)
    law = {int(k): Fraction(int(np.sum(tau == k)), n) for k in np.unique(tau)}
    return law, Fraction(int(success.sum()), n)


@pytest.mark.parametrize("H", [1, 2, 4, 6])
def test_secretary_cutoff_rule_on_every_order(H):
    for r in range(H + 1):
        law, success = _permutation_frequencies(H, r)
        assert success == _formula(H, r)
        expected = {k: p for k, p in _cutoff_law(H, r).items() if p > 0}
        assert law == expected
        mdp_law = stopping_time_law(secretary(H), secretary_threshold_policy(secretary(H), r))
        assert _law_dict(mdp_law) == pytest.approx({k: float(p) for k, p in expected.items()}, rel=1e-12)


def test_relative_ranks_are_independent_on_every_order():
    # Exercise 1.7 by enumeration: P(I = i) = prod_t P(I_t = i_t) with P(I_t = 1) = 1/t.
    H = 5
    indicators = best_so_far(np.array(list(itertools.permutations(range(H))), dtype=float))
    patterns, counts = np.unique(indicators, axis=0, return_counts=True)
    assert patterns[:, 0].all()                                  # the first candidate is always the best so far
    assert len(patterns) == 2 ** (H - 1)
    for pattern, count in zip(patterns, counts):
        expected = math.prod(Fraction(1, t) if i else Fraction(t - 1, t) for t, i in enumerate(pattern, 1))
        assert Fraction(int(count), math.factorial(H)) == expected


@pytest.mark.parametrize("H", [1, 2, 3, 7, 20, 101])
def test_cutoff_values_are_the_closed_form(H):
    np.testing.assert_allclose(secretary_cutoff_values(H), [float(_formula(H, r)) for r in range(H + 1)],
                               rtol=1e-12, atol=1e-15)
    best = max(range(H + 1), key=lambda r: (_formula(H, r), -r))
    assert secretary_best_cutoff(H) == best


def test_stopping_time_law_of_the_optimal_policy_hires_the_last_on_a_tie():
    # Backward induction prefers the lower index on ties: with I = 0 at the last interview, hiring
    # and dismissing are both worth 0, so its policy hires her.  Same value, another stopping law.
    H = 10
    mdp = secretary(H)
    sol = backward_induction(mdp)
    cutoff = secretary_threshold_policy(mdp, 3)
    assert evaluate(mdp, cutoff)[0, 1] == pytest.approx(sol.value, rel=1e-12)
    greedy, rule = _law_dict(stopping_time_law(mdp, sol.policy)), _law_dict(stopping_time_law(mdp, cutoff))
    assert rule[11.0] == pytest.approx(0.3) and 11.0 not in greedy
    assert greedy[10.0] == pytest.approx(rule[10.0] + rule[11.0])


def test_secretary_simulation_and_bad_inputs(rng):
    H, r, n = 10, 3, 50_000
    tau, success = secretary_on_candidates(rng.random((n, H)), r)
    law = _cutoff_law(H, r)
    for k, p in law.items():
        p = float(p)
        assert abs(np.mean(tau == k) - p) < 5 * math.sqrt(p * (1 - p) / n)
    assert set(np.unique(tau)) <= set(law)
    assert not success[tau == H + 1].any()
    with pytest.raises(ValueError):
        secretary_on_candidates(rng.random((3, H)), H + 1)
    with pytest.raises(ValueError):
        best_so_far(np.zeros(4))
    with pytest.raises(ValueError):
        stopping_time_law(secretary(3).replace(action_names=("a", "b")), np.zeros((3, 4), dtype=int))
