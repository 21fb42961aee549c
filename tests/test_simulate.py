"""The generative model (Proposition 1.12) and vectorized simulation, against exact laws.

Tolerances come from the sample size through Bernstein's inequality: the frequency of an
outcome of probability p among n draws is within sqrt(2 p L / n) + 2 L / (3 n) of p, with
L = log(2 / delta), except with probability delta = 1e-6 (valid for rare outcomes too, where a
normal approximation is not).  The seeds are fixed, so the tests are reproducible.
"""

import numpy as np
import pytest

from bruteforce import random_mdp, random_policy, return_law
from course.mdp import FiniteMDP
from course.policies import HistoryPolicy
from course.simulate import RowSampler, inverse_cdf_table, next_states, simulate


def assert_law_matches(samples, atoms, probs, n):
    """Empirical frequencies of ``samples`` agree with (atoms, probs) within Bernstein's bound."""
    atoms, probs = np.asarray(atoms), np.asarray(probs)
    L = np.log(2 / 1e-6)
    for x, p in zip(atoms, probs):
        freq = np.mean(np.isclose(samples, x, rtol=1e-9, atol=1e-12))
        assert abs(freq - p) <= np.sqrt(2 * p * L / n) + 2 * L / (3 * n), (x, freq, p)
    # nothing outside the support
    inside = np.isclose(samples[:, None], atoms[None, :], rtol=1e-9, atol=1e-12).any(1)
    assert inside.all()


def test_inverse_cdf_is_the_interval_construction_of_proposition_1_12():
    rng = np.random.default_rng(0)
    probs = rng.random((50, 7)) ** 3
    probs[:, [2, 6]] = 0  # zero-probability outcomes, one at the end of each row
    probs /= probs.sum(-1, keepdims=True)
    cum = inverse_cdf_table(probs)
    rows = rng.integers(0, 50, 200_000)
    u = rng.random(200_000)
    u[:5000] = cum[rows[:5000], rng.integers(0, 6, 5000)]  # exactly on interval boundaries
    u = np.minimum(u, np.nextafter(1.0, 0.0))
    got = RowSampler(cum).draw(rows, u)
    # f(s, a, u) = j for u in I_j = [F(j-1), F(j)): count the boundaries at or below u
    expected = (cum[rows] <= u[:, None]).sum(axis=1)
    np.testing.assert_array_equal(got, expected)
    assert not np.isin(got, [2, 6]).any()


def test_next_states_have_the_kernel_law():
    rng = np.random.default_rng(1)
    mdp = random_mdp(rng, 4, 3, 2)
    n = 100_000
    for s, a in [(0, 0), (3, 2), (1, 1)]:
        draws = next_states(mdp, 1, np.full(n, s), np.full(n, a), rng.random(n))
        assert_law_matches(draws.astype(float), np.arange(4.0), mdp.P[1, s, a], n)


def test_simulated_returns_have_the_exact_law(tiny_mdp):
    rng = np.random.default_rng(2)
    n = 60_000
    for deterministic in (True, False):
        policy = random_policy(rng, tiny_mdp, deterministic=deterministic)
        traj = simulate(tiny_mdp, policy, n, rng)
        atoms, probs = return_law(tiny_mdp, policy)
        assert_law_matches(traj.returns, atoms, probs, n)
        assert traj.states.shape == (n, tiny_mdp.horizon + 1)
        assert traj.actions.shape == traj.rewards.shape == (n, tiny_mdp.horizon)
        np.testing.assert_allclose(traj.returns, traj.rewards.sum(1))
        # the rewards are those of the recorded transitions
        t = np.arange(tiny_mdp.horizon)
        np.testing.assert_array_equal(
            traj.rewards, tiny_mdp.r[t, traj.states[:, :-1], traj.actions, traj.states[:, 1:]])


class RewardSoFar(HistoryPolicy):
    """Play action 1 until the rewards so far exceed a level, then action 0 (needs memory)."""

    def __init__(self, level):
        self.level = level

    def act(self, t, states, actions, rewards, rng):
        return (rewards.sum(axis=1) <= self.level).astype(np.int64)


def test_history_dependent_policies_match_enumeration():
    rng = np.random.default_rng(3)
    mdp = random_mdp(rng, 3, 2, 3, integer_rewards=True)
    n = 60_000
    policy = RewardSoFar(level=0.5)
    atoms, probs = return_law(mdp, policy)
    assert_law_matches(simulate(mdp, policy, n, rng).returns, atoms, probs, n)

    def plain(t, history):  # a plain callable, the slow path: depends on the first state
        return int(history[0] == 0) if t < 2 else [0.5, 0.5]

    atoms, probs = return_law(mdp, plain)
    assert_law_matches(simulate(mdp, plain, 20_000, rng).returns, atoms, probs, 20_000)


def test_initial_state_and_seeds():
    rng = np.random.default_rng(4)
    mdp = random_mdp(rng, 3, 2, 3)
    policy = random_policy(rng, mdp)
    a = simulate(mdp, policy, 1000, 7)
    b = simulate(mdp, policy, 1000, np.random.default_rng(7))
    np.testing.assert_array_equal(a.states, b.states)
    start2 = simulate(mdp, policy, 500, rng, initial_state=2)
    assert (start2.states[:, 0] == 2).all()
    atoms, probs = return_law(mdp, policy, state=2)
    n = 50_000
    assert_law_matches(simulate(mdp, policy, n, rng, initial_state=2).returns, atoms, probs, n)


def test_simulate_errors_name_the_problem():
    rng = np.random.default_rng(5)
    allowed = np.array([[True, False], [True, True]])
    mdp = FiniteMDP(np.full((2, 2, 2), 0.5), np.zeros((2, 2)), np.array([1.0, 0.0]), allowed=allowed,
                    horizon=2)
    with pytest.raises(ValueError, match="explicit rng"):
        simulate(mdp, np.zeros((2, 2), dtype=int), 10, None)
    with pytest.raises(ValueError, match="positive number of trajectories"):
        simulate(mdp, np.zeros((2, 2), dtype=int), 0, rng)
    with pytest.raises(ValueError, match="forbidden action 1 in state 0 at t=0"):
        simulate(mdp, lambda t, h: 1, 10, rng)
    with pytest.raises(ValueError, match=r"forbidden action 1 at \(t=0, s=0\)"):
        simulate(mdp, np.ones((2, 2), dtype=int), 10, rng)
    with pytest.raises(ValueError, match="initial_state must be in 0..1"):
        simulate(mdp, np.zeros((2, 2), dtype=int), 10, rng, initial_state=5)
    with pytest.raises(ValueError, match="probability vector over 2 actions"):
        simulate(mdp, lambda t, h: [0.5, 0.6], 3, rng)
