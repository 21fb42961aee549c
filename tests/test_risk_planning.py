"""Tests of course.risk_planning against independent truths.

* entropic criteria: enumeration of every deterministic Markov policy, with the exact return law
  of each from the trajectory enumeration of ``bruteforce`` (formula (1.1)) and the entropic value
  of that law from ``Distribution.entropic``; Hoeffding's lemma and Jensen's inequality for the
  limit beta -> 0; closed forms and worst-/best-case dynamic programs for large |beta|;
* threshold and CVaR criteria: enumeration of *every* deterministic history-dependent policy on
  tiny MDPs (deterministic ones suffice, see ``test_threshold_and_cvar_match_all_history_policies``),
  an optimization over the full tree of histories, Monte Carlo simulation with tolerances derived
  from the sample size, and the hand computations of Exercise 1.5.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from bruteforce import all_deterministic_markov, random_mdp, random_policy, return_law, trajectories
from course.distribution import Distribution
from course.dp import backward_induction, evaluate
from course.mdp import FiniteMDP
from course.policies import HistoryPolicy
from course.memory_planning import (CvarSolution, RewardSumPolicy, ThresholdSolution,
                                    optimize_cvar, optimize_threshold)
from course.risk_planning import (EntropicSolution, FrontPiece, entropic_backward_induction,
                                  entropic_evaluate, entropic_front, entropic_policy_value)
from course.simulate import simulate


# ------------------------------------------------------------------------------- helpers

def safe_or_risky(H: int) -> FiniteMDP:
    """Example 1.19 repeated H times (Exercise 1.5 for H = 2).

    The book's problem has one state; its random reward is made a function of the transition as
    in Remark 1.11 (ii), by recording the last reward in the state: states 0 = start, 1, 2, 3 =
    "the last reward was 0, 1, 2".  Action 0 = a gives reward 1 surely, action 1 = b gives 0 or 2
    with probability 1/2 each, whatever the state.
    """
    S = 4
    P = np.zeros((S, 2, S))
    P[:, 0, 2] = 1.0
    P[:, 1, 1] = P[:, 1, 3] = 0.5
    reward_of_next = np.array([0.0, 0.0, 1.0, 2.0])
    r = np.broadcast_to(reward_of_next, (S, 2, S))
    return FiniteMDP(P, r, np.eye(S)[0], horizon=H, state_names=["start", "got 0", "got 1", "got 2"],
                     action_names=["a", "b"])


def law(mdp, policy, state=None) -> Distribution:
    """Exact return law by trajectory enumeration (independent of the library's recursions)."""
    atoms, probs = return_law(mdp, policy, state=state)
    return Distribution(atoms, probs)


def reached_pairs(mdp, policy) -> set[tuple[int, int]]:
    """The (t, s) with t < H visited with positive probability, from the trajectory list."""
    return {(t, int(tr.states[t])) for tr in trajectories(mdp, policy) for t in range(mdp.horizon)}


def reachable_histories(mdp) -> list[tuple[int, ...]]:
    """Every history (s_0, a_0, ..., s_t), t < H, of positive probability under some policy."""
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    out = []
    frontier = [(s,) for s in range(S) if mdp.mu[s] > 0]
    for t in range(H):
        out.extend(frontier)
        frontier = [h + (a, s2) for h in frontier for a in range(A) if mdp.allowed[t, h[-1], a]
                    for s2 in range(S) if mdp.P[t, h[-1], a, s2] > 0]
    return out


def all_history_policies(mdp):
    """Every deterministic history-dependent policy, as callables policy(t, history) -> action.

    Two policies that agree on every history of positive probability have the same trajectory
    law, so a policy is a choice of an admissible action at each reachable history.
    """
    histories = reachable_histories(mdp)
    choices = [np.flatnonzero(mdp.allowed[len(h) // 2, h[-1]]).tolist() for h in histories]
    def lookup(table):
        return lambda t, history: table[tuple(history)]

    for combo in itertools.product(*choices):
        yield lookup(dict(zip(histories, combo)))


def tree_optimum(mdp, terminal) -> float:
    """max over all policies of E[terminal(W)], by optimizing at every node of the history tree.

    Each history chooses its own action, so this is the optimum over history-dependent policies
    without using that (state, reward so far) is a sufficient statistic.
    """
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions

    def best(t, s, rewards):
        if t == H:
            return terminal(math.fsum(rewards))
        values = [math.fsum(float(mdp.P[t, s, a, s2]) * best(t + 1, s2, rewards + (float(mdp.r[t, s, a, s2]),))
                            for s2 in range(S) if mdp.P[t, s, a, s2] > 0)
                  for a in range(A) if mdp.allowed[t, s, a]]
        return max(values)

    return math.fsum(float(mdp.mu[s]) * best(0, s, ()) for s in range(S) if mdp.mu[s] > 0)


def final_sums(mdp) -> np.ndarray:
    """Every return that some policy produces with positive probability, by walking the tree."""
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    out = set()

    def walk(t, s, w):
        if t == H:
            out.add(w)
            return
        for a in range(A):
            for s2 in range(S):
                if mdp.allowed[t, s, a] and mdp.P[t, s, a, s2] > 0:
                    walk(t + 1, s2, w + float(mdp.r[t, s, a, s2]))

    for s in range(S):
        if mdp.mu[s] > 0:
            walk(0, s, 0.0)
    return np.array(sorted(out))


def reward_ranges(mdp) -> np.ndarray:
    """Bound (H+1,) on the range of W_{t:H}: sum over k >= t of max r_k - min r_k."""
    spans = np.array([float(np.ptp(mdp.r[t])) for t in range(mdp.horizon)])
    return np.concatenate((np.cumsum(spans[::-1])[::-1], [0.0]))


def extreme_dp(mdp, worst: bool) -> np.ndarray:
    """V[0] of max_pi min (worst=True) or max_pi max of W over trajectories of positive probability."""
    V = np.zeros(mdp.n_states)
    for t in range(mdp.horizon - 1, -1, -1):
        y = np.where(mdp.P[t] > 0, mdp.r[t] + V[None, None, :], np.inf if worst else -np.inf)
        Q = y.min(-1) if worst else y.max(-1)
        V = np.where(mdp.allowed[t], Q, -np.inf).max(-1)
    return V


# =============================================================================== entropic

def test_entropic_equals_best_markov_policy(tiny_mdp):
    mdp = tiny_mdp
    S = mdp.n_states
    policies = list(all_deterministic_markov(mdp))
    # exact laws of every deterministic Markov policy, from each state and from mu
    laws_from = [[law(mdp, policy, state=s) for s in range(S)] + [law(mdp, policy)] for policy in policies]
    scale = 1.0 + reward_ranges(mdp)[0]
    for beta in (-3.0, -0.4, 0.6, 2.5):
        sol = entropic_backward_induction(mdp, beta)
        assert isinstance(sol, EntropicSolution)
        assert sol.V.shape == (mdp.horizon + 1, S) and sol.Q.shape == (mdp.horizon, S, mdp.n_actions)
        assert np.all(sol.V[-1] == 0)
        values = np.array([[d.entropic(beta) for d in row] for row in laws_from])  # (policies, S + 1)
        best = values.max(axis=0)
        np.testing.assert_allclose(sol.V[0], best[:S], rtol=0, atol=1e-10 * scale)
        assert sol.value == pytest.approx(best[S], abs=1e-10 * scale)
        # the returned policy attains the optimum, and plays admissible actions only
        assert law(mdp, sol.policy).entropic(beta) == pytest.approx(best[S], abs=1e-10 * scale)
        assert np.all(mdp.allowed[np.arange(mdp.horizon)[:, None], np.arange(S), sol.policy])


@pytest.mark.parametrize("beta", [-2.0, 0.0, 1.5])
def test_entropic_evaluate_matches_law_of_randomized_policy(tiny_mdp, beta):
    mdp = tiny_mdp
    policy = random_policy(np.random.default_rng(7), mdp)
    V = entropic_evaluate(mdp, policy, beta)
    for s in range(mdp.n_states):
        assert V[0, s] == pytest.approx(law(mdp, policy, state=s).entropic(beta), abs=1e-10)
    assert entropic_policy_value(mdp, policy, beta) == pytest.approx(law(mdp, policy).entropic(beta), abs=1e-10)


def test_entropic_beta_zero_is_backward_induction(tiny_mdp):
    sol, ref = entropic_backward_induction(tiny_mdp, 0.0), backward_induction(tiny_mdp)
    np.testing.assert_array_equal(sol.V, ref.V)
    np.testing.assert_array_equal(sol.policy, ref.policy)
    assert sol.value == ref.value


@pytest.mark.parametrize("beta", [1e-1, -1e-1, 1e-3, -1e-3, 1e-6, -1e-6, 1e-12, -1e-12])
def test_entropic_converges_to_mean_as_beta_vanishes(tiny_mdp, beta):
    # Hoeffding's lemma: |J_beta(X) - E X| <= |beta| (b - a)^2 / 8 for X in [a, b], hence the same
    # bound between the optimal values; Jensen: J_beta <= E for beta < 0 and >= for beta > 0.
    mdp = tiny_mdp
    sol, ref = entropic_backward_induction(mdp, beta), backward_induction(mdp)
    R = reward_ranges(mdp)[:, None]
    rounding = 1e-12 * (1.0 + R)
    assert np.all(np.abs(sol.V - ref.V) <= abs(beta) * R ** 2 / 8 + rounding)
    if beta < 0:
        assert np.all(sol.V <= ref.V + rounding)
    else:
        assert np.all(sol.V >= ref.V - rounding)
    if abs(beta) <= 1e-12:  # far below every gap between mean Q-values: the same greedy policy
        np.testing.assert_array_equal(sol.policy, ref.policy)


def test_entropic_large_beta_closed_form_on_safe_or_risky():
    # With one decision, J_beta of a is 1 and of b is (1/beta) log((1 + e^{2 beta}) / 2); the steps
    # are independent, so the entropic value of H steps is H times the best one-step value.
    H = 10
    mdp = safe_or_risky(H)
    risky = 2.0 + (math.log1p(math.exp(-100.0)) - math.log(2)) / 50.0  # b at beta = 50
    for beta in (50.0, -50.0):
        sol = entropic_backward_induction(mdp, beta)
        # beta = +50 seeks the best case (b: 2 per step), beta = -50 fears the worst (a: 1 per step)
        expected_action, per_step = (1, risky) if beta > 0 else (0, 1.0)
        assert np.all(sol.policy == expected_action)
        np.testing.assert_allclose(sol.V[:, 0], per_step * np.arange(H, -1, -1), rtol=0, atol=1e-12 * H)
        assert sol.value == pytest.approx(H * per_step, abs=1e-12 * H)


@pytest.mark.parametrize("beta", [50.0, -50.0])
def test_entropic_large_beta_is_finite_and_sandwiched(beta):
    # Rewards of order H, so beta * W reaches several thousands: a naive exp would overflow.
    # For beta > 0: maxmax - H log(1/p_min) / beta <= V <= maxmax (the best path has probability
    # at least p_min^H); for beta < 0: maxmin <= V <= maxmin + H log(1/p_min) / |beta|.
    H = 20
    base = random_mdp(np.random.default_rng(5), 4, 3, H)
    mdp = base.replace(r=np.array(base.r) * H)
    sol = entropic_backward_induction(mdp, beta)
    assert np.all(np.isfinite(sol.V)) and np.isfinite(sol.value)
    p_min = float(mdp.P[mdp.P > 0].min())
    slack = H * math.log(1 / p_min) / abs(beta)
    eps = 1e-9 * H * float(np.abs(mdp.r).max())
    if beta > 0:
        top = extreme_dp(mdp, worst=False)
        assert np.all(sol.V[0] <= top + eps) and np.all(sol.V[0] >= top - slack - eps)
    else:
        bottom = extreme_dp(mdp, worst=True)
        assert np.all(sol.V[0] >= bottom - eps) and np.all(sol.V[0] <= bottom + slack + eps)


def test_entropic_small_beta_not_biased_by_row_sums_within_tolerance():
    # FiniteMDP accepts kernel rows that sum to 1 within 1e-9.  The entropic recursion must use
    # them as probability laws: an unnormalized sum would add log(row sum) / beta, of order 0.5
    # here, instead of a term of order beta.
    S = 3
    P = np.full((S, 1, S), 1.0 / S)
    P[:, 0, 0] += 5e-10  # rows sum to 1 + 5e-10
    rewards = np.arange(S, dtype=np.float64)
    mdp = FiniteMDP(P, np.broadcast_to(rewards, (S, 1, S)), np.full(S, 1.0 / S), horizon=2)
    for beta in (1e-9, -1e-9):
        sol = entropic_backward_induction(mdp, beta)
        np.testing.assert_allclose(sol.V, backward_induction(mdp).V, rtol=0, atol=1e-6)


def twin_actions_mdp(p, c, H: int = 3) -> FiniteMDP:
    """From state 0, actions 0 and 1 are equally good, but their Q-values differ by rounding.

    States 1..4 are exact copies of each other.  Action 0 moves from state 0 to them with
    probabilities ``p`` and rewards ``c``, action 1 with the reversed vectors: the two actions
    have the same return law, but the sums that give their values are taken in different orders.
    The probabilities below were chosen so that the rounding favors action 1; a tie rule without
    tolerance would then pick it.
    """
    S, A = 5, 2
    P = np.zeros((S, A, S))
    P[0, 0, 1:], P[0, 1, 1:] = p, p[::-1]
    P[1:, 0, 1:] = 0.25
    P[1:, 1, 1:] = [0.1, 0.2, 0.3, 0.4]
    r = np.zeros((S, A, S))
    r[1:, 0, :] = 1.0
    r[1:, 1, :] = [0.0, 0.0, 1.0, 2.0, 3.0]
    r[0, 0, 1:], r[0, 1, 1:] = c, c[::-1]
    return FiniteMDP(P, r, np.eye(S)[0], horizon=H)


def test_ties_go_to_the_lowest_action_index():
    real = twin_actions_mdp(np.array([0.188, 0.612, 0.062, 0.138]), np.array([2.85, 0.13, 2.54, 2.55]), H=2)
    integer = twin_actions_mdp(np.array([0.119, 0.329, 0.22, 0.332]), np.array([0.0, 1.0, 2.0, 3.0]))
    for mdp in (real, integer):  # the tie is real: both first actions give the same return law
        first = [np.stack([np.full(mdp.n_states, a)] + [np.asarray(backward_induction(mdp).policy[t])
                                                        for t in range(1, mdp.horizon)]) for a in (0, 1)]
        assert law(mdp, first[0]).allclose(law(mdp, first[1]), atol=1e-12)
    for beta in (-2.0, -0.7, 0.0, 0.7, 2.0):
        assert entropic_backward_induction(real, beta).policy[0, 0] == 0
    for piece in entropic_front(real, -2.0, 2.0, n_grid=8):
        assert piece.policy[0, 0] == 0
    for u in (3.0, 4.0):
        assert optimize_threshold(integer, u).policy(0, (0,), rewards=()) == 0
    for alpha in (0.3, 0.7):
        assert optimize_cvar(integer, alpha).policy(0, (0,), rewards=()) == 0
    # Exercise 1.5 with u = 3: a and b tie at the first decision (1/2 each), so a is played, then b
    sol = optimize_threshold(safe_or_risky(2), 3.0)
    assert sol.policy(0, (0,), rewards=()) == 0 and sol.policy(1, (0, 0, 2), rewards=(1.0,)) == 1


def test_entropic_tiny_probability_of_the_extreme_outcome():
    # One step, reward 1 with probability p = 1e-13 and 0 otherwise: J_beta = log1p(p (e^beta - 1)) / beta.
    # The accuracy asked is absolute, at the scale of the rewards (1): for beta = 40 the weight of
    # the best outcome is ~1e-13, and writing its log as log1p(-1 + 1e-13) would lose ~1e-5.
    p = 1e-13
    P = np.array([[[1 - p, p]], [[1 - p, p]]])
    mdp = FiniteMDP(P, np.broadcast_to(np.array([0.0, 1.0]), (2, 1, 2)), np.array([1.0, 0.0]), horizon=1)
    for beta in (40.0, 5.0, 0.3, -0.3, -5.0, -40.0):
        exact = math.log1p(p * math.expm1(beta)) / beta
        assert entropic_backward_induction(mdp, beta).value == pytest.approx(exact, rel=0, abs=1e-14)


# ----------------------------------------------------------------------------------- front

FRONT_MDPS = [(11, 3, 2, 3), (12, 3, 2, 3), (13, 2, 3, 3)]  # (seed, S, A, H)


@pytest.mark.parametrize("seed,S,A,H", FRONT_MDPS)
def test_entropic_front_matches_fine_grid(seed, S, A, H):
    mdp = random_mdp(np.random.default_rng(seed), S, A, H)
    lo, hi, tol = -6.0, 6.0, 1e-6
    pieces = entropic_front(mdp, lo, hi, tol=tol)
    assert all(isinstance(p, FrontPiece) for p in pieces)
    assert len(pieces) >= 2, "choose an MDP whose optimal policy changes in the range"
    assert pieces[0].beta_low == lo and pieces[-1].beta_high == hi
    for a, b in zip(pieces[:-1], pieces[1:]):
        assert a.beta_high == b.beta_low and a.beta_low < a.beta_high
    laws = [law(mdp, p.policy) for p in pieces]
    reached = [reached_pairs(mdp, p.policy) for p in pieces]
    # consecutive pieces differ on states they reach (otherwise they would have been merged)
    for k in range(len(pieces) - 1):
        assert any(pieces[k].policy[t, s] != pieces[k + 1].policy[t, s] for t, s in reached[k])
    breaks = np.array([p.beta_high for p in pieces[:-1]])
    for beta in np.linspace(lo, hi, 2000):
        if np.min(np.abs(breaks - beta)) <= 2 * tol:
            continue
        k = int(np.searchsorted(breaks, beta))
        sol = entropic_backward_induction(mdp, beta)
        assert laws[k].entropic(beta) == pytest.approx(sol.value, abs=1e-10)
        assert all(pieces[k].policy[t, s] == sol.policy[t, s] for t, s in reached[k])
    for k, p in enumerate(pieces):
        assert p.value_low == pytest.approx(laws[k].entropic(p.beta_low), abs=1e-10)
        assert p.value_high == pytest.approx(laws[k].entropic(p.beta_high), abs=1e-10)


@pytest.mark.parametrize("seed,S,A,H", FRONT_MDPS)
def test_entropic_front_breakpoints_are_crossings(seed, S, A, H):
    mdp = random_mdp(np.random.default_rng(seed), S, A, H)
    tol = 1e-6
    pieces = entropic_front(mdp, -6.0, 6.0, tol=tol)
    for left, right in zip(pieces[:-1], pieces[1:]):
        law_l, law_r = law(mdp, left.policy), law(mdp, right.policy)
        b = left.beta_high

        def gap(beta):
            return law_l.entropic(beta) - law_r.entropic(beta)

        # the left policy is better inside its piece, the right one inside its own; the crossing
        # of their entropic values, found by bisection on the exact laws, is within tol/2 of b
        a, c = 0.5 * (left.beta_low + b), 0.5 * (b + right.beta_high)
        assert gap(a) >= -1e-12 and gap(c) <= 1e-12
        assert gap(b - tol) >= -1e-12 and gap(b + tol) <= 1e-12
        for _ in range(80):
            m = 0.5 * (a + c)
            a, c = (m, c) if gap(m) >= 0 else (a, m)
        assert abs(0.5 * (a + c) - b) <= tol / 2 + 1e-12


@pytest.mark.parametrize("seed,n_pieces,door", [(34, 1, False), (34, 1, True), (21, None, False)])
def test_entropic_front_ignores_states_that_are_never_reached(seed, n_pieces, door):
    # State 2 is never reached from mu (no transition enters it): its optimal action may change
    # with beta, but that changes neither the trajectory law nor any value, so it is no breakpoint.
    # With seed 34 the reached states keep their actions on the whole range: a single piece.
    # With door=True, action 1 in state 0 leads to state 2 but costs 10, so no optimal policy
    # takes it: state 2 can be reached, but not by the policies of the front.
    base = random_mdp(np.random.default_rng(seed), 3, 2, 3)
    P = np.array(base.P)
    P[..., 2] = 0.0
    P[:, 2, :, :] = np.array(base.P)[:, 2, :, :]  # rows leaving state 2 are left unchanged
    empty = P[:, :2].sum(-1) == 0
    P[:, :2][empty] = np.eye(3)[0]  # a row that only led to state 2 now leads to state 0
    P[:, :2] /= P[:, :2].sum(-1, keepdims=True)
    r = np.array(base.r)
    if door:
        P[:, 0, 1] = [0.0, 0.0, 1.0]
        r[:, 0, 1] = -10.0
    mdp = FiniteMDP(P, r, np.array([0.5, 0.5, 0.0]))
    betas = np.linspace(-6.0, 6.0, 200)
    off_path = {tuple(entropic_backward_induction(mdp, b).policy[:, 2]) for b in betas}
    assert len(off_path) >= 2, "choose an MDP whose unreached state changes action in the range"
    pieces = entropic_front(mdp, -6.0, 6.0)
    if n_pieces is not None:
        assert len(pieces) == n_pieces
    for k in range(len(pieces) - 1):
        reached = reached_pairs(mdp, pieces[k].policy)
        assert all(s != 2 for _, s in reached)
        assert any(pieces[k].policy[t, s] != pieces[k + 1].policy[t, s] for t, s in reached)


def test_entropic_front_ending_at_zero_reports_means():
    # at beta = 0 the value of a piece is the mean return of its policy (Definition 1.17)
    mdp = random_mdp(np.random.default_rng(11), 3, 2, 3)
    for lo, hi in ((-2.0, 0.0), (0.0, 2.0)):
        pieces = entropic_front(mdp, lo, hi, n_grid=16)
        piece = pieces[-1] if hi == 0.0 else pieces[0]
        mean = float(mdp.mu @ evaluate(mdp, piece.policy)[0])
        assert (piece.value_high if hi == 0.0 else piece.value_low) == pytest.approx(mean, abs=1e-12)
        assert mean == pytest.approx(law(mdp, piece.policy).mean(), abs=1e-12)


def test_entropic_front_of_safe_or_risky_switches_at_zero():
    # b beats a exactly when beta > 0 (see the closed form above); at beta = 0 they tie and the
    # lowest index, a, is kept: one breakpoint, within tol of 0.
    mdp = safe_or_risky(2)
    tol = 1e-7
    pieces = entropic_front(mdp, -1.0, 2.0, tol=tol, n_grid=16)
    assert len(pieces) == 2
    assert abs(pieces[0].beta_high) <= tol
    assert np.all(pieces[0].policy == 0) and np.all(pieces[1].policy == 1)
    assert pieces[0].value_low == pytest.approx(2.0) and pieces[1].value_high == pytest.approx(
        2 * 0.5 * math.log((1 + math.exp(4.0)) / 2))


# ================================================================= threshold and CVaR

HISTORY_MDPS = [dict(seed=s, masked=m) for s, m in [(21, False), (22, False), (24, True), (25, False)]]


@pytest.mark.parametrize("case", HISTORY_MDPS, ids=lambda c: f"seed{c['seed']}{'-mask' if c['masked'] else ''}")
def test_threshold_and_cvar_match_all_history_policies(case):
    # Deterministic history-dependent policies suffice: P(W >= u) is linear in the law of the
    # trajectory, and CVaR = max_c of functions linear in it, so mixing policies never helps.
    mdp = random_mdp(np.random.default_rng(case["seed"]), 2, 2, 2, integer_rewards=True,
                     masked=case["masked"])
    laws = [law(mdp, policy) for policy in all_history_policies(mdp)]
    # more policies than the deterministic Markov ones (16 without a mask)
    assert len(laws) > (4 if case["masked"] else 16)
    support = np.unique(np.concatenate([d.atoms for d in laws]))
    for u in np.concatenate((support, support + 0.5, [support[0] - 1])):
        sol = optimize_threshold(mdp, u)
        assert isinstance(sol, ThresholdSolution)
        best = max(d.prob_at_least(u) for d in laws)
        assert sol.value == pytest.approx(best, abs=1e-12)
        assert law(mdp, sol.policy).prob_at_least(u) == pytest.approx(best, abs=1e-12)
    for alpha in (0.05, 0.2, 0.37, 0.5, 0.8, 1.0):
        sol = optimize_cvar(mdp, alpha)
        assert isinstance(sol, CvarSolution)
        best = max(d.cvar(alpha) for d in laws)
        assert sol.value == pytest.approx(best, abs=1e-10)
        own = law(mdp, sol.policy)
        assert own.cvar(alpha) == pytest.approx(best, abs=1e-10)
        c = sol.threshold_c
        shortfall = own.expected_utility(lambda w: np.maximum(c - w, 0.0))
        assert c - shortfall / alpha == pytest.approx(best, abs=1e-10)
        assert c in own.atoms or alpha == 1.0


@pytest.mark.parametrize("seed", [31, 32])
def test_threshold_and_cvar_match_history_tree_optimum(seed):
    mdp = random_mdp(np.random.default_rng(seed), 3, 2, 3, integer_rewards=True)
    finals = final_sums(mdp)
    for u in (-3.0, -1.0, 0.0, 1.0, 2.0, 4.0):
        best = tree_optimum(mdp, lambda w: 1.0 if w >= u else 0.0)
        assert optimize_threshold(mdp, u).value == pytest.approx(best, abs=1e-12)
    for alpha in (0.1, 0.3, 0.75):
        sol = optimize_cvar(mdp, alpha)

        def objective(c):
            return c + tree_optimum(mdp, lambda w: -max(c - w, 0.0)) / alpha

        best = max(objective(c) for c in finals)
        assert sol.value == pytest.approx(best, abs=1e-10)
        # no c between the final sums does better (the candidates are enough)
        fine = np.linspace(finals[0] - 1, finals[-1] + 1, 41)
        assert max(objective(c) for c in fine) <= sol.value + 1e-10


def test_optimal_policies_simulate_to_their_value():
    mdp = random_mdp(np.random.default_rng(41), 3, 2, 4, integer_rewards=True)
    n = 40_000
    u = 1.0
    sol = optimize_threshold(mdp, u)
    assert isinstance(sol.policy, HistoryPolicy) and isinstance(sol.policy, RewardSumPolicy)
    hits = simulate(mdp, sol.policy, n, np.random.default_rng(3)).returns >= u
    p = sol.value
    assert abs(hits.mean() - p) <= 5 * math.sqrt(p * (1 - p) / n) + 1e-12

    alpha = 0.25
    csol = optimize_cvar(mdp, alpha)
    c = csol.threshold_c
    exact = law(mdp, csol.policy)
    assert exact.cvar(alpha) == pytest.approx(csol.value, abs=1e-10)
    # c - (c - W)_+ / alpha has mean CVaR_alpha(W) for the optimal c; its std from the exact law
    y = exact.map(lambda w: c - np.maximum(c - w, 0.0) / alpha)
    W = simulate(mdp, csol.policy, n, np.random.default_rng(4)).returns
    estimate = np.mean(c - np.maximum(c - W, 0.0) / alpha)
    assert y.mean() == pytest.approx(csol.value, abs=1e-10)
    assert abs(estimate - csol.value) <= 5 * y.std() / math.sqrt(n) + 1e-12


def test_threshold_merges_float_sums():
    # One state; action 0 pays 0.2, 0.7, 0.1 at times 0, 1, 2 and action 1 pays 0.7, 0.1, 0.2.
    # In floating point 0.2 + 0.7 + 0.1 = 0.9999999999999999 but 0.7 + 0.1 + 0.2 = 1.0; the 8 paths
    # have 7 distinct exact sums {0.4, 0.5, 0.9, 1.0, 1.1, 1.5, 1.6}, and sums equal up to rounding
    # are merged.
    r = np.array([[[0.2, 0.7]], [[0.7, 0.1]], [[0.1, 0.2]]])  # (H, S, A)
    mdp = FiniteMDP(np.ones((3, 1, 2, 1)), r, np.ones(1))
    sol = optimize_threshold(mdp, 1.0)
    np.testing.assert_allclose(sol.sums[-1], [0.4, 0.5, 0.9, 1.0, 1.1, 1.5, 1.6], rtol=0, atol=1e-12)
    assert sol.value == 1.0
    assert optimize_threshold(mdp, 1.6 + 1e-6).value == 0.0
    assert 0.2 + 0.7 + 0.1 != 0.7 + 0.1 + 0.2  # the premise: the two orders round differently


def test_reward_sum_policy_single_history_and_bad_sum():
    mdp = safe_or_risky(2)
    policy = optimize_threshold(mdp, 3.0).policy
    # after (start, b, got 2) with reward 2, reaching 3 needs the sure reward 1: action a
    assert policy(1, (0, 1, 3), rewards=(2.0,)) == 0
    assert policy(1, (0, 1, 1), rewards=(0.0,)) in (0, 1)
    with pytest.raises(ValueError, match="cannot occur"):
        policy(1, (0, 1, 3), rewards=(0.5,))


# ---------------------------------------------------------------------- Exercise 1.5

def test_exercise_1_5_safe_or_risky_twice():
    mdp = safe_or_risky(2)
    # The book's Markov policies have one state, so they are the four (action at t=0, action at
    # t=1); in the enlarged state of Remark 1.11 (ii) they are the constant rows.
    markov = {name: np.array([[x] * 4, [y] * 4]) for name, (x, y) in
              {"aa": (0, 0), "ab": (0, 1), "ba": (1, 0), "bb": (1, 1)}.items()}
    expected = {"aa": ([2], [1]), "ab": ([1, 3], [0.5, 0.5]), "ba": ([1, 3], [0.5, 0.5]),
                "bb": ([0, 2, 4], [0.25, 0.5, 0.25])}
    laws = {name: law(mdp, pol) for name, pol in markov.items()}
    for name, (atoms, probs) in expected.items():
        assert laws[name].allclose(Distribution(atoms, probs), atol=1e-12)

    class BThenAIfTwo(HistoryPolicy):
        """b, then a if the first reward was 2 and b otherwise."""

        def act(self, t, states, actions, rewards, rng=None):
            if t == 0:
                return np.ones(states.shape[0], dtype=np.int64)
            return np.where(rewards[:, 0] == 2.0, 0, 1)

    memory = law(mdp, BThenAIfTwo())
    assert memory.allclose(Distribution([0, 2, 3], [0.25, 0.25, 0.5]), atol=1e-12)
    assert memory.prob_at_least(2) == pytest.approx(0.75) and memory.prob_at_least(3) == pytest.approx(0.5)
    # no Markov policy reaches (3/4, 1/2) for (P(W >= 2), P(W >= 3)) ...
    assert not any(d.prob_at_least(2) >= 0.75 - 1e-12 and d.prob_at_least(3) >= 0.5 - 1e-12
                   for d in laws.values())
    # ... yet for each single threshold a Markov policy is as good as any policy
    for u in (1, 2, 3, 4):
        sol = optimize_threshold(mdp, u)
        best_markov = max(d.prob_at_least(u) for d in laws.values())
        best_any = max(law(mdp, p).prob_at_least(u) for p in all_history_policies(mdp))
        assert sol.value == pytest.approx(best_markov) and sol.value == pytest.approx(best_any)
    # by hand: u = 1, 2 reached surely (aa), u = 3 with 1/2 (ab, ba or the memory policy), u = 4 with 1/4 (bb)
    assert [optimize_threshold(mdp, u).value for u in (1, 2, 3, 4, 5)] == pytest.approx([1, 1, 0.5, 0.25, 0])
    # simulating the optimal policy for u = 3 with the memory policy's law as a cross-check
    n = 20_000
    hits = simulate(mdp, optimize_threshold(mdp, 3).policy, n, np.random.default_rng(15)).returns >= 3
    assert abs(hits.mean() - 0.5) <= 5 * math.sqrt(0.25 / n)


# ------------------------------------------------------------------------------- errors

def test_bad_arguments_raise():
    mdp = safe_or_risky(2)
    for alpha in (0.0, -0.1, 1.5, float("nan"), "x"):
        with pytest.raises(ValueError, match="alpha"):
            optimize_cvar(mdp, alpha)
    for beta in (float("nan"), float("inf"), -float("inf"), None):
        with pytest.raises(ValueError, match="beta"):
            entropic_backward_induction(mdp, beta)
    for u in (float("nan"), float("inf"), "x"):
        with pytest.raises(ValueError, match="threshold"):
            optimize_threshold(mdp, u)
    with pytest.raises(ValueError, match="smaller"):
        entropic_front(mdp, 1.0, 1.0)
    with pytest.raises(ValueError, match="smaller"):
        entropic_front(mdp, 2.0, -1.0)
    with pytest.raises(ValueError, match="tol"):
        entropic_front(mdp, -1.0, 1.0, tol=0.0)
    with pytest.raises(ValueError, match="n_grid"):
        entropic_front(mdp, -1.0, 1.0, n_grid=1)
    with pytest.raises(ValueError, match="max_sums"):
        optimize_threshold(random_mdp(0, 3, 2, 3), 0.0, max_sums=5)
