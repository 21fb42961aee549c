"""Policies (Definition 1.13): validation, conversion, counting (Section 1.5)."""

import itertools
import math

import numpy as np
import pytest

from course.mdp import FiniteMDP
from course.policies import (as_deterministic, as_randomized, count_deterministic_markov,
                             log10_count_deterministic_markov, uniform_policy)


def small_mdp(allowed=None, H=3):
    P = np.full((3, 2, 3), 1 / 3)
    return FiniteMDP(P, np.zeros((3, 2)), np.array([1.0, 0, 0]), allowed=allowed, horizon=H)


def test_deterministic_to_randomized_is_one_hot():
    mdp = small_mdp()
    pol = np.array([[0, 1, 1], [1, 0, 0], [0, 0, 1]])
    probs = as_randomized(mdp, pol)
    assert probs.shape == (3, 3, 2)
    np.testing.assert_array_equal(probs.argmax(-1), pol)
    np.testing.assert_array_equal(probs.sum(-1), 1)
    np.testing.assert_array_equal(as_deterministic(mdp, np.array([1, 0, 1])), [[1, 0, 1]] * 3)


def test_policy_errors_name_the_problem():
    allowed = np.array([[True, True], [True, False], [True, True]])
    mdp = small_mdp(allowed)
    with pytest.raises(ValueError, match=r"forbidden action 1 at \(t=2, s=1\)"):
        as_deterministic(mdp, np.array([[0, 0, 0], [0, 0, 0], [0, 1, 0]]))
    with pytest.raises(ValueError, match=r"action 2 at \(t=0, s=0\), outside 0..1"):
        as_deterministic(mdp, np.array([2, 0, 0]))
    with pytest.raises(ValueError, match=r"shape \(H, S\) = \(3, 3\)"):
        as_deterministic(mdp, np.zeros((2, 3), dtype=int))
    probs = np.full((3, 3, 2), 0.5)
    with pytest.raises(ValueError, match=r"forbidden action 1 at \(t=0, s=1\)"):
        as_randomized(mdp, probs)
    probs[:, 1] = [1, 0]
    probs[1, 2] = [0.7, 0.7]
    with pytest.raises(ValueError, match=r"\(t=1, s=2\) sum to 1.4"):
        as_randomized(mdp, probs)
    with pytest.raises(ValueError, match="needs a Markov policy"):
        as_randomized(mdp, lambda t, h: 0)


def test_uniform_policy_respects_the_mask():
    allowed = np.array([[True, True], [True, False], [False, True]])
    probs = uniform_policy(small_mdp(allowed))
    np.testing.assert_array_equal(probs[0], [[0.5, 0.5], [1, 0], [0, 1]])


def test_count_matches_enumeration_and_book_order_of_magnitude():
    allowed = np.array([[True, True], [True, False], [True, True]])
    mdp = small_mdp(allowed, H=2)
    # brute force: every (H, S) array of admissible actions
    choices = [np.flatnonzero(allowed[s]) for _ in range(2) for s in range(3)]
    assert count_deterministic_markov(mdp) == sum(1 for _ in itertools.product(*choices)) == 16
    big = FiniteMDP(np.full((21, 4, 21), 1 / 21), np.zeros((21, 4)), np.eye(21)[0], horizon=20)
    n = count_deterministic_markov(big)
    assert n == 4 ** (21 * 20)
    assert math.isclose(log10_count_deterministic_markov(big), math.log10(n))
