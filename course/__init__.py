"""Exact finite-horizon MDPs, return laws and risk functionals.

The library of the course kit for *Risk-aware Reinforcement Learning: a Distributional
Approach* (CR15, ENS de Lyon).  The names below are the public API of ``conventions.md``;
the book's examples live in :mod:`course.examples`, the figures in :mod:`course.plots`.
"""

from .distribution import Distribution
from .dp import backward_induction, evaluate, occupation_measures, state_marginals
from .laws import exponential_moments, moments, return_distribution
from .mdp import FiniteMDP
from .policies import count_deterministic_markov
from .memory_planning import optimize_cvar, optimize_threshold
from .risk_planning import entropic_backward_induction, entropic_front
from .simulate import simulate

__all__ = [
    "FiniteMDP", "Distribution", "evaluate", "backward_induction", "return_distribution", "simulate",
    "state_marginals", "occupation_measures", "moments", "exponential_moments",
    "count_deterministic_markov", "entropic_backward_induction", "entropic_front",
    "optimize_threshold", "optimize_cvar",
]
