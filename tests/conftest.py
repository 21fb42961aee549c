"""Shared fixtures: a seeded generator and a family of tiny random MDPs.

The tiny MDPs (S <= 3, A <= 2, H <= 3) are small enough for the brute-force enumeration
of ``tests/bruteforce.py`` and cover the variants the library must handle: stationary and
time-dependent kernels, rewards depending on the next state or not, integer rewards (many
equal returns) or real ones, with and without an admissible-action mask.
"""

from __future__ import annotations

import numpy as np
import pytest

from bruteforce import random_mdp

#: (S, A, H, integer_rewards, stationary, reward_on_next, masked) of the tiny cases.
TINY_CASES = [
    (2, 2, 2, True, False, True, False),
    (3, 2, 3, True, False, True, False),
    (3, 2, 3, False, False, True, False),
    (3, 2, 3, True, True, False, False),
    (3, 2, 3, False, True, True, False),
    (2, 2, 3, False, False, False, False),
    (3, 2, 2, True, False, True, True),
    (3, 1, 3, False, True, False, False),
]


def _case_id(case) -> str:
    S, A, H, integer, stationary, on_next, masked = case
    return (f"S{S}A{A}H{H}-{'int' if integer else 'real'}-{'stat' if stationary else 'time'}"
            f"-{'rsas' if on_next else 'rsa'}{'-mask' if masked else ''}")


@pytest.fixture
def rng() -> np.random.Generator:
    """A freshly seeded generator, so that each test is reproducible on its own."""
    return np.random.default_rng(20240917)


@pytest.fixture(params=range(len(TINY_CASES)), ids=[_case_id(c) for c in TINY_CASES])
def tiny_mdp(request):
    """One tiny random MDP per case of ``TINY_CASES`` (seeded by the case index)."""
    S, A, H, integer, stationary, on_next, masked = TINY_CASES[request.param]
    return random_mdp(np.random.default_rng(1000 + request.param), S, A, H, integer_rewards=integer,
                      stationary=stationary, reward_on_next=on_next, masked=masked)
