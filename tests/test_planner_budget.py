"""The atom budget of optimize_threshold and optimize_cvar (``max_atoms``), against independent truths.

* the exact planner (no budget, itself checked against every history-dependent policy in
  ``test_risk_planning``): the budgeted value must lie within the stated bound of it, the threshold
  sandwich ``p(u + D) <= value <= p(u - D)`` for the probability of reaching u and
  ``|value - optimum| <= D`` for CVaR;
* the exact law of the returned policy, by enumeration of its trajectories (``bruteforce``): it
  reaches ``u - D`` with probability at least the value, and its CVaR is at least ``value - D``;
* the pathwise lemma behind both bounds, ``|W - kept sum| <= D`` on every trajectory;
* an example where the bounds are attained (so that a smaller stated bound would be wrong);
* Monte Carlo simulation, and two budgets against each other, where H is too large for the exact
  planner.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bruteforce import random_mdp, return_law, trajectories
from course.distribution import Distribution
from course.mdp import FiniteMDP
from course.memory_planning import SUM_RTOL, _sum_scale, optimize_cvar, optimize_threshold
from course.simulate import simulate

FAST = settings(max_examples=30, deadline=None)


@st.composite
def budget_cases(draw, max_S=3, max_H=4):
    seed = draw(st.integers(0, 2 ** 31 - 1))
    S, A, H = draw(st.integers(1, max_S)), draw(st.integers(1, 2)), draw(st.integers(1, max_H))
    flags = [draw(st.booleans()) for _ in range(3)]
    mdp = random_mdp(np.random.default_rng(seed), S, A, H, integer_rewards=False, stationary=flags[0],
                     reward_on_next=flags[1], masked=flags[2] and A > 1)
    return mdp, draw(st.integers(1, 40))


def law_of(mdp, policy) -> Distribution:
    atoms, probs = return_law(mdp, policy)
    return Distribution(atoms, probs)


def atol_of(mdp) -> float:
    """The rounding tolerance of the planners (a return within it below u reaches u)."""
    return SUM_RTOL * _sum_scale(mdp)


def thresholds(exact_sums: np.ndarray) -> np.ndarray:
    """Thresholds where the optimum jumps, and between: the exact final sums and their midpoints."""
    w = exact_sums[:: max(1, exact_sums.size // 12)]
    return np.concatenate((w, (w[1:] + w[:-1]) / 2, [w[0] - 1.0, w[-1] + 1.0]))


def final_kept_sum(sol, rewards: np.ndarray) -> np.ndarray:
    """The final kept sum that the planner followed for histories ``rewards`` (n, H)."""
    policy, H = sol.policy, rewards.shape[1]
    idx = policy.kept_index(H - 1, rewards[:, :H - 1])
    return sol.sums[H][policy.cell_index(H - 1, policy.sums[H - 1][idx] + rewards[:, H - 1])]


# ---------------------------------------------------------------- bounds on random MDPs

@FAST
@given(budget_cases())
def test_threshold_value_is_within_the_stated_shift(case):
    mdp, K = case
    exact = optimize_threshold(mdp, 0.0)
    for u in thresholds(exact.sums[-1]):
        sol = optimize_threshold(mdp, u, max_atoms=K)
        D = sol.threshold_shift
        assert all(w.size <= K for w in sol.sums) and sol.max_atoms == K
        assert all(v.shape == (mdp.n_states, w.size) for v, w in zip(sol.V, sol.sums))
        assert optimize_threshold(mdp, u + D).value <= sol.value + 1e-12
        assert sol.value <= optimize_threshold(mdp, u - D).value + 1e-12
        # the returned policy, on the true return: P(W >= u - D) >= value (same tolerance as the planner)
        assert law_of(mdp, sol.policy).prob_at_least(u - D - atol_of(mdp)) >= sol.value - 1e-12


@FAST
@given(budget_cases(), st.sampled_from([0.05, 0.3, 0.7, 1.0]))
def test_cvar_value_and_policy_are_within_the_stated_bound(case, alpha):
    mdp, K = case
    exact = optimize_cvar(mdp, alpha)
    sol = optimize_cvar(mdp, alpha, max_atoms=K)
    assert all(w.size <= K for w in sol.policy.sums) and sol.candidates.size <= K
    assert abs(sol.value - exact.value) <= sol.error_bound + 1e-10
    own = law_of(mdp, sol.policy).cvar(alpha)
    assert own >= sol.value - sol.error_bound - 1e-10
    assert own <= exact.value + 1e-10  # nothing beats the optimum: the exact planner is right too


@FAST
@given(budget_cases())
def test_kept_sum_stays_within_the_shift_on_every_trajectory(case):
    # the lemma of both proofs: |W - W_kept| <= D pathwise, whatever the policy
    mdp, K = case
    sol = optimize_threshold(mdp, 0.0, max_atoms=K)
    trajs = trajectories(mdp, sol.policy)
    rewards = np.array([tr.rewards for tr in trajs]).reshape(len(trajs), mdp.horizon)
    if sol.policy.cells is None:  # nothing merged: the kept sums are the exact ones
        assert sol.threshold_shift == 0.0
        return
    kept = final_kept_sum(sol, rewards)
    W = np.array([tr.ret for tr in trajs])
    assert np.all(np.abs(W - kept) <= sol.threshold_shift * (1 + 1e-12) + 1e-12)


@FAST
@given(budget_cases(max_S=3, max_H=3), st.sampled_from([0.2, 1.0]))
def test_a_budget_that_is_not_needed_gives_the_exact_result(case, alpha):
    mdp, _ = case
    exact = optimize_threshold(mdp, 0.0)
    K = max(w.size for w in exact.sums)
    for u in thresholds(exact.sums[-1])[:4]:
        a, b = optimize_threshold(mdp, u), optimize_threshold(mdp, u, max_atoms=K)
        assert b.value == a.value and b.threshold_shift == 0.0 and b.policy.cells is None
        for x, y in zip(a.sums + a.V + a.policy.actions, b.sums + b.V + b.policy.actions):
            np.testing.assert_array_equal(x, y)
    a, b = optimize_cvar(mdp, alpha), optimize_cvar(mdp, alpha, max_atoms=K)
    assert (b.value, b.threshold_c, b.error_bound) == (a.value, a.threshold_c, 0.0)
    np.testing.assert_array_equal(b.objective, a.objective)
    for x, y in zip(a.policy.actions, b.policy.actions):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------ the bounds are attained

def two_arms(H: int) -> FiniteMDP:
    """One state, action 0 pays 0 and action 1 pays 1, for H steps: the best return is H surely."""
    return FiniteMDP(np.ones((1, 2, 1)), np.array([[0.0, 1.0]]), np.ones(1), horizon=H)


@pytest.mark.parametrize("H", [1, 3])
def test_bounds_are_attained_with_a_budget_of_one(H):
    # With one kept sum per step, the candidates w + 0 and w + 1 merge into w + 1/2: the kept
    # return is H/2 whatever the policy, and D = H/2.  The CVaR bound is then an equality, and the
    # threshold sandwich is tight: no smaller shift is true.
    mdp = two_arms(H)
    sol = optimize_cvar(mdp, 0.5, max_atoms=1)
    assert sol.error_bound == pytest.approx(H / 2)
    assert optimize_cvar(mdp, 0.5).value == H
    assert abs(sol.value - H) == pytest.approx(sol.error_bound)
    u = H / 2 + 0.01
    thr = optimize_threshold(mdp, u, max_atoms=1)
    D = thr.threshold_shift
    assert D == pytest.approx(H / 2) and thr.value == 0.0
    assert optimize_threshold(mdp, u + D).value <= thr.value  # p(u + D) = 0: true
    assert optimize_threshold(mdp, u + 0.9 * D).value == 1.0  # a shift 10% smaller would be false


@pytest.mark.parametrize("seed", range(3))
def test_the_merge_uses_the_budget_and_moves_sums_little(seed):
    # the runs have about equal lengths: the largest move of a step is about (its range) / (2K)
    mdp = random_mdp(np.random.default_rng(seed), 3, 2, 4, integer_rewards=False)
    exact = optimize_threshold(mdp, 0.0).sums
    K = 50
    sol = optimize_threshold(mdp, 0.0, max_atoms=K)
    assert all(0.8 * K <= w.size <= K for w, e in zip(sol.sums, exact) if e.size > K)
    assert exact[-1][0] <= sol.sums[-1][0] and sol.sums[-1][-1] <= exact[-1][-1]
    assert sol.threshold_shift <= 1.5 * sum(np.ptp(w) for w in exact[1:]) / (2 * K)


# ------------------------------------------------------------- beyond the exact planner

def test_real_rewards_with_twenty_steps_run_within_the_budget():
    mdp = random_mdp(np.random.default_rng(7), 3, 2, 20, integer_rewards=False)
    with pytest.raises(ValueError, match="max_sums"):  # what happened before the budget
        optimize_threshold(mdp, 0.0)
    with pytest.raises(ValueError, match="max_sums"):
        optimize_cvar(mdp, 0.2)
    u, alpha, n = 0.5, 0.2, 40_000
    fine = optimize_threshold(mdp, u, max_atoms=2000)
    coarse = optimize_threshold(mdp, u, max_atoms=200)
    for sol, K in ((fine, 2000), (coarse, 200)):
        assert all(w.size <= K for w in sol.sums) and 0.0 < sol.threshold_shift < 1.0
    # two budgets bracket the same optimum: p(u + D) <= value(u) <= p(u - D) for each
    both = fine.threshold_shift + coarse.threshold_shift
    assert optimize_threshold(mdp, u + both, max_atoms=2000).value <= coarse.value + 1e-12
    assert coarse.value <= optimize_threshold(mdp, u - both, max_atoms=2000).value + 1e-12
    # the policy reaches u - D at least as often as stated (5 sigma of n draws)
    W = simulate(mdp, fine.policy, n, np.random.default_rng(8)).returns
    hit = np.mean(W >= u - fine.threshold_shift)
    assert hit >= fine.value - 5 * math.sqrt(fine.value * (1 - fine.value) / n) - 1e-12

    c_fine, c_coarse = optimize_cvar(mdp, alpha, max_atoms=300), optimize_cvar(mdp, alpha, max_atoms=60)
    assert abs(c_fine.value - c_coarse.value) <= c_fine.error_bound + c_coarse.error_bound
    # CVaR of the policy >= value - D, by simulation: c - (c - W)_+ / alpha has mean <= CVaR(W)
    W = simulate(mdp, c_fine.policy, n, np.random.default_rng(9)).returns
    y = c_fine.threshold_c - np.maximum(c_fine.threshold_c - W, 0.0) / alpha
    assert y.mean() + 5 * y.std() / math.sqrt(n) >= c_fine.value - c_fine.error_bound


def test_budgeted_policy_refuses_impossible_histories():
    mdp = random_mdp(np.random.default_rng(3), 2, 2, 6, integer_rewards=False)
    sol = optimize_threshold(mdp, 0.0, max_atoms=5)
    assert sol.policy.cells is not None
    traj = trajectories(mdp, sol.policy)[0]
    history = tuple(x for pair in zip(traj.states, traj.actions) for x in pair)[:2 * 3 + 1]
    assert sol.policy(3, history, rewards=traj.rewards[:3]) in (0, 1)
    with pytest.raises(ValueError, match="cannot occur"):
        sol.policy(3, history, rewards=traj.rewards[:3] + 100.0)


# ------------------------------------------------------------------------------- errors

def test_bad_budgets_raise_and_name_the_problem():
    mdp = two_arms(2)
    for bad in (0, -3, 2.5, True, "5"):
        with pytest.raises(ValueError, match="max_atoms"):
            optimize_threshold(mdp, 1.0, max_atoms=bad)
        with pytest.raises(ValueError, match="max_atoms"):
            optimize_cvar(mdp, 0.5, max_atoms=bad)
    for bad in (0, 1.5, False):
        with pytest.raises(ValueError, match="max_sums"):
            optimize_threshold(mdp, 1.0, max_sums=bad)
    with pytest.raises(ValueError, match="exceeds max_sums"):
        optimize_threshold(mdp, 1.0, max_sums=10, max_atoms=11)
    with pytest.raises(ValueError, match="exceeds max_sums"):
        optimize_cvar(mdp, 0.5, max_sums=10, max_atoms=11)
    assert optimize_threshold(mdp, 1.0, max_sums=10, max_atoms=10).value == 1.0
