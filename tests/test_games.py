"""Tests of course.games against support enumeration, Kuhn's equilibrium family and brute-force best responses."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from course.games import (KUHN_VALUE, GameTree, best_response, cfr, cfr_curve, duality_gap, expected_payoff,
                          expected_value, exploitability, kuhn_poker, regret_matching, regret_matching_strategy,
                          uniform_profile)

ROCK_PAPER_SCISSORS = np.array([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]])


# ------------------------------------------------------------------------------ independent truths

def minimax_by_support_enumeration(A):
    """Value and an equilibrium of a zero-sum matrix game, by trying every pair of equal-size supports.

    On supports I, J of size k, the equilibrium makes the opponent indifferent:
    x_I^T A[I, J] = v 1, A[I, J] y_J = v 1, sum x = sum y = 1.  A solution with x, y >= 0 and no
    profitable deviation outside the supports is an equilibrium (nondegenerate games have one).
    """
    m, n = A.shape
    for k in range(1, min(m, n) + 1):
        for I in itertools.combinations(range(m), k):
            for J in itertools.combinations(range(n), k):
                M = A[np.ix_(I, J)]
                # unknowns (x_I, v): M^T x - v = 0, sum x = 1
                lhs = np.zeros((k + 1, k + 1))
                lhs[:k, :k], lhs[:k, k], lhs[k, :k] = M.T, -1.0, 1.0
                rhs = np.zeros(k + 1)
                rhs[k] = 1.0
                lhs_y = lhs.copy()
                lhs_y[:k, :k] = M
                try:
                    sx = np.linalg.solve(lhs, rhs)
                    sy = np.linalg.solve(lhs_y, rhs)
                except np.linalg.LinAlgError:
                    continue
                x, y = np.zeros(m), np.zeros(n)
                x[list(I)], y[list(J)] = sx[:k], sy[:k]
                v = sx[k]
                if x.min() < -1e-12 or y.min() < -1e-12 or abs(v - sy[k]) > 1e-9:
                    continue
                if (A @ y).max() <= v + 1e-9 and (x @ A).min() >= v - 1e-9:
                    return v, x, y
    raise AssertionError("no equilibrium found on equal-size supports")


def kuhn_rules_value(bet_prob):
    """First player's expected payoff in Kuhn poker, walking the rules recursively.

    ``bet_prob`` maps an information set name "<card>:<history>" to the probability of "b".
    """
    def showdown(c0, c1, stake):
        return stake if "JQK".index(c0) > "JQK".index(c1) else -stake

    def walk(c0, c1, h):
        if h == "pp":
            return showdown(c0, c1, 1)
        if h in ("bb", "pbb"):
            return showdown(c0, c1, 2)
        if h == "bp":
            return 1.0
        if h == "pbp":
            return -1.0
        card = c0 if h in ("", "pb") else c1
        p = bet_prob[f"{card}:{h}"]
        return p * walk(c0, c1, h + "b") + (1 - p) * walk(c0, c1, h + "p")

    deals = list(itertools.permutations("JQK", 2))
    return math.fsum(walk(c0, c1, "") for c0, c1 in deals) / len(deals)


PLAYER_SETS = {0: ["J:", "Q:", "K:", "J:pb", "Q:pb", "K:pb"], 1: ["J:p", "Q:p", "K:p", "J:b", "Q:b", "K:b"]}


def brute_best_response_value(bet_prob, player):
    """Max over the 64 pure strategies of ``player`` of its own expected payoff."""
    best = -math.inf
    for choice in itertools.product([0.0, 1.0], repeat=6):
        trial = dict(bet_prob)
        trial.update(zip(PLAYER_SETS[player], choice))
        v = kuhn_rules_value(trial)
        best = max(best, v if player == 0 else -v)
    return best


def as_bet_probs(game, profile):
    return {name: float(profile[i, 1]) for i, name in enumerate(game.infoset_names)}


def random_profile(rng, game):
    p = rng.random(game.n_infosets)
    p[rng.random(p.size) < 0.2] = 0.0
    p[rng.random(p.size) < 0.2] = 1.0
    return np.stack([1 - p, p], axis=1)


@pytest.fixture(scope="module")
def game():
    return kuhn_poker()


@pytest.fixture(scope="module")
def curve(game):
    return cfr_curve(game, [10, 100, 1000, 10_000])


# ------------------------------------------------------------------------------ matrix games

def test_regret_matching_strategy_cases():
    assert np.allclose(regret_matching_strategy([1.0, -2.0, 3.0]), [0.25, 0, 0.75])
    assert np.allclose(regret_matching_strategy([-1.0, 0.0]), [0.5, 0.5])
    assert np.allclose(regret_matching_strategy([[0, 0, 0], [0, 2, 0]]), [[1 / 3] * 3, [0, 1, 0]])
    with pytest.raises(ValueError):
        regret_matching_strategy([np.nan, 1.0])


def test_expected_payoff_and_gap():
    x, y = np.array([0.5, 0.5, 0]), np.array([0, 0.25, 0.75])
    brute = sum(x[i] * y[j] * ROCK_PAPER_SCISSORS[i, j] for i in range(3) for j in range(3))
    assert expected_payoff(ROCK_PAPER_SCISSORS, x, y) == pytest.approx(brute)
    assert duality_gap(ROCK_PAPER_SCISSORS, np.ones(3) / 3, np.ones(3) / 3) == pytest.approx(0.0, abs=1e-15)
    pure = np.array([1.0, 0, 0])
    assert duality_gap(ROCK_PAPER_SCISSORS, pure, pure) == pytest.approx(2.0)  # paper beats it, so does the column's paper
    with pytest.raises(ValueError, match="probability"):
        expected_payoff(ROCK_PAPER_SCISSORS, [1, 1, 0], y)
    with pytest.raises(ValueError, match="shape"):
        duality_gap(ROCK_PAPER_SCISSORS, [1, 0], y)


def test_rock_paper_scissors_sampled_play_converges_to_uniform():
    res = regret_matching(ROCK_PAPER_SCISSORS, 20_000, rng=3)
    assert np.allclose(res.row_strategy, 1 / 3, atol=0.02)
    assert np.allclose(res.column_strategy, 1 / 3, atol=0.02)
    assert res.gaps[-1] < 0.05 and res.gaps[-1] < res.gaps[99]
    assert res.gaps[-1] == pytest.approx(duality_gap(ROCK_PAPER_SCISSORS, res.row_strategy, res.column_strategy))


def test_weighted_rock_paper_scissors_against_support_enumeration():
    A = np.array([[0.0, -1.0, 2.0], [1.0, 0.0, -1.0], [-2.0, 1.0, 0.0]])   # equilibrium (1/4, 1/2, 1/4)
    v, x, y = minimax_by_support_enumeration(A)
    assert v == pytest.approx(0.0, abs=1e-12) and np.allclose(x, [0.25, 0.5, 0.25])
    res = regret_matching(A, 20_000)
    assert res.gaps[-1] < 0.01
    assert abs(res.value - v) <= res.gaps[-1] + 1e-12
    assert np.allclose(res.row_strategy, x, atol=0.02) and np.allclose(res.column_strategy, y, atol=0.02)


@pytest.mark.parametrize("shape, seed", [((2, 2), 0), ((3, 3), 1), ((3, 4), 2), ((4, 3), 5)])
def test_random_games_against_support_enumeration(shape, seed):
    A = np.random.default_rng(seed).normal(size=shape)
    v, x, y = minimax_by_support_enumeration(A)
    res = regret_matching(A, 20_000)
    # the value lies between the two guaranteed payoffs of the averages, whose distance is the gap
    assert (res.row_strategy @ A).min() <= v + 1e-12 <= (A @ res.column_strategy).max() + 2e-12
    assert abs(res.value - v) <= res.gaps[-1] + 1e-12
    assert res.gaps[-1] < 0.02
    assert res.gaps[-1] < res.gaps[999] or res.gaps[999] < 1e-3


def test_two_by_two_closed_form():
    a, b, c, d = 3.0, -1.0, -2.0, 1.0           # no saddle point
    A = np.array([[a, b], [c, d]])
    value = (a * d - b * c) / (a + d - b - c)
    p = (d - c) / (a + d - b - c)               # row plays row 0 with probability p
    res = regret_matching(A, 20_000)
    assert abs(res.value - value) <= res.gaps[-1] + 1e-12 and res.gaps[-1] < 0.03
    assert res.row_strategy[0] == pytest.approx(p, abs=0.02)


def test_regret_matching_rejects_bad_input():
    with pytest.raises(ValueError, match="2-d"):
        regret_matching([1.0, 2.0], 10)
    with pytest.raises(ValueError, match="iterations"):
        regret_matching(ROCK_PAPER_SCISSORS, 0)


# ------------------------------------------------------------------------------ Kuhn poker: evaluation

def test_kuhn_tree_shape(game):
    assert (game.chance.size, game.player.size, game.payoff.shape[1], game.n_infosets, game.n_actions) == (6, 4, 5, 12, 2)
    assert np.allclose(game.chance, 1 / 6)
    assert [game.infoset_player[game.infoset_index(n)] for n in PLAYER_SETS[0]] == [0] * 6
    assert [game.infoset_player[game.infoset_index(n)] for n in PLAYER_SETS[1]] == [1] * 6


def test_expected_value_matches_the_rules(game, rng):
    for k in range(20):
        profile = uniform_profile(game) if k == 0 else random_profile(rng, game)
        assert expected_value(game, profile) == pytest.approx(kuhn_rules_value(as_bet_probs(game, profile)), abs=1e-13)


def test_best_responses_match_enumeration(game, rng):
    for k in range(6):
        profile = uniform_profile(game) if k == 0 else random_profile(rng, game)
        probs = as_bet_probs(game, profile)
        for player in (0, 1):
            br = best_response(game, profile, player)
            assert br.value == pytest.approx(brute_best_response_value(probs, player), abs=1e-12)
            own = expected_value(game, br.profile)
            assert (own if player == 0 else -own) == pytest.approx(br.value, abs=1e-12)
        truth = brute_best_response_value(probs, 0) + brute_best_response_value(probs, 1)
        assert exploitability(game, profile) == pytest.approx(truth, abs=1e-12)


def test_known_equilibrium_has_zero_exploitability(game):
    for alpha in [0.0, 0.1, 1 / 3]:
        bet = {"J:": alpha, "Q:": 0.0, "K:": 3 * alpha, "J:pb": 0.0, "Q:pb": alpha + 1 / 3, "K:pb": 1.0,
               "J:p": 1 / 3, "Q:p": 0.0, "K:p": 1.0, "J:b": 0.0, "Q:b": 1 / 3, "K:b": 1.0}
        p = np.array([bet[n] for n in game.infoset_names])
        profile = np.stack([1 - p, p], axis=1)
        assert expected_value(game, profile) == pytest.approx(KUHN_VALUE, abs=1e-14)
        assert exploitability(game, profile) == pytest.approx(0.0, abs=1e-14)


# ------------------------------------------------------------------------------ Kuhn poker: CFR

def test_cfr_value_after_10000_iterations(curve):
    assert curve.iterations[-1] == 10_000
    assert abs(curve.value[-1] - KUHN_VALUE) < 1e-3


def test_cfr_exploitability_decreases_and_is_small(curve, game):
    assert np.all(np.diff(curve.exploitability) < 0)
    assert curve.exploitability[-1] < 0.01
    assert exploitability(game, curve.profile) == pytest.approx(curve.exploitability[-1])
    # the game value lies within the exploitability of the average profile's payoff
    assert abs(curve.value[-1] - KUHN_VALUE) <= curve.exploitability[-1]


def test_cfr_satisfies_kuhns_equilibrium_family(curve, game):
    bet = as_bet_probs(game, curve.profile)
    alpha = bet["J:"]
    tol = 0.03
    assert -1e-12 <= alpha <= 1 / 3 + tol
    assert bet["K:"] == pytest.approx(3 * alpha, abs=2 * tol)
    assert bet["Q:pb"] == pytest.approx(alpha + 1 / 3, abs=tol)
    expected = {"Q:": 0.0, "J:pb": 0.0, "K:pb": 1.0, "J:p": 1 / 3, "Q:p": 0.0, "K:p": 1.0, "J:b": 0.0,
                "Q:b": 1 / 3, "K:b": 1.0}
    for name, p in expected.items():
        assert bet[name] == pytest.approx(p, abs=tol), name


def test_cfr_is_deterministic_and_matches_the_curve(game):
    a = cfr(game, 300)
    assert np.array_equal(a, cfr(game, 300))
    assert np.array_equal(a, cfr_curve(game, [50, 300]).profile)
    assert np.allclose(a.sum(1), 1)


def test_cfr_plus_converges_faster(game, curve):
    plus = cfr_curve(game, [100, 1000], variant="plus")
    assert plus.exploitability[-1] < 1e-3
    assert plus.exploitability[-1] < curve.exploitability[2]
    assert abs(plus.value[-1] - KUHN_VALUE) < 1e-4


def test_chance_sampling_cfr_converges(game):
    sampled = cfr_curve(game, [100, 5000], rng=7)
    assert sampled.exploitability[-1] < 0.1 and sampled.exploitability[-1] < sampled.exploitability[0]
    again = cfr(game, 100, rng=7)
    assert np.array_equal(again, cfr(game, 100, rng=np.random.default_rng(7)))


def test_bad_inputs(game):
    with pytest.raises(ValueError, match="shape"):
        expected_value(game, np.full((3, 2), 0.5))
    with pytest.raises(ValueError, match="sums to"):
        exploitability(game, np.full((12, 2), 0.6))
    with pytest.raises(ValueError, match="variant"):
        cfr(game, 10, variant="linear")
    with pytest.raises(ValueError, match="iterations"):
        cfr(game, 0)
    with pytest.raises(ValueError, match="checkpoints"):
        cfr_curve(game, [10, 5])
    with pytest.raises(ValueError, match="player"):
        best_response(game, uniform_profile(game), 2)
    with pytest.raises(ValueError, match="single public history"):
        GameTree(chance=[1.0], player=[0, 1], child=[[1, -1], [-2, -3]], payoff=[[0, 1, 2]],
                 infoset=[[0, 0]], infoset_names=["x"], node_names=["", "b"], terminal_names=["p", "bp", "bb"],
                 deal_names=["d"], action_names=["p", "b"])
    with pytest.raises(ValueError, match="later decision nodes"):
        GameTree(chance=[1.0], player=[0, 1], child=[[0, -1], [-2, -3]], payoff=[[0, 1, 2]],
                 infoset=[[0, 1]], infoset_names=["x", "y"], node_names=["", "b"], terminal_names=["p", "bp", "bb"],
                 deal_names=["d"], action_names=["p", "b"])
