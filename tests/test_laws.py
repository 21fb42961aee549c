"""Tests of course.laws against the enumeration of trajectories (Theorem 1.14) and invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bruteforce import (all_deterministic_markov, expectation, merge_atoms, random_mdp, random_policy,
                        return_law, tail_problem, trajectories)
from course.distribution import Distribution
from course.dp import evaluate
from course.laws import (exponential_moments, log_exponential_moments, moments, project_table,
                         return_distribution, return_distribution_table)
from course.mdp import FiniteMDP
from course.policies import as_randomized, count_deterministic_markov


def few_valued(rng, mdp, values):
    """The same MDP with rewards r(s, a, s2) drawn from a few real values (a polynomial support)."""
    r = rng.choice(np.asarray(values, dtype=float), size=np.shape(mdp.r))
    return mdp.replace(r=r) if not mdp.stationary else mdp.replace(r=r[0])


def random_grid(rng, low, high, h):
    """An irregular grid from low to high with spacings in [h / 3, h]."""
    steps = rng.uniform(h / 3, h, size=int(3 * (high - low) / h) + 2)
    grid = low + np.r_[0.0, np.cumsum(steps)]
    grid = grid[grid < high]
    return np.r_[grid, high] if high - grid[-1] > h / 3 else np.r_[grid[:-1], high]


def policies_of(mdp, seed=5):
    return [random_policy(np.random.default_rng(seed), mdp),
            random_policy(np.random.default_rng(seed + 1), mdp, deterministic=True)]


def assert_same_law(atoms, probs, ref_atoms, ref_probs):
    assert len(atoms) == len(ref_atoms), (atoms, ref_atoms)
    np.testing.assert_allclose(atoms, ref_atoms, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(probs, ref_probs, rtol=1e-10, atol=1e-14)


def w1(a1, p1, a2, p2) -> float:
    """Wasserstein-1 distance of two finite laws, the integral of |F1 - F2| (written out here)."""
    z = np.union1d(a1, a2)
    F1 = np.array([np.sum(p1[a1 <= x]) for x in z])
    F2 = np.array([np.sum(p2[a2 <= x]) for x in z])
    return float(np.sum(np.abs(F1 - F2)[:-1] * np.diff(z)))


def log_mean_exp(trajs, beta) -> float:
    """log E[exp(beta W)] over enumerated trajectories, shifted by the largest exponent."""
    terms = [(beta * tr.ret, tr.probability) for tr in trajs]
    top = max(x for x, _ in terms)
    return top + math.log(math.fsum(p * math.exp(x - top) for x, p in terms))


# ----------------------------------------------------------------------- the brute force

def test_bruteforce_is_a_probability_and_follows_history_policies(tiny_mdp):
    trajs = trajectories(tiny_mdp, policies_of(tiny_mdp)[0])
    assert math.fsum(tr.probability for tr in trajs) == pytest.approx(1.0, abs=1e-12)
    assert sum(1 for _ in all_deterministic_markov(tiny_mdp)) == count_deterministic_markov(tiny_mdp)
    # a callable that reads only the current state is the same policy as the Markov array
    det = policies_of(tiny_mdp)[1]
    four = return_law(tiny_mdp, lambda t, states, actions, rewards: det[t, states[-1]])
    two = return_law(tiny_mdp, lambda t, history: det[t, history[-1]])
    for atoms, probs in (four, two):
        assert_same_law(atoms, probs, *return_law(tiny_mdp, det))


# ------------------------------------------------------------------- return distribution

def test_return_distribution_matches_enumeration(tiny_mdp):
    for policy in policies_of(tiny_mdp):
        law = return_distribution(tiny_mdp, policy)
        assert isinstance(law, Distribution)
        assert_same_law(law.atoms, law.probs, *return_law(tiny_mdp, policy))
        for s in range(tiny_mdp.n_states):
            law = return_distribution(tiny_mdp, policy, state=s)
            assert_same_law(law.atoms, law.probs, *return_law(tiny_mdp, policy, state=s))


def test_return_distribution_table_at_every_time(tiny_mdp):
    policy = policies_of(tiny_mdp)[0]
    H, S = tiny_mdp.horizon, tiny_mdp.n_states
    for t in range(H):
        support, probs = return_distribution_table(tiny_mdp, policy, t=t)
        assert probs.shape == (S, support.size)
        assert np.all(np.diff(support) > 0)
        np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-12)
        sub, pol = tail_problem(tiny_mdp, policy, t)
        for s in range(S):
            keep = probs[s] > 0
            assert_same_law(support[keep], probs[s][keep], *return_law(sub, pol, state=s))
    support, probs = return_distribution_table(tiny_mdp, policy, t=H)
    np.testing.assert_array_equal(support, [0.0])
    np.testing.assert_array_equal(probs, np.ones((S, 1)))


def test_returns_equal_up_to_rounding_are_one_atom():
    """0.1 + 0.2 and 0.3 + 0.0 differ as floats but are the same return."""
    P = np.zeros((2, 3, 2, 3))
    P[0, 0, 0, 1] = P[0, 0, 1, 2] = 1.0
    P[0, 1:, :, 2] = P[1, :, :, 2] = 1.0
    r = np.zeros((2, 3, 2))
    r[0, 0] = [0.1, 0.3]
    r[1, 1] = 0.2
    mdp = FiniteMDP(P, r, [1.0, 0.0, 0.0])
    policy = np.zeros((2, 3, 2))
    policy[:, :, :] = 0.5
    assert 0.1 + 0.2 != 0.3 + 0.0
    law = return_distribution(mdp, policy)
    np.testing.assert_allclose(law.atoms, [0.3])
    np.testing.assert_allclose(law.probs, [1.0])


def test_support_grows_polynomially_with_integer_rewards(rng):
    """H = 60, 6 states, 2 actions: about 12^60 trajectories, but at most 4 H + 1 returns."""
    H = 60
    mdp = random_mdp(rng, 6, 2, H, integer_rewards=True, stationary=True)
    policy = random_policy(rng, mdp)
    support, probs = return_distribution_table(mdp, policy)
    assert support.size <= 4 * H + 1
    np.testing.assert_allclose(support, np.round(support))
    V = evaluate(mdp, policy)
    np.testing.assert_allclose(probs @ support, V[0], rtol=1e-10, atol=1e-10)
    m2 = moments(mdp, policy, 2)[2, 0]
    np.testing.assert_allclose(probs @ support**2, m2, rtol=1e-10)


def test_mean_and_moments_of_the_law_agree_with_the_recursions(rng):
    mdp = few_valued(rng, random_mdp(rng, 5, 3, 10), [-0.7, 0.3, 1.1])
    policy = random_policy(rng, mdp)
    law = return_distribution(mdp, policy)
    M = moments(mdp, policy, 3)
    for j in range(4):
        assert law.moment(j) == pytest.approx(float(mdp.mu @ M[j, 0]), rel=1e-9, abs=1e-12)


# ----------------------------------------------------------------------- grid projection

def test_project_table_matches_distribution_project(rng):
    support = np.sort(rng.uniform(-3.0, 3.0, size=15))
    probs = rng.random((4, 15))
    probs /= probs.sum(1, keepdims=True)
    grid = np.array([-2.0, -1.2, 0.0, 0.5, 2.5])
    table = project_table(support, probs, grid)
    np.testing.assert_allclose(table.sum(1), 1.0)
    for s in range(4):
        ref = Distribution(support, probs[s]).project(grid)
        got = Distribution(grid[table[s] > 0], table[s][table[s] > 0])
        assert_same_law(got.atoms, got.probs, ref.atoms, ref.probs)


def test_grid_projection_error_bound_and_exact_mean(rng):
    """Wasserstein-1 error <= H * max spacing / 2 and exact mean, when no mass leaves the grid.

    Rewards take 3 real values in [-0.7, 1.1], so every W_{t:H} lies in [-0.7 H, 1.1 H]; a grid
    reaching (H - 1) spacings beyond that range catches every atom met by the recursion.
    """
    H = 8
    mdp = few_valued(rng, random_mdp(rng, 6, 2, H), [-0.7, 0.3, 1.1])
    policy = random_policy(rng, mdp)
    exact = return_distribution(mdp, policy)
    for h in (2.0, 0.5, 0.05):
        grid = random_grid(rng, -0.7 * H - (H - 1) * h, 1.1 * H + (H - 1) * h, h)
        bound = H * np.diff(grid).max() / 2
        approx = return_distribution(mdp, policy, grid=grid)
        assert np.all(np.isin(approx.atoms, grid))
        assert approx.mean() == pytest.approx(exact.mean(), abs=1e-10)
        assert 0 < w1(approx.atoms, approx.probs, exact.atoms, exact.probs) <= bound
        for s in range(mdp.n_states):
            a = return_distribution(mdp, policy, state=s, grid=grid)
            e = return_distribution(mdp, policy, state=s)
            assert w1(a.atoms, a.probs, e.atoms, e.probs) <= bound
            assert a.mean() == pytest.approx(e.mean(), abs=1e-10)
    support, probs = return_distribution_table(mdp, policy, grid=grid)
    np.testing.assert_array_equal(support, grid)
    assert probs.shape == (mdp.n_states, grid.size)


def test_grid_containing_every_partial_sum_is_exact(tiny_mdp):
    """With integer rewards and the integer grid, no projection moves any mass."""
    if not np.all(np.asarray(tiny_mdp.r) == np.round(tiny_mdp.r)):
        pytest.skip("needs integer rewards")
    H = tiny_mdp.horizon
    grid = np.arange(-2 * H - 3, 2 * H + 4, dtype=float)
    for policy in policies_of(tiny_mdp):
        law = return_distribution(tiny_mdp, policy, grid=grid)
        assert_same_law(law.atoms, law.probs, *return_law(tiny_mdp, policy))


def test_grid_outside_the_returns_sends_mass_to_the_ends():
    mdp = FiniteMDP(np.ones((1, 1, 1)), np.array([[5.0]]), [1.0], horizon=2)
    law = return_distribution(mdp, np.zeros((2, 1), dtype=int), grid=[0.0, 1.0, 2.0])
    np.testing.assert_allclose(law.atoms, [2.0])
    np.testing.assert_allclose(law.probs, [1.0])


# ------------------------------------------------------------------------------- moments

def test_moments_match_enumeration(tiny_mdp):
    k = 4
    H, S = tiny_mdp.horizon, tiny_mdp.n_states
    for policy in policies_of(tiny_mdp):
        M = moments(tiny_mdp, policy, k)
        assert M.shape == (k + 1, H + 1, S)
        np.testing.assert_array_equal(M[0], 1.0)
        np.testing.assert_array_equal(M[1:, H], 0.0)
        np.testing.assert_allclose(M[1], evaluate(tiny_mdp, policy), rtol=1e-12, atol=1e-12)
        for t in range(H):
            sub, pol = tail_problem(tiny_mdp, policy, t)
            for s in range(S):
                trajs = trajectories(sub, pol, state=s)
                for j in range(k + 1):
                    ref = expectation(trajs, lambda tr: tr.ret ** j)
                    assert M[j, t, s] == pytest.approx(ref, rel=1e-10, abs=1e-12)


@pytest.mark.parametrize("beta", [-1.3, 0.0, 0.8])
def test_exponential_moments_match_enumeration(tiny_mdp, beta):
    H, S = tiny_mdp.horizon, tiny_mdp.n_states
    policy = policies_of(tiny_mdp)[0]
    E = exponential_moments(tiny_mdp, policy, beta)
    L = log_exponential_moments(tiny_mdp, policy, beta)
    assert E.shape == L.shape == (H + 1, S)
    np.testing.assert_array_equal(E[H], 1.0)
    np.testing.assert_array_equal(L[H], 0.0)
    for t in range(H):
        sub, pol = tail_problem(tiny_mdp, policy, t)
        for s in range(S):
            trajs = trajectories(sub, pol, state=s)
            ref = expectation(trajs, lambda tr: math.exp(beta * tr.ret))
            assert E[t, s] == pytest.approx(ref, rel=1e-12)
            assert L[t, s] == pytest.approx(math.log(ref), rel=1e-11, abs=1e-12)


@pytest.mark.parametrize("beta", [-50.0, 50.0])
def test_log_exponential_moments_are_stable_for_large_beta(tiny_mdp, beta):
    """Rewards scaled by 10 (|beta W| up to 3000): exp overflows or underflows, logs do not."""
    mdp = tiny_mdp.replace(r=10.0 * np.asarray(tiny_mdp.r))
    policy = policies_of(mdp)[0]
    L = log_exponential_moments(mdp, policy, beta)
    assert np.all(np.isfinite(L))
    for s in range(mdp.n_states):
        ref = log_mean_exp(trajectories(mdp, policy, state=s), beta)
        assert L[0, s] == pytest.approx(ref, rel=1e-11, abs=1e-9)
    law = return_distribution(mdp, policy)
    entropic = float(np.log(np.exp(L[0] - L[0].max()) @ mdp.mu) + L[0].max()) / beta
    assert entropic == pytest.approx(law.entropic(beta), rel=1e-10, abs=1e-10)


def test_log_exponential_moments_far_apart_states():
    """A state whose exponent is 10^4 below the others: the global shift underflows there.

    State 0 loops with reward 0; state 1 loops with reward -20; state 2 goes to 0 or 1 with
    probability 1/2 each under action 0, and surely to 1 under action 1 (reward 0).
    """
    H, beta = 10, 50.0
    P = np.zeros((3, 2, 3))
    P[0, :, 0] = P[1, :, 1] = 1.0
    P[2, 0, [0, 1]] = 0.5
    P[2, 1, 1] = 1.0
    r = np.zeros((3, 2))
    r[1] = -20.0
    mdp = FiniteMDP(P, r, [0.0, 0.0, 1.0], horizon=H)
    policy = np.array([0, 0, 1])  # state 2 plays action 1: only the low state is reachable
    L = log_exponential_moments(mdp, np.tile(policy, (H, 1)), beta)
    # closed form: from state 2 at time 0, one step with reward 0 to state 1, then H - 1 steps of -20
    assert L[0, 2] == pytest.approx(beta * (-20.0) * (H - 1), rel=1e-14)
    np.testing.assert_allclose(L[:, 1], beta * (-20.0) * np.arange(H, -1, -1), rtol=1e-14)
    np.testing.assert_allclose(L[:, 0], 0.0, atol=1e-12)
    mixed = log_exponential_moments(mdp, np.tile([0, 0, 0], (H, 1)), beta)
    low = beta * (-20.0) * (H - 1)
    assert mixed[0, 2] == pytest.approx(math.log(0.5 + 0.5 * math.exp(low)), abs=1e-14)


# -------------------------------------------------------------------------------- errors

EXACT_METHODS = [
    lambda mdp, pol: return_distribution(mdp, pol),
    lambda mdp, pol: return_distribution_table(mdp, pol),
    lambda mdp, pol: moments(mdp, pol, 2),
    lambda mdp, pol: exponential_moments(mdp, pol, 0.5),
    lambda mdp, pol: log_exponential_moments(mdp, pol, 0.5),
]


@pytest.mark.parametrize("method", EXACT_METHODS)
def test_history_dependent_policy_is_rejected(tiny_mdp, method):
    with pytest.raises(ValueError, match="Markov policy"):
        method(tiny_mdp, lambda t, states, actions, rewards: 0)


@pytest.mark.parametrize("method", EXACT_METHODS)
def test_bad_policy_is_rejected(tiny_mdp, method):
    H, S, A = tiny_mdp.horizon, tiny_mdp.n_states, tiny_mdp.n_actions
    with pytest.raises(ValueError, match="shape"):
        method(tiny_mdp, np.zeros((H, S + 1), dtype=int))
    with pytest.raises(ValueError, match="outside"):
        method(tiny_mdp, np.full((H, S), A, dtype=int))


def test_bad_arguments_are_rejected(tiny_mdp):
    policy = as_randomized(tiny_mdp, policies_of(tiny_mdp)[0])
    S, H = tiny_mdp.n_states, tiny_mdp.horizon
    with pytest.raises(ValueError, match="state must be an integer"):
        return_distribution(tiny_mdp, policy, state=S)
    with pytest.raises(ValueError, match="state must be an integer"):
        return_distribution(tiny_mdp, policy, state=1.5)
    with pytest.raises(ValueError, match="strictly increasing"):
        return_distribution(tiny_mdp, policy, grid=[0.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="one-dimensional"):
        return_distribution(tiny_mdp, policy, grid=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="finite"):
        return_distribution(tiny_mdp, policy, grid=[0.0, np.inf])
    with pytest.raises(ValueError, match="t must be an integer"):
        return_distribution_table(tiny_mdp, policy, t=H + 1)
    with pytest.raises(ValueError, match="sorted"):
        project_table([1.0, 0.0], np.full((2, 2), 0.5), [0.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        project_table([0.0, 1.0], np.full((2, 3), 0.5), [0.0, 1.0])
    with pytest.raises(ValueError, match="k must be a nonnegative integer"):
        moments(tiny_mdp, policy, -1)
    with pytest.raises(ValueError, match="k must be a nonnegative integer"):
        moments(tiny_mdp, policy, 2.5)
    with pytest.raises(ValueError, match="beta must be a finite real"):
        exponential_moments(tiny_mdp, policy, np.nan)
    with pytest.raises(ValueError, match="beta must be a finite real"):
        log_exponential_moments(tiny_mdp, policy, np.inf)


def test_merge_helper_of_the_brute_force():
    atoms, probs = merge_atoms([0.3, 0.1 + 0.2, 1.0], [0.25, 0.25, 0.5])
    np.testing.assert_allclose(atoms, [0.3, 1.0])
    np.testing.assert_allclose(probs, [0.5, 0.5])
