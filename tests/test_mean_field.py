"""Tests of course.mean_field: consistency of the flow, closed-form equilibria, brute-force deviations."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from bruteforce import expectation, trajectories
from course.dp import evaluate, state_marginals
from course.mean_field import (LEFT, RIGHT, STAY, MeanFieldGame, agent_mdp, best_response, crowd_aversion_game,
                               exploitability, fictitious_play, next_law, population_flow)


def free_choice_game(attraction, crowd, H, mu=None):
    """Every agent picks its next location directly (action j moves to j for sure)."""
    L = len(attraction)
    P = np.broadcast_to(np.eye(L)[None, :, :], (L, L, L)).copy()            # P[s, a, s2] = 1{s2 = a}
    base = np.broadcast_to(np.asarray(attraction, float)[:, None], (L, L))
    mu = np.full(L, 1.0 / L) if mu is None else mu
    return MeanFieldGame(P, base, crowd, mu, horizon=H)


def interior_equilibrium_law(attraction, crowd):
    """Law equalizing b_i - c m_i over all locations (all positive here): m_i = (b_i - lambda) / c."""
    b = np.asarray(attraction, float)
    lam = (b.sum() - crowd) / b.size
    m = (b - lam) / crowd
    assert np.all(m > 0)
    return m


def random_markov_policy(rng, game):
    w = rng.random((game.horizon, game.n_states, game.n_actions))
    return w / w.sum(-1, keepdims=True)


@pytest.fixture(scope="module")
def small_game():
    return crowd_aversion_game(n_locations=4, horizon=6, crowd_aversion=2.0, move_cost=0.05, noise=0.2)


@pytest.fixture(scope="module")
def fp_small(small_game):
    return fictitious_play(small_game, 400)


# ------------------------------------------------------------------------------ the model

def test_kernel_and_rewards_of_the_crowd_game():
    g = crowd_aversion_game(n_locations=3, horizon=2, crowd_aversion=1.5, move_cost=0.2, noise=0.25)
    P = g.template.P[0]
    assert np.allclose(P.sum(-1), 1)
    assert P[1, RIGHT, 2] == pytest.approx(0.75) and P[1, RIGHT, 1] == pytest.approx(0.25)
    assert P[0, LEFT, 0] == pytest.approx(1.0) and P[2, STAY, 2] == 1.0
    flow = np.array([[0.2, 0.3, 0.5], [0.1, 0.1, 0.8]])
    mdp = agent_mdp(g, flow)
    attraction = np.array([0.0, 0.5, 1.0])
    for t in range(2):
        expected = attraction[:, None] - 1.5 * flow[t][:, None] - 0.2 * np.array([1, 0, 1])[None]
        assert np.allclose(mdp.expected_reward[t], expected)


def test_flow_is_consistent(small_game, rng):
    for _ in range(5):
        pi = random_markov_policy(rng, small_game)
        flow = population_flow(small_game, pi)
        assert flow.shape == (small_game.horizon + 1, small_game.n_states)
        assert np.allclose(flow.sum(1), 1) and np.all(flow >= 0)
        assert np.allclose(flow, state_marginals(small_game.template, pi))
        law = small_game.mu.copy()
        for t in range(small_game.horizon):              # the population's own deterministic dynamics
            law = next_law(small_game, t, law, pi[t])
            assert np.allclose(law, flow[t + 1])
        # and the law of one agent's position by enumerating its trajectories
        trajs = trajectories(small_game.template.replace(horizon=2), pi[:2])
        for s in range(small_game.n_states):
            assert expectation(trajs, lambda tr: float(tr.states[2] == s)) == pytest.approx(flow[2, s], abs=1e-12)


def test_fictitious_play_flow_is_generated_by_its_policy(fp_small, small_game):
    assert np.allclose(fp_small.flow, population_flow(small_game, fp_small.policy), atol=1e-12)
    assert np.allclose(fp_small.flows.sum(-1), 1)
    assert np.allclose(fp_small.policy.sum(-1), 1)


def test_exploitability_decreases_under_fictitious_play(fp_small, small_game):
    e = fp_small.exploitability
    assert np.all(e >= 0)
    assert e[0] > e[10] > e[100] > e[-1]
    assert e[-1] < 0.02 and e[-1] < 0.01 * e[0]
    assert exploitability(small_game, fp_small.policy) == pytest.approx(e[-1], abs=1e-12)


def test_no_deterministic_deviation_improves_at_equilibrium():
    """Enumerate all 3^(S H) deterministic Markov deviations on a tiny crowd game."""
    g = crowd_aversion_game(n_locations=3, horizon=2, crowd_aversion=3.0, move_cost=0.1, noise=0.1,
                            initial=[0.5, 0.3, 0.2])
    res = fictitious_play(g, 600)
    mdp = agent_mdp(g, res.flow)
    trajs_eq = trajectories(mdp, res.policy)
    base = expectation(trajs_eq, lambda tr: tr.ret)
    best = -np.inf
    for actions in itertools.product(range(3), repeat=g.horizon * g.n_states):
        pol = np.array(actions, dtype=np.int64).reshape(g.horizon, g.n_states)
        best = max(best, expectation(trajectories(mdp, pol), lambda tr: tr.ret))
    gain = best - base
    assert gain == pytest.approx(exploitability(g, res.policy), abs=1e-12)
    assert gain == pytest.approx(res.exploitability[-1], abs=1e-12)
    assert -1e-12 <= gain < 5e-3


@pytest.mark.parametrize("attraction, crowd", [([0.2, 0.5, 0.9], 2.0), ([1.0, 0.1, 0.5, 0.7], 2.0)])
def test_free_choice_game_reaches_the_closed_form_equilibrium(attraction, crowd):
    g = free_choice_game(attraction, crowd, H=3)
    m = interior_equilibrium_law(attraction, crowd)
    res = fictitious_play(g, 400)
    # laws at times 1 and 2 are chosen by the agents; time 0 is given and time 3 carries no reward
    assert np.allclose(res.flow[1], m, atol=0.02) and np.allclose(res.flow[2], m, atol=0.02)
    assert res.exploitability[-1] < 0.01
    # the exact equilibrium: from every location, go to j with probability m_j
    exact = np.broadcast_to(m, (3, len(m), len(m)))
    assert exploitability(g, exact) == pytest.approx(0.0, abs=1e-14)
    # a single deviation to the most attractive location is not better at the equilibrium
    flow = population_flow(g, exact)
    gains = np.asarray(attraction) - crowd * flow[1]
    assert np.ptp(gains) == pytest.approx(0.0, abs=1e-14)


def test_two_location_corner_equilibrium():
    """With a large attraction gap everybody goes to the better place: m = (0, 1) when b1 - b0 >= c."""
    g = free_choice_game([0.0, 2.0], 1.0, H=2)
    res = fictitious_play(g, 200)
    assert np.allclose(res.flow[1], [0.0, 1.0], atol=1e-2)
    assert exploitability(g, np.broadcast_to([0.0, 1.0], (2, 2, 2))) == pytest.approx(0.0, abs=1e-14)


def test_best_response_iteration_cycles_while_fictitious_play_converges():
    g = crowd_aversion_game()
    naive = fictitious_play(g, 20, damping=1.0)
    fp = fictitious_play(g, 200)
    assert naive.exploitability[-10:].min() > 1.0           # the naive fixed point oscillates
    assert fp.exploitability[-1] < 0.05


def test_best_response_is_optimal_against_the_flow(small_game, rng):
    flow = population_flow(small_game, random_markov_policy(rng, small_game))
    sol = best_response(small_game, flow)
    mdp = agent_mdp(small_game, flow)
    for _ in range(20):
        assert mdp.mu @ evaluate(mdp, random_markov_policy(rng, small_game))[0] <= sol.value + 1e-12


def test_bad_inputs(small_game):
    with pytest.raises(ValueError, match="crowd_aversion"):
        crowd_aversion_game(crowd_aversion=-1.0)
    with pytest.raises(ValueError, match="noise"):
        crowd_aversion_game(noise=1.5)
    with pytest.raises(ValueError, match="n_locations"):
        crowd_aversion_game(n_locations=1)
    with pytest.raises(ValueError, match="flow"):
        agent_mdp(small_game, np.ones((3, 4)))
    with pytest.raises(ValueError, match="probability"):
        agent_mdp(small_game, np.full((7, 4), 0.3))
    with pytest.raises(ValueError, match="damping"):
        fictitious_play(small_game, 10, damping=0.0)
    with pytest.raises(ValueError, match="iterations"):
        fictitious_play(small_game, 0)
    with pytest.raises(ValueError, match="t must"):
        next_law(small_game, 6, small_game.mu, np.full((4, 3), 1 / 3))


def test_time_dependent_base_reward_is_not_misread_when_sizes_coincide():
    """H = S = A = 3: an (H, S, A) base reward must not be read as an (S, A, S) one."""
    stationary = free_choice_game([0.2, 0.5, 0.9], 2.0, H=3)
    base = np.broadcast_to(np.array([0.2, 0.5, 0.9])[None, :, None], (3, 3, 3))
    timed = MeanFieldGame(stationary.template.P[0], base, 2.0, stationary.mu, horizon=3)
    flow = np.array([[0.2, 0.3, 0.5], [0.6, 0.2, 0.2], [0.1, 0.1, 0.8], [1.0, 0.0, 0.0]])
    expected = np.array([0.2, 0.5, 0.9])[None, :, None] - 2.0 * flow[:3, :, None] + np.zeros((3, 3, 3))
    for g in (stationary, timed):
        assert np.allclose(agent_mdp(g, flow).expected_reward, expected)
